"""Regenerate the README's efficiency table and chart: every preset side by side in one process.

    python benchmarks/efficiency.py    # benchmarks/results/efficiency_{cpu,gpu}.{json,md}, docs/img/efficiency_{cpu,gpu}.png
    python benchmarks/efficiency.py --smoke --out /tmp/eff   # two tiny policies, one round: checks the script runs

Same as `mamba-policy bench --policies mamba_policy mamba_policy_released dp3 simple_dp3 --json ... --markdown
... --plot ...`; kept as a script so the README's numbers have one command that makes them.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from mamba_policy.bench import DEFAULT_POLICIES, markdown_table, plot, run_bench

OUT = Path(__file__).parent / "results"
IMG = Path(__file__).parent.parent / "docs" / "img"
# the sizes of tests/test_bench.py: every figure is measured, none means anything
SMOKE = {"task": "metaworld/drawer-open", "points": 64, "train_batch": 4, "rounds": 1, "train_rounds": 1,
         "steps": [2, 1], "progress": False}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("policies", nargs="*", help=f"presets (default: {' '.join(DEFAULT_POLICIES)})")
    p.add_argument("--out", type=Path, help="folder for the JSON, table and chart (default: benchmarks/results "
                   "and docs/img, what the README quotes)")
    p.add_argument("--smoke", action="store_true",
                   help="mamba_policy_small and dp3_small at tiny sizes on one thread; needs --out")
    args = p.parse_args()
    if args.smoke and not args.out:
        p.error("--smoke needs --out (it must not overwrite the README's numbers)")
    policies = args.policies or (["mamba_policy_small", "dp3_small"] if args.smoke else list(DEFAULT_POLICIES))
    if args.smoke:
        from smoke import one_thread

        one_thread()
    res = run_bench(policies, **(SMOKE if args.smoke else {}))
    out, img = (args.out, args.out) if args.out else (OUT, IMG)
    out.mkdir(parents=True, exist_ok=True)
    device = "gpu" if res["device"].startswith("cuda") else "cpu"
    (out / f"efficiency_{device}.json").write_text(json.dumps(res, indent=2))
    table = markdown_table(res)
    (out / f"efficiency_{device}.md").write_text(table + "\n")
    img.mkdir(parents=True, exist_ok=True)
    plot(res, str(img / f"efficiency_{device}.png"))
    print(table)


if __name__ == "__main__":
    main()
