"""A sweep's cells grouped by task × method, with the statistics over seeds that the report's tables show:
SR_K mean ± population std (the paper's), the final checkpoint's rates and their pooled Wilson interval."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

from ..stats import mean_std, wilson_interval
from .load import KS, CellResult


@dataclass
class GroupStats:
    """One task × method over its seeds."""

    task: str
    method: str
    label: str
    seeds: list[int]
    sr_mean: dict[str, Optional[float]]  # None when a seed had no evaluation during training
    sr_std: dict[str, Optional[float]]
    final_rates: list[float] = field(default_factory=list)
    final_mean: Optional[float] = None
    final_std: Optional[float] = None
    pooled: Optional[dict] = None  # successes, episodes, ci95 over all seeds' final episodes
    gap: dict[str, Optional[float]] = field(default_factory=dict)  # SR_K mean − final mean

    @property
    def n(self) -> int:
        return len(self.seeds)


def group_stats(cells: list[CellResult]) -> GroupStats:
    """Mean ± population std (ddof 0, as the paper) of SR_K over seeds; the final-checkpoint numbers."""
    cells = sorted(cells, key=lambda c: c.seed)
    rated = all(c.history for c in cells)
    sr = {k: mean_std(c.sr[k] for c in cells) if rated else (None, None) for k in KS}
    g = GroupStats(cells[0].task, cells[0].method, cells[0].label, [c.seed for c in cells],
                   {k: sr[k][0] for k in KS}, {k: sr[k][1] for k in KS})
    finals = [c.final for c in cells if c.final]
    if finals and len(finals) == len(cells):
        g.final_rates = [f["success_rate"] for f in finals]
        g.final_mean, g.final_std = mean_std(g.final_rates)
        k, n = sum(f["successes"] for f in finals), sum(f["episodes"] for f in finals)
        g.pooled = {"successes": k, "episodes": n, "ci95": list(wilson_interval(k, n))}
    g.gap = {k: (g.sr_mean[k] - g.final_mean if None not in (g.final_mean, g.sr_mean[k]) else None) for k in KS}
    return g


@dataclass
class Sweep:
    """The finished cells of a sweep grouped by task × method, in the order the report's tables show them
    (the experiment's, then any others sorted)."""

    exp: dict
    cells: list[CellResult]
    unfinished: list[str]
    tasks: list[str]
    methods: list[str]
    groups: dict[tuple[str, str], list[CellResult]]
    stats: dict[tuple[str, str], GroupStats]
    labels: dict[str, str]  # method -> the name the tables show

    @property
    def metric(self) -> str:
        return self.exp.get("metric", "SR_5")

    @property
    def present(self) -> list[tuple[str, str, GroupStats]]:
        """Every task × method that has cells, in table order."""
        return [(t, m, self.stats[(t, m)]) for t in self.tasks for m in self.methods if (t, m) in self.stats]

    @property
    def total(self) -> int:
        """The cells the experiment plans: an archive holds only the finished ones, the plan says how many."""
        planned = len(self.exp.get("tasks", [])) * len(self.exp.get("methods", [])) * len(self.exp.get("seeds", []))
        return max(len(self.cells) + len(self.unfinished), planned)

    def seeded(self, task: str, method: str) -> list[CellResult]:
        """One task × method's cells by seed (none where it has no cell)."""
        return sorted(self.groups.get((task, method), []), key=lambda c: c.seed)


def tabulate(exp: dict, cells: list[CellResult], unfinished: list[str]) -> Sweep:
    """Group the finished cells and compute each group's statistics."""
    tasks, methods = _order(exp, cells)
    groups: dict[tuple[str, str], list[CellResult]] = {}
    for c in cells:
        groups.setdefault((c.task, c.method), []).append(c)
    stats = {key: group_stats(v) for key, v in groups.items()}
    labels = {m: next(c.label for c in cells if c.method == m) for m in methods}
    return Sweep(exp, cells, unfinished, tasks, methods, groups, stats, labels)


def _order(exp: dict, cells: list[CellResult]) -> tuple[list[str], list[str]]:
    tasks = [t for t in exp.get("tasks", []) if any(c.task == t for c in cells)]
    tasks += sorted({c.task for c in cells} - set(tasks))
    methods = [m["name"] for m in exp.get("methods", []) if any(c.method == m["name"] for c in cells)]
    methods += sorted({c.method for c in cells} - set(methods))
    return tasks, methods
