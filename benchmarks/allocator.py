"""What glibc's malloc settings cost a training step: `mamba_policy` (batch 128, Adroit Pen sizes) timed with
glibc's defaults and with `allocator.keep_freed_memory()`, each in fresh processes, alternating.

    python benchmarks/allocator.py            # 3 processes per setting, 6 timed steps each
    python benchmarks/allocator.py --smoke    # one process each, a tiny policy: checks the script runs

Prints, per setting, the median step time and the minor page faults per step (getrusage).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys

# argv: mode, preset, batch, points, timed steps, then policy overrides
CHILD = r"""
import json, resource, statistics, sys, time
import torch
from mamba_policy import allocator
from mamba_policy.bench_measure import TrainStep, _make
mode, preset, batch, points, steps, *overrides = sys.argv[1:]
if mode == "kept":
    assert allocator.keep_freed_memory()
step = TrainStep(_make(preset, "adroit/pen", int(points), "cpu", overrides), int(batch), "cpu")
for _ in range(3):
    step()
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
ms = [step()["total"] * 1e3 for _ in range(int(steps))]
faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / int(steps)
print(json.dumps({"ms": statistics.median(ms), "faults": faults}))
"""
FULL = ["mamba_policy", "128", "512", "6"]
SMOKE = ["mamba_policy_small", "4", "32", "2", "down_dims=[16,32,64]", "diffusion_step_embed_dim=32",
         "encoder_output_dim=16", "state_mlp=[16,16]"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--processes", type=int, default=3, help="fresh processes per setting")
    p.add_argument("--smoke", action="store_true", help="one process each, a tiny policy, one thread")
    args = p.parse_args()
    child_args, processes = (SMOKE, 1) if args.smoke else (FULL, args.processes)
    env = None
    if args.smoke:
        import os

        env = dict(os.environ, OMP_NUM_THREADS="1")
    res: dict[str, list[dict]] = {"default": [], "kept": []}
    for _ in range(processes):
        for mode in res:
            out = subprocess.run([sys.executable, "-c", CHILD, mode, *child_args], capture_output=True, text=True,
                                 env=env)
            if out.returncode:
                raise SystemExit(f"the {mode} process failed:\n{out.stderr[-2000:]}")
            res[mode].append(json.loads(out.stdout.strip().splitlines()[-1]))
    for mode, runs in res.items():
        print(f"{mode:8s} step {statistics.median(r['ms'] for r in runs):6.0f} ms (median of {len(runs)} processes), "
              f"{statistics.median(r['faults'] for r in runs):8.0f} minor page faults per step")


if __name__ == "__main__":
    main()
