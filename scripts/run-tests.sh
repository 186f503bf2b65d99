#!/usr/bin/env bash
# The test suite, with a single-node SLURM for the sweep tests when one can start here (`make test` runs this).
#
#   scripts/run-tests.sh PYTHON [pytest args...]
#
# A cluster that was already running is used and left running; one this script starts is stopped on any exit,
# including a failed or interrupted run. Once a cluster answers, its tests are required (they fail instead of
# skipping); with CI set, a cluster that cannot start fails the run.
set -uo pipefail
cd "$(dirname "$0")/.."
PY=${1:?usage: scripts/run-tests.sh PYTHON [pytest args...]}
shift

require=
if bash scripts/slurm-local.sh status >/dev/null 2>&1; then
    require=1
elif bash scripts/slurm-local.sh start; then
    require=1
    trap 'bash scripts/slurm-local.sh stop' EXIT
elif [ -n "${CI:-}" ]; then
    echo "CI: the local SLURM must start for the sweep tests" >&2
    exit 1
else
    echo "no local SLURM here: its tests will skip"
fi
if [ -n "$require" ] && [ -z "${SLURM_CONF:-}" ]; then
    eval "$(bash scripts/slurm-local.sh env)"
fi
# pytest runs in the background so that a signal reaches this script at once (bash defers traps while a
# foreground child runs): it is passed on to pytest, then the EXIT trap stops the cluster
MAMBA_POLICY_REQUIRE_SLURM=$require "$PY" -m pytest -q "$@" &
tests=$!
trap 'kill -INT $tests 2>/dev/null; wait $tests; exit 130' INT
trap 'kill -TERM $tests 2>/dev/null; wait $tests; exit 143' TERM
wait $tests
