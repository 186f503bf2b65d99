"""Training loss in fp32 and in bf16 (``train.precision``) with the quickstart recipe: the two curves, one run each.

Both runs train ``mamba_policy_small`` with the ``quickstart`` training preset (batch 64, lr 1e-3, 20 demos) for
``--steps`` optimizer steps on the same demonstrations, from the same seed (the same initial weights, batches,
noise and timesteps), with no evaluation; they differ only in the arithmetic of the step. The loss of each
logged step is the MSE of one batch at random diffusion timesteps, noisy on its own, so the comparison is of
running means; the spread between other seeds of one precision is the noise a difference must stand out of
(``--seeds`` adds fp32 runs of further seeds).

    python benchmarks/bf16_loss.py [--steps 1000] [--seeds 0 1]   # writes benchmarks/results/bf16_loss.json
                                                                   # and docs/img/bf16_loss.png
    python benchmarks/bf16_loss.py --smoke --out /tmp/l            # tiny, 10 steps: checks it runs
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def train_run(task: str, precision: str, seed: int, steps: int, data: Path, out: Path, threads: int,
              extra=()) -> dict:
    from mamba_policy.layout import RunLayout
    from mamba_policy.train import load_run_config, train

    run = load_run_config(task, "mamba_policy_small", "quickstart",
                          [f"train.seed={seed}", f"train.max_steps={steps}", "train.eval_every=0",
                           "train.log_every=1", "train.progress=false", f"train.threads={threads}",
                           f"train.precision={precision}", *extra], data=str(data))
    summary = train(run, out)
    rows = [json.loads(line) for line in RunLayout(out).log.read_text().splitlines()]
    loss = [(r["step"], r["loss"]) for r in rows if "loss" in r]
    return {"precision": precision, "seed": seed, "train_seconds": summary["train_seconds"],
            "steps": [s for s, _ in loss], "loss": [v for _, v in loss]}


def running_mean(values: list[float], k: int) -> np.ndarray:
    return np.convolve(values, np.ones(k) / k, mode="valid")


def tail_stats(run: dict, last: int) -> dict:
    tail = run["loss"][-last:]
    return {"mean": statistics.fmean(tail), "sem": statistics.stdev(tail) / len(tail) ** 0.5 if len(tail) > 1 else 0.0}


def plot(runs: list[dict], path: Path, k: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for i, r in enumerate(runs):
        label = f"{r['precision']}, seed {r['seed']} ({r['train_seconds']:.0f} s)"
        color = {"fp32": "C0", "bf16": "C3"}[r["precision"]] if r["seed"] == runs[0]["seed"] else f"C{i + 2}"
        ax.plot(r["steps"], r["loss"], lw=0.5, alpha=0.25, color=color)
        ax.plot(r["steps"][k - 1:], running_mean(r["loss"], k), lw=2, color=color, label=label)
    ax.set_yscale("log")
    ax.set_xlabel("optimizer step")
    ax.set_ylabel(f"diffusion loss (MSE; thin: each step, thick: mean of {k})")
    ax.set_title("mamba_policy_small, quickstart recipe, metaworld/drawer-open: fp32 vs bf16")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="metaworld/drawer-open")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="the first: both precisions; others: fp32")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, help="folder for the runs and bf16_loss.json (default: a temporary "
                    "folder for the runs, benchmarks/results/ for the JSON and docs/img/ for the plot)")
    ap.add_argument("--smoke", action="store_true", help="a tiny policy, 2 demos, 10 steps")
    args = ap.parse_args()
    extra, window = (), 50
    if args.smoke:
        from smoke import TINY  # this folder is on sys.path when the script runs

        args.steps, extra, window = 10, [*(f"policy.{o}" for o in TINY), "policy.num_points=32", "train.demos=2",
                                         "train.batch_size=8"], 3
    work = args.out or Path(tempfile.mkdtemp(prefix="bf16_loss_"))
    results = args.out or ROOT / "benchmarks" / "results"
    picture = (args.out / "bf16_loss.png") if (args.out or args.smoke) else ROOT / "docs" / "img" / "bf16_loss.png"
    data = work / f"demos_{args.task.replace('/', '_')}.zarr"  # collected by the first run, shared by all
    plan = [("fp32", args.seeds[0]), ("bf16", args.seeds[0]), *(("fp32", s) for s in args.seeds[1:])]
    runs = [train_run(args.task, p, s, args.steps, data, work / f"run_{p}_seed{s}", args.threads, extra)
            for p, s in plan]
    last = min(200, args.steps)
    res = {"task": args.task, "steps": args.steps, "threads": args.threads, "window": window,
           "tail_steps": last, "runs": runs, "tail": [{"precision": r["precision"], "seed": r["seed"],
                                                      **tail_stats(r, last)} for r in runs]}
    results.mkdir(parents=True, exist_ok=True)
    (results / "bf16_loss.json").write_text(json.dumps(res, indent=2))
    plot(runs, picture, window)
    for t, r in zip(res["tail"], runs):
        print(f"{t['precision']} seed {t['seed']}: mean loss of the last {last} steps {t['mean']:.4f} "
              f"(± {t['sem']:.4f} s.e.), training {r['train_seconds']:.0f} s")
    print(f"wrote {results / 'bf16_loss.json'} and {picture}")


if __name__ == "__main__":
    main()
