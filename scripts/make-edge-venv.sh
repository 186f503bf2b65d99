#!/usr/bin/env bash
# The robot computer's environment: a virtual environment holding only the edge runtime's dependencies
# (pyproject's `edge` extra, no torch), at the versions the main environment has (the same wheels, from pip's
# cache). The package itself is not installed: tests put src/ on PYTHONPATH, so the code tested is this tree's.
# Reused while those requirements are unchanged.  usage: scripts/make-edge-venv.sh MAIN_PYTHON [EDGE_VENV]
set -euo pipefail
MAIN=${1:?usage: make-edge-venv.sh MAIN_PYTHON [EDGE_VENV]}
VENV=${2:-.venv-edge}
base=$("$MAIN" -c "import sys; print(sys._base_executable)")
# the edge extra's requirements, each pinned to the main environment's version where it has one
reqs=$("$MAIN" - <<'PY'
import importlib.metadata as md, re, tomllib
extra = tomllib.load(open("pyproject.toml", "rb"))["project"]["optional-dependencies"]["edge"]
for req in extra + ["pytest>=8"]:
    name = re.split(r"[<>=!~\[ ;]", req, maxsplit=1)[0]
    try:
        print(f"{name}=={md.version(name)}")
    except md.PackageNotFoundError:
        print(req)
PY
)
stamp=$(echo "$reqs" | sha256sum | cut -c1-16)
if [ -x "$VENV/bin/python" ] && [ "$(cat "$VENV/.stamp" 2>/dev/null)" = "$stamp" ]; then exit 0; fi
rm -rf "$VENV"
"$base" -m venv "$VENV"
# shellcheck disable=SC2086
"$VENV/bin/pip" install -q --disable-pip-version-check $reqs
if "$VENV/bin/python" -c "import torch" 2>/dev/null; then
  echo "make-edge-venv: torch got into $VENV through a dependency" >&2; exit 1
fi
echo "$stamp" > "$VENV/.stamp"
