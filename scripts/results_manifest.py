"""Write or check results/MANIFEST.json: every run file under results/ with its size, sha256 and the command
that made it, so a figure quoted in docs/ can be traced to the bytes it came from.

    python scripts/results_manifest.py           # rewrite results/MANIFEST.json from the files
    python scripts/results_manifest.py --check   # exit 1, naming each difference, if it is out of date

The commands are those of docs/results.md's "How it was made" blocks; a new experiment folder needs its
entry in EXPERIMENTS before the manifest can be written.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"
MANIFEST = RESULTS / "MANIFEST.json"

# experiment folder -> what made its files: "sweep" ran the cells, "report" wrote the tables and plots (and,
# with --archive, copied the cells' small files), "figure" is a benchmark script's own output
EXPERIMENTS: dict[str, dict] = {
    "equal_compute": {
        "doc": "docs/results.md#paper-sizes-at-equal-compute",
        "commands": {
            "sweep": "mamba-policy sweep equal_compute --jobs 1",
            "report": "mamba-policy report sweeps/equal_compute --out results/equal_compute "
                      "--archive results/equal_compute/cells",
        },
    },
    "equal_compute_minutes": {
        "doc": "docs/results.md#paper-sizes-at-equal-compute",
        "commands": {
            "sweep": "mamba-policy sweep equal_compute_minutes --jobs 1",
            "report": "mamba-policy report sweeps/equal_compute_minutes --out results/equal_compute_minutes "
                      "--archive results/equal_compute_minutes/cells",
        },
    },
    "horizon-cpu": {
        "doc": "docs/results.md#the-horizon",
        "commands": {
            "sweep": "mamba-policy sweep horizon --budget cpu --jobs 1",
            "report": "mamba-policy report sweeps/horizon-cpu --out results/horizon-cpu "
                      "--archive results/horizon-cpu/cells",
            "figure": "python benchmarks/horizon_figure.py sweeps/horizon-cpu --out results/horizon-cpu "
                      "--paper-widths",
        },
    },
    "bf16_equal_compute": {
        "doc": "docs/efficiency.md#bf16-training-and-inference",
        "commands": {
            # its fp32 cells are equal_compute's own, restored from that study's archive
            "sweep": "mamba-policy sweep bf16_equal_compute --restore results/equal_compute/cells --jobs 2",
            "report": "mamba-policy report sweeps/bf16_equal_compute --out results/bf16_equal_compute "
                      "--archive results/bf16_equal_compute/cells",
        },
    },
    "main_table_cpu": {
        "doc": "docs/results.md#main-table-at-cpu-scale",
        "commands": {
            "sweep": "mamba-policy sweep main_table_cpu --restore results/equal_compute/cells --jobs 2",
            "report": "mamba-policy report sweeps/main_table_cpu --out results/main_table_cpu "
                      "--archive results/main_table_cpu/cells",
        },
    },
    "main_table-cpu": {
        "doc": "docs/results.md#equal-widths-at-a-400-step-budget",
        "commands": {
            "sweep": "mamba-policy sweep main_table --budget cpu --tasks assembly,stick-push --jobs 2",
            "report": "mamba-policy report sweeps/main_table-cpu --out results/main_table-cpu",
        },
    },
}


def made_by(rel: Path) -> str:
    """Which of its experiment's commands wrote ``rel`` (a path inside the experiment folder)."""
    if rel.parts[0] == "cells":
        return "sweep"
    if rel.name.startswith("horizon."):
        return "figure"
    return "report"


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def build(results: Path = RESULTS) -> dict:
    """The manifest of the files under ``results`` as they are now."""
    files = []
    for path in sorted(p for p in results.rglob("*") if p.is_file() and p != results / MANIFEST.name):
        rel = path.relative_to(results)
        exp = rel.parts[0]
        if exp not in EXPERIMENTS or len(rel.parts) < 2:
            raise ValueError(f"{path} is in no known experiment folder ({', '.join(EXPERIMENTS)}): "
                             "add its commands to EXPERIMENTS in scripts/results_manifest.py")
        files.append({"path": rel.as_posix(), "bytes": path.stat().st_size, "sha256": sha256(path),
                      "made_by": made_by(Path(*rel.parts[1:]))})
    return {"about": "Run files behind the figures of docs/results.md: size, sha256 and the command of its "
                     "experiment that wrote each one. Rewrite with `python scripts/results_manifest.py`.",
            "experiments": EXPERIMENTS, "files": files}


def differences(written: dict, now: dict) -> list[str]:
    """What differs between a manifest and the files, one line each (empty: up to date)."""
    old = {f["path"]: f for f in written.get("files", [])}
    new = {f["path"]: f for f in now["files"]}
    out = [f"{p}: listed but missing" for p in sorted(old.keys() - new.keys())]
    out += [f"{p}: present but not listed" for p in sorted(new.keys() - old.keys())]
    for p in sorted(old.keys() & new.keys()):
        for key in ("bytes", "sha256", "made_by"):
            if old[p].get(key) != new[p][key]:
                out.append(f"{p}: {key} is {new[p][key]}, the manifest says {old[p].get(key)}")
    if written.get("experiments") != now["experiments"]:
        out.append("the experiments' commands differ from scripts/results_manifest.py's EXPERIMENTS")
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--check", action="store_true", help="compare instead of writing; exit 1 on a difference")
    args = p.parse_args(argv)
    now = build()
    if args.check:
        diff = differences(json.loads(MANIFEST.read_text()), now)
        for line in diff:
            print(line)
        print(f"{MANIFEST}: {'out of date' if diff else 'up to date'} ({len(now['files'])} files)")
        return 1 if diff else 0
    MANIFEST.write_text(json.dumps(now, indent=1) + "\n")
    print(f"wrote {MANIFEST} ({len(now['files'])} files)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
