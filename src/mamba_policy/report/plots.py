"""The report's plots: success during training (against epochs, or against training minutes when the cells
ran under a time budget) and the per-task bars of the paper's metric against the final checkpoint; for a
run on recorded data, its held-out actions predicted against recorded and their error by chunk position.

matplotlib is imported when a plot is drawn, not with the module: reading a sweep or a run does not need it."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np


def _pyplot():
    """matplotlib's pyplot on the file-only Agg backend (no display is needed, or wanted, on a server)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def budget_minutes(cell, h: dict) -> float:
    """Training minutes (on the run's budget clock) at which evaluation ``h`` ran; runs that did not record it
    are placed by their share of the steps."""
    key = "train_cpu_seconds" if (cell.budget or {}).get("budget_clock") == "cpu" else "train_seconds"
    if key in h:
        return h[key] / 60
    return h["step"] / max(1, cell.steps) * cell.budget_seconds / 60


def _series(cells, timed: bool) -> tuple[list[float], list[list[float]]]:
    """x positions and the seeds' success rates there: by epoch, or (time budgets, where seeds evaluate at
    slightly different epochs) by the order of the evaluations, at their mean training minute."""
    if not timed:
        epochs = sorted({h["epoch"] for c in cells for h in c.history})
        return epochs, [[h["success_rate"] for c in cells for h in c.history if h["epoch"] == e] for e in epochs]
    n = max((len(c.history) for c in cells), default=0)
    xs, per = [], []
    for i in range(n):
        at = [(budget_minutes(c, c.history[i]), c.history[i]["success_rate"]) for c in cells if len(c.history) > i]
        xs.append(float(np.mean([x for x, _ in at])))
        per.append([r for _, r in at])
    return xs, per


def _grid(n: int) -> tuple[int, int]:
    """Rows and columns of one panel per task, up to three a row."""
    cols = min(3, n)
    return math.ceil(n / cols), cols


def draw_curves(groups: dict, stats: dict, tasks, methods, labels, path: Path) -> None:
    plt = _pyplot()
    rows, cols = _grid(len(tasks))
    fig, axes = plt.subplots(rows, cols, figsize=(max(6.5, 5.2 * cols), 3.8 * rows), squeeze=False)
    every = [c for cells in groups.values() for c in cells]
    timed = bool(every) and all(c.budget for c in every)
    for ax, task in zip(axes.flat, tasks):
        drawn = False
        for i, m in enumerate(methods):
            if groups.get((task, m)):
                drawn |= _curve(ax, groups[(task, m)], stats[(task, m)], labels[m], f"C{i % 10}", timed)
        ax.set_title(task)
        ax.set_xlabel(f"training minutes ({every[0].budget.get('budget_clock', 'wall')} clock)" if timed
                      else "epoch")
        ax.set_ylabel("success rate (%)")
        ax.set_ylim(-5, 105)
        ax.grid(alpha=0.3)
        if drawn:
            ax.legend(fontsize=7, loc="lower right")
        else:
            ax.text(0.5, 0.5, "no evaluations", ha="center", va="center", transform=ax.transAxes)
    for ax in list(axes.flat)[len(tasks):]:
        ax.axis("off")
    fig.suptitle("Success during training: mean over seeds, band ± population std\n"
                 "◇ final EMA checkpoint, mean over seeds with the pooled 95% interval", fontsize=9)
    fig.tight_layout()
    _save(fig, path)


def _curve(ax, cells, g, label: str, color: str, timed: bool) -> bool:
    """One method's mean success over seeds with its ± std band, and its final checkpoint; whether it drew."""
    drawn = False
    epochs, per = _series(cells, timed)
    if epochs:
        mean = np.array([np.mean(v) for v in per]) * 100
        std = np.array([np.std(v) for v in per]) * 100
        ax.plot(epochs, mean, "o-", ms=3, lw=1.6, color=color, label=f"{label} (n={len(cells)})")
        ax.fill_between(epochs, np.clip(mean - std, 0, 100), np.clip(mean + std, 0, 100), color=color,
                        alpha=0.18, lw=0)
        drawn = True
    if g.pooled:
        x = (max(budget_minutes(c, {"step": c.steps}) for c in cells) if timed
             else max(c.epochs for c in cells))
        lo, hi = g.pooled["ci95"]
        y = 100 * g.final_mean
        ax.errorbar([x], [y], yerr=[[max(0.0, y - 100 * lo)], [max(0.0, 100 * hi - y)]], fmt="D", mfc="white",
                    color=color, capsize=3, label=f"{label}: final EMA" if not epochs else None)
        drawn = True
    return drawn


def draw_bars(groups, stats: dict, tasks, methods, labels, metric: str, path: Path) -> None:
    plt = _pyplot()
    rows, cols = _grid(len(tasks))
    width = max(4.0, 1.1 * len(methods) + 1.5)
    fig, axes = plt.subplots(rows, cols, figsize=(width * cols, 3.8 * rows), squeeze=False)
    for ax, task in zip(axes.flat, tasks):
        present = [m for m in methods if (task, m) in stats]
        for j, m in enumerate(present):
            _bar_pair(ax, j, stats[(task, m)], groups[(task, m)], metric)
        ax.set_xticks(np.arange(len(present)), [labels[m] for m in present], rotation=20 if len(present) > 3 else 0,
                      ha="right" if len(present) > 3 else "center", fontsize=8)
        ax.set_xlim(-0.7, len(present) - 0.3)
        ax.set_ylim(0, 122)
        ax.set_yticks(range(0, 101, 20))
        ax.set_ylabel("success rate (%)")
        ax.set_title(task)
        ax.grid(axis="y", alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="upper center", ncol=2, frameon=False)
    for ax in list(axes.flat)[len(tasks):]:
        ax.axis("off")
    fig.suptitle("Per task: the paper's metric against the final checkpoint (dots: seeds)", fontsize=9)
    fig.tight_layout()
    _save(fig, path)


def _bar_pair(ax, j: int, g, cells, metric: str) -> None:
    """At x = ``j``: the paper's metric (mean ± std, seeds as dots) left, the final checkpoint right."""
    if g.sr_mean[metric] is not None:
        ax.bar(j - 0.2, 100 * g.sr_mean[metric], 0.38, yerr=100 * g.sr_std[metric], capsize=3, color="C0",
               label=f"{metric} ± std" if j == 0 else None)
        ax.scatter(np.full(len(cells), j - 0.2), [100 * c.sr[metric] for c in cells], s=10, color="k", zorder=3)
    if g.pooled:
        lo, hi = g.pooled["ci95"]
        y = 100 * g.final_mean
        ax.bar(j + 0.2, y, 0.38, yerr=[[max(0.0, y - 100 * lo)], [max(0.0, 100 * hi - y)]], capsize=3, color="C1",
               label="final EMA, 95% CI" if j == 0 else None)
        ax.scatter(np.full(len(g.final_rates), j + 0.2), np.array(g.final_rates) * 100, s=10, color="k", zorder=3)


def draw_offline_actions(arrays: dict, path: Path, title: str = "", max_dims: int = 12) -> Path:
    """Predicted against recorded actions over one held-out episode, a panel per action dimension: the
    recorded actions, the first action of each predicted chunk, and each chunk's last action at the step it
    is for (how far the plan drifts within a chunk)."""
    plt = _pyplot()
    episode = int(arrays["episode"][0])
    rows = np.flatnonzero(arrays["episode"] == episode)
    steps, pred, target, mask = (arrays[k][rows] for k in ("step", "pred", "target", "mask"))
    dims = min(pred.shape[-1], max_dims)
    cols = min(4, dims)
    nrows = math.ceil(dims / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(3.2 * cols, 2.3 * nrows), squeeze=False)
    last = pred.shape[1] - 1
    for d in range(dims):
        ax = axes[d // cols][d % cols]
        ax.plot(steps, target[:, 0, d], color="black", lw=1.4, label="recorded")
        ax.plot(steps, pred[:, 0, d], color="tab:blue", lw=1.0, marker=".", ms=3, label="predicted, chunk start")
        ok = mask[:, last]
        if ok.any() and last > 0:
            ax.plot(steps[ok] + last, pred[ok, last, d], color="tab:orange", lw=0.8, ls="--",
                    label=f"predicted, chunk position {last}")
        ax.set_title(f"action {d}", fontsize=8)
        ax.tick_params(labelsize=7)
    for d in range(dims, nrows * cols):
        axes[d // cols][d % cols].axis("off")
    axes[0][0].legend(fontsize=6, loc="best")
    fig.suptitle(f"{title + ': ' if title else ''}held-out episode {episode}, predicted against recorded actions "
                 f"(x: step)", fontsize=9)
    fig.tight_layout()
    _save(fig, path)
    return path


def draw_offline_errors(metrics: dict, path: Path, title: str = "") -> Path:
    """MSE and MAE of the held-out chunks by position in the chunk (action units)."""
    plt = _pyplot()
    k = np.arange(len(metrics["mse_by_position"]))
    fig, ax = plt.subplots(1, 2, figsize=(8, 3))
    for a, key, name in ((ax[0], "mse_by_position", "MSE"), (ax[1], "mae_by_position", "MAE")):
        a.bar(k, metrics[key], color=["tab:blue" if i < metrics["n_action_steps"] else "tab:gray" for i in k])
        if key == "mse_by_position" and metrics.get("hold_mse_by_position"):
            a.plot(k, metrics["hold_mse_by_position"], color="black", marker="_", ls=":",
                   label="holding the command in force")
            a.legend(fontsize=7)
        a.set_xticks(k)
        a.set_xlabel("position in the chunk (blue: executed)", fontsize=8)
        a.set_ylabel(f"{name} (action units)", fontsize=8)
        a.tick_params(labelsize=7)
    fig.suptitle(f"{title + ': ' if title else ''}held-out action error by chunk position "
                 f"({metrics['windows']} chunks)", fontsize=9)
    fig.tight_layout()
    _save(fig, path)
    return path


def _save(fig, path: Path) -> None:
    """Write the figure atomically (a reader never sees half a PNG), then free it."""
    plt = _pyplot()
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        fig.savefig(tmp, dpi=110, format="png")
        os.replace(tmp, path)
    finally:
        plt.close(fig)
