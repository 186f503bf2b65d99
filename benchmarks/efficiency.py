"""Regenerate the README's efficiency table and chart: every preset side by side in one process.

    python benchmarks/efficiency.py    # benchmarks/results/efficiency_{cpu,gpu}.{json,md}, docs/img/efficiency_{cpu,gpu}.png

Same as `mamba-policy bench --policies mamba_policy mamba_policy_released dp3 simple_dp3 --json ... --markdown
... --plot ...`; kept as a script so the README's numbers have one command that makes them.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from mamba_policy.bench import DEFAULT_POLICIES, markdown_table, plot, run_bench

OUT = Path(__file__).parent / "results"
IMG = Path(__file__).parent.parent / "docs" / "img"


def main() -> None:
    policies = sys.argv[1:] or list(DEFAULT_POLICIES)
    res = run_bench(policies)
    OUT.mkdir(parents=True, exist_ok=True)
    device = "gpu" if res["device"].startswith("cuda") else "cpu"
    (OUT / f"efficiency_{device}.json").write_text(json.dumps(res, indent=2))
    table = markdown_table(res)
    (OUT / f"efficiency_{device}.md").write_text(table + "\n")
    IMG.mkdir(parents=True, exist_ok=True)
    plot(res, str(IMG / f"efficiency_{device}.png"))
    print(table)


if __name__ == "__main__":
    main()
