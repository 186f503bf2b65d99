"""The horizon figure: success and training memory against the prediction horizon T, per policy.

The paper's horizon ablation is a figure (docs/reference.md §9.5): success and GPU memory of Mamba Policy
and DP3 at T = 4, 8, 16, 32. This draws it from a finished (or partly finished) `horizon` sweep: for each
policy and T, the final EMA checkpoint's success (mean over seeds, with the Wilson 95% interval of all
seeds' episodes pooled) and the paper's SR_1; and the peak memory of one training step at the cells'
batch size, measured here on the cells' exact policy configuration (on a GPU: torch's allocated memory
during backward, the paper's kind of number; on a CPU: the growth of the resident set over one step).
``--paper-widths`` also measures the memory of each policy at its preset's own widths and the paper's batch
of 128 (no training there: the sweep's cells may be CPU-sized), drawn dashed.

    MUJOCO_GL=egl python benchmarks/horizon_figure.py sweeps/horizon-cpu --out results/horizon-cpu
    python benchmarks/horizon_figure.py results/horizon-cpu/cells --out /tmp/h --smoke   # tiny memory steps
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import numpy as np
import torch

from mamba_policy.evaluate import wilson_interval
from mamba_policy.layout import SweepLayout

HORIZON = re.compile(r"^policy\.horizon=(\d+)$")


def finished_cells(sweep: Path) -> list[dict]:
    cells = []
    for cell in SweepLayout(sweep).cells():
        if cell.cell_done.is_file():
            rec = json.loads(cell.cell_done.read_text())
            found = [int(m.group(1)) for o in rec["cell"]["overrides"] if (m := HORIZON.match(o))]
            if found:
                cells.append({**rec, "horizon": found[-1]})
    return cells


def success_by_horizon(cells: list[dict]) -> dict[str, dict[int, dict]]:
    """policy preset -> T -> seeds, final mean ± std, pooled successes and interval, SR_1 mean ± std."""
    out: dict[str, dict[int, dict]] = {}
    for c in cells:
        out.setdefault(c["cell"]["preset"], {}).setdefault(c["horizon"], []).append(c)
    table: dict[str, dict[int, dict]] = {}
    for preset, by_t in out.items():
        for t, group in sorted(by_t.items()):
            finals = [g["final_eval"] for g in group if g.get("final_eval")]
            k, n = sum(f["successes"] for f in finals), sum(f["episodes"] for f in finals)
            rates = [f["success_rate"] for f in finals]
            sr1 = [g["summary"]["SR_1"] for g in group if g["summary"].get("eval_history")]
            table.setdefault(preset, {})[t] = {
                "seeds": sorted(g["cell"]["seed"] for g in group), "steps": [g["summary"]["steps"] for g in group],
                "final_mean": float(np.mean(rates)) if rates else None,
                "final_std": float(np.std(rates)) if rates else None,
                "pooled": [k, n, *wilson_interval(k, n)] if n else None,
                "sr1_mean": float(np.mean(sr1)) if sr1 else None, "sr1_std": float(np.std(sr1)) if sr1 else None,
                "label": group[0]["cell"].get("label", preset), "spec": group[0]["cell"]}
    return table


def training_memory(spec: dict, device: str, drop=(), batch: int | None = None, extra=()) -> dict:
    """Peak memory of one training step of the cell's policy at its batch size (``drop``: override
    prefixes to leave out, e.g. the widths, to measure the preset's own; ``extra``: overrides to add)."""
    from mamba_policy.bench_measure import TrainStep, _make
    from mamba_policy.train import load_run_config

    overrides = [*(o for o in spec["overrides"] if not o.startswith(tuple(drop))), *extra]
    run = load_run_config(spec["task"], spec["preset"], spec["train_preset"], overrides)
    c = run.policy
    policy = _make(spec["preset"], spec["task"], c.num_points, device,
                   [o.split(".", 1)[1] for o in overrides if o.startswith("policy.")])
    batch = batch or run.train.batch_size
    step = TrainStep(policy, batch, device)
    step()  # warm-up: first-call allocations are not the steady state
    return {**step.peak_memory_mb(), "batch": batch, "down_dims": list(c.down_dims)}


def draw(table: dict, memory: dict, wide: dict, path: Path, device: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_s, ax_m) = plt.subplots(1, 2, figsize=(10, 3.8))
    for i, (preset, by_t) in enumerate(sorted(table.items())):
        color, ts = f"C{i}", sorted(by_t)
        name = re.sub(r",? ?T=\d+$", "", by_t[ts[0]]["label"])
        xs = [t * 2 ** (0.04 * (2 * i - 1)) for t in ts]  # side by side, so the intervals do not hide each other
        pooled = [by_t[t]["pooled"] for t in ts]
        if all(pooled):
            y = np.array([100 * p[0] / p[1] for p in pooled])
            lo, hi = np.array([100 * p[2] for p in pooled]), np.array([100 * p[3] for p in pooled])
            ax_s.errorbar(xs, y, yerr=[y - lo, hi - y], fmt="o-", color=color, capsize=3,
                          label=f"{name}: final EMA, 95% CI (n={len(by_t[ts[0]]['seeds'])} seeds)")
        sr1 = [by_t[t]["sr1_mean"] for t in ts]
        if all(v is not None for v in sr1):
            ax_s.plot(xs, 100 * np.array(sr1), "s:", color=color, alpha=0.6, ms=4, label=f"{name}: SR_1")
        m0 = memory[preset][ts[0]]
        ax_m.plot(ts, [memory[preset][t]["train_peak_mem_mb"] for t in ts], "o-", color=color,
                  label=f"{name} {m0['down_dims']}, batch {m0['batch']} (trained)")
        if preset in wide:
            w0 = wide[preset][ts[0]]
            ax_m.plot(ts, [wide[preset][t]["train_peak_mem_mb"] for t in ts], "o--", color=color,
                      label=f"{name} {w0['down_dims']}, batch {w0['batch']}")
    for ax in (ax_s, ax_m):
        ax.set_xscale("log", base=2)
        ax.set_xticks(sorted({t for by_t in table.values() for t in by_t}))
        ax.get_xaxis().set_major_formatter(matplotlib.ticker.ScalarFormatter())
        ax.set_xlabel("prediction horizon T")
        ax.grid(alpha=0.3)
    ax_s.set_ylabel("success rate (%)")
    ax_s.set_ylim(-5, 105)
    ax_s.legend(fontsize=7)
    ax_m.set_ylabel("training-step peak memory (MB)")
    ax_m.set_title(f"memory of one training step, {device}", fontsize=9)
    ax_m.set_yscale("log")
    ax_m.set_yticks([50, 100, 200, 500, 1000, 2000, 5000])
    ax_m.get_yaxis().set_major_formatter(matplotlib.ticker.ScalarFormatter())
    ax_m.legend(fontsize=7)
    task = next(iter(next(iter(table.values())).values()))["spec"]["task"]
    ax_s.set_title(task, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def table_lines(table: dict, memory: dict, wide: dict) -> list[str]:
    """The markdown table of success and memory per policy and T (``memory``/``wide``: preset -> T -> the
    measurement of :func:`training_memory`); docs/results.md quotes it, and a test rebuilds it from the cells."""
    lines = ["| policy | T | seeds | final success, mean ± std | pooled [95% CI] | SR_1, mean ± std | "
             "train-step peak MB" + (" | at the preset's widths, batch 128 |" if wide else " |"),
             "|---|---|---|---|---|---|---|" + ("---|" if wide else "")]
    pm = (lambda a, b: "–" if a is None else f"{100 * a:.1f} ± {100 * b:.1f}")  # noqa: E731
    for preset, by_t in sorted(table.items()):
        for t, r in sorted(by_t.items()):
            p, m = r["pooled"], memory[preset][t]
            extra = f" {wide[preset][t]['train_peak_mem_mb']:.0f} |" if wide else ""
            lines.append(f"| `{preset}` | {t} | {', '.join(map(str, r['seeds']))} | {pm(r['final_mean'], r['final_std'])} "
                         f"| {p[0]}/{p[1]} [{100 * p[2]:.1f}, {100 * p[3]:.1f}] | {pm(r['sr1_mean'], r['sr1_std'])} "
                         f"| {m['train_peak_mem_mb']:.0f} |{extra}" if p else
                         f"| `{preset}` | {t} | – | – | – | – | {m['train_peak_mem_mb']:.0f} |{extra}")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sweep", type=Path, help="a `horizon` sweep folder")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--threads", type=int, default=1, help="torch threads for the memory measurement")
    ap.add_argument("--paper-widths", action="store_true",
                    help="also measure each policy's memory at its preset's widths and batch 128")
    ap.add_argument("--smoke", action="store_true",
                    help="measure every memory at tiny widths and batch 2 (checks the script runs; the "
                    "success columns are the sweep's)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    cells = finished_cells(args.sweep)
    if not cells:
        raise SystemExit(f"{args.sweep}: no finished cell with a policy.horizon override yet")
    table = success_by_horizon(cells)
    tiny = {}
    if args.smoke:
        from smoke import TINY

        tiny = {"drop": ("policy.down_dims",), "batch": 2, "extra": [f"policy.{o}" for o in TINY]}
    memory = {p: {t: training_memory(row["spec"], device, **tiny) for t, row in by_t.items()}
              for p, by_t in table.items()}
    wide = ({p: {t: training_memory(row["spec"], device, **(tiny or {"drop": ("policy.down_dims",), "batch": 128}))
                 for t, row in by_t.items()} for p, by_t in table.items()} if args.paper_widths else {})
    args.out.mkdir(parents=True, exist_ok=True)
    draw(table, memory, wide, args.out / "horizon.png", device)
    lines = table_lines(table, memory, wide)
    batch = next(iter(next(iter(memory.values())).values()))["batch"]
    lines += ["", f"Memory: {next(iter(next(iter(memory.values())).values()))['memory_kind']}, batch {batch}, "
              f"{device}, {args.threads} torch thread(s)."]
    (args.out / "horizon.md").write_text("\n".join(lines) + "\n")
    (args.out / "horizon.json").write_text(json.dumps(
        {"device": device, "threads": args.threads,
         "rows": {p: {str(t): {**{k: v for k, v in r.items() if k != "spec"}, "memory": memory[p][t],
                              "memory_preset_widths": wide.get(p, {}).get(t)}
                      for t, r in by_t.items()} for p, by_t in table.items()}}, indent=1))
    print("\n".join(lines))
    print(f"wrote {args.out / 'horizon.png'}, horizon.md and horizon.json")


if __name__ == "__main__":
    main()
