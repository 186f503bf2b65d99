"""What glibc's malloc settings cost a training step: `mamba_policy` (batch 128, Adroit Pen sizes) timed with
glibc's defaults and with `allocator.keep_freed_memory()`, each in fresh processes, alternating.

    python benchmarks/allocator.py            # 3 processes per setting, 6 timed steps each

Prints, per setting, the median step time and the minor page faults per step (getrusage).
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys

CHILD = r"""
import json, resource, statistics, sys, time
import torch
from mamba_policy import allocator
from mamba_policy.bench import TrainStep, _make
if sys.argv[1] == "kept":
    assert allocator.keep_freed_memory()
step = TrainStep(_make("mamba_policy", "adroit/pen", 512, "cpu"), 128, "cpu")
for _ in range(3):
    step()
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
ms = [step()["total"] * 1e3 for _ in range(6)]
faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / 6
print(json.dumps({"ms": statistics.median(ms), "faults": faults}))
"""


def main(processes: int = 3) -> None:
    res: dict[str, list[dict]] = {"default": [], "kept": []}
    for _ in range(processes):
        for mode in res:
            out = subprocess.run([sys.executable, "-c", CHILD, mode], capture_output=True, text=True, check=True)
            res[mode].append(json.loads(out.stdout.strip().splitlines()[-1]))
    for mode, runs in res.items():
        print(f"{mode:8s} step {statistics.median(r['ms'] for r in runs):6.0f} ms (median of {len(runs)} processes), "
              f"{statistics.median(r['faults'] for r in runs):8.0f} minor page faults per step")


if __name__ == "__main__":
    main()
