"""`mamba-policy report`: the tables and plots of a sweep, with the paper's metric beside the honest one.

The paper's metric is SR_K, the mean of the K best evaluation success rates seen during one training run,
averaged over seeds with the **population** std (docs/reference.md §7.2). It selects checkpoints with the same
episodes it reports on, so it is optimistic. The honest metric is the success rate of the final EMA
checkpoint on ``final_eval_episodes`` episodes that no training evaluation used, per seed with its Wilson 95%
interval, and its mean over seeds. The report shows both and their gap (SR_K − final, percentage points).

Reads a sweep folder (``sweep.json`` and the cells' ``cell_done.json``) and writes ``report.md``,
``table.csv`` (one row per task × method), ``cells.csv`` (one row per seed), ``training_curves.png`` and
``bars.png``. Rates in the CSV files are fractions; the Markdown shows percentages.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np

from .fileio import atomic_write_text
from .layout import RunLayout, SweepLayout
from .report_plots import draw_bars, draw_curves

KS = ("SR_5", "SR_3", "SR_1")  # the paper's column order (Tables III and IV)


@dataclass
class CellResult:
    task: str
    method: str
    label: str
    seed: int
    sr: dict[str, Optional[float]]  # None: no evaluation ran during training
    history: list[dict]
    steps: int
    epochs: int
    train_seconds: float
    final: Optional[dict] = None  # success_rate, successes, episodes, ci95
    train_cpu_seconds: float = 0.0
    budget: Optional[dict] = None  # max_minutes and budget_clock of a run trained under a time budget
    machine: Optional[dict] = None  # what trained it (summary.json "machine"; absent in older runs)
    preset: Optional[str] = None  # the policy preset: the network, whatever steps the method trains it for

    @property
    def budget_seconds(self) -> float:
        """Training seconds on the clock the run's budget counted (wall when it had none)."""
        return self.train_cpu_seconds if (self.budget or {}).get("budget_clock") == "cpu" else self.train_seconds

    @property
    def cpu_per_step(self) -> Optional[float]:
        """The training process's CPU seconds a step; None where the run did not record its CPU time."""
        return self.train_cpu_seconds / self.steps if self.train_cpu_seconds and self.steps else None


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


def _wilson(k: float, n: int) -> tuple[float, float]:
    from .evaluate import wilson_interval

    return wilson_interval(k, n)


def load_sweep(sweep_dir: str | os.PathLike) -> tuple[dict, list[CellResult], list[str]]:
    """The experiment record, the finished cells and the names of the unfinished ones."""
    root = Path(sweep_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"no sweep folder {root}")
    sweep = SweepLayout(root)
    exp = _read_record(sweep.spec, lambda r: r["experiment"]) if sweep.spec.is_file() else {}
    # the experiment's label names a method; a cell's record keeps the one it ran under, which may be older
    named = {m["name"]: m["label"] for m in exp.get("methods", []) if m.get("label")}
    done, unfinished = [], []
    for cell in sweep.cells():
        if not cell.cell_done.is_file():
            unfinished.append(cell.root.name)
            continue
        done.append(_read_record(cell.cell_done, lambda rec: _cell_result(rec, named)))
    if not done and not unfinished:
        raise FileNotFoundError(f"{root} holds no sweep cells (no */{RunLayout.CELL_SPEC}); "
                                "run `mamba-policy sweep` first")
    return exp, done, unfinished


def _read_record(path: Path, parse):
    """``parse`` of the JSON in ``path``, or one line naming the file: a damaged or hand-edited record
    (truncated, not JSON, a key missing, a value of the wrong type) is the file's problem, not a bug."""
    try:
        return parse(json.loads(path.read_text()))
    except RecursionError:
        raise ValueError(f"{path} is damaged: nested too deeply") from None
    except KeyError as err:
        raise ValueError(f"{path} is damaged: it lacks the key {err}") from None
    except (UnicodeDecodeError, json.JSONDecodeError, TypeError, ValueError, AttributeError) as err:
        raise ValueError(f"{path} is damaged: {' '.join(str(err).split())[:200] or type(err).__name__}") from None


def _cell_result(rec: dict, named: dict) -> CellResult:
    c, s = rec["cell"], rec["summary"]
    return CellResult(c["task"], c["method"], named.get(c["method"]) or c.get("label") or c["method"],
                      int(c["seed"]),
                      {k: float(s[k]) if s.get("eval_history") else None for k in KS},
                      s.get("eval_history", []), int(s["steps"]),
                      int(s["epochs"]), float(s.get("train_seconds", 0.0)), rec.get("final_eval"),
                      float(s.get("train_cpu_seconds", 0.0)),
                      {k: s[k] for k in ("max_minutes", "budget_clock")} if s.get("max_minutes") else None,
                      s.get("machine"), c.get("preset"))


def _order(exp: dict, cells: list[CellResult]) -> tuple[list[str], list[str]]:
    tasks = [t for t in exp.get("tasks", []) if any(c.task == t for c in cells)]
    tasks += sorted({c.task for c in cells} - set(tasks))
    methods = [m["name"] for m in exp.get("methods", []) if any(c.method == m["name"] for c in cells)]
    methods += sorted({c.method for c in cells} - set(methods))
    return tasks, methods


def group_stats(cells: list[CellResult]) -> GroupStats:
    """Mean ± population std (ddof 0, as the paper) of SR_K over seeds; the final-checkpoint numbers."""
    cells = sorted(cells, key=lambda c: c.seed)
    rated = all(c.history for c in cells)
    g = GroupStats(cells[0].task, cells[0].method, cells[0].label, [c.seed for c in cells],
                   {k: float(np.mean([c.sr[k] for c in cells])) if rated else None for k in KS},
                   {k: float(np.std([c.sr[k] for c in cells])) if rated else None for k in KS})
    finals = [c.final for c in cells if c.final]
    if finals and len(finals) == len(cells):
        g.final_rates = [f["success_rate"] for f in finals]
        g.final_mean, g.final_std = float(np.mean(g.final_rates)), float(np.std(g.final_rates))
        k, n = sum(f["successes"] for f in finals), sum(f["episodes"] for f in finals)
        g.pooled = {"successes": k, "episodes": n, "ci95": list(_wilson(k, n))}
    g.gap = {k: (g.sr_mean[k] - g.final_mean if None not in (g.final_mean, g.sr_mean[k]) else None) for k in KS}
    return g


def budget_section(groups: dict, present: list, labels: dict) -> list[str]:
    """What each method got out of a time budget: its steps, epochs and time per step, and the wall time."""
    rows = []
    for t, m, _ in present:
        cells = groups[(t, m)]
        b = [c.budget for c in cells if c.budget]
        if not b:
            rows.append([t, labels[m], "no budget", *["–"] * 5])
            continue
        clock = b[0].get("budget_clock", "wall")
        spent = [c.budget_seconds for c in cells]
        steps = [c.steps for c in cells]
        rows.append([t, labels[m], f"{b[0]['max_minutes']:g} min ({clock})",
                     f"{int(np.median(steps))} ({min(steps)}–{max(steps)})",
                     f"{int(np.median([c.epochs for c in cells]))}",
                     f"{1000 * float(np.median([s / max(1, n) for s, n in zip(spent, steps)])):.0f}",
                     f"{float(np.median(spent)) / 60:.1f}",
                     f"{float(np.median([c.train_seconds for c in cells])) / 60:.1f}"])
    header = ["Task", "Method", "budget", "steps, median (range)", "epochs", "ms / step", "training min",
              "wall min"]
    return ["## What each method reached in its training budget", "",
            "Medians over seeds. Training time counts batches, forward, backward, optimizer and EMA, not the "
            "evaluations or checkpoint writes; on the cpu clock it is the training process's CPU time, which "
            "other work on the machine does not inflate (the wall minutes do include waiting for a core).", "",
            _md_table(header, rows), ""]


def view_sections(views: list[dict], groups: dict, stats: dict, tasks: list, methods: list, labels: dict,
                  metric: str) -> list[str]:
    """The experiment's views: one table each over some of its methods (e.g. equal compute, equal steps),
    with what a reader compares them by: steps, CPU time a step, the paper's metric and the final success."""
    lines = []
    for v in views:
        chosen = [m for m in v.get("methods", []) if m in methods]
        rows = []
        for t in tasks:
            for m in chosen:
                g = stats.get((t, m))
                if g is None:
                    continue
                cells = groups[(t, m)]
                steps = sorted({c.steps for c in cells})
                cpu = [c.cpu_per_step for c in cells if c.cpu_per_step is not None]
                rows.append([t, labels[m], ", ".join(map(str, g.seeds)), "/".join(map(str, steps)),
                             f"{float(np.median(cpu)):.2f}" if cpu else "–",
                             _pm(g.sr_mean[metric], g.sr_std[metric]), _pm(g.final_mean, g.final_std),
                             _pooled(g)])
        if not rows:
            continue
        lines += [f"## {v['title']}", ""]
        if v.get("note"):
            lines += [v["note"], ""]
        lines += [_md_table(["Task", "Method", "seeds", "steps", "CPU s / step, median", f"{metric}, mean ± std",
                             "final, mean ± std", "final pooled [95% CI]"], rows), ""]
    if lines:
        lines += ["CPU s / step: the training process's CPU seconds a step on whichever machine ran the cell (the "
                  "Cells table gives each one's matmul rate); compare them within one machine.", ""]
    return lines


def machine_name(machine: Optional[dict]) -> str:
    """A machine as its run recorded it: chip name, instruction set and training threads."""
    if not machine:
        return "not recorded"
    threads = machine.get("threads")
    return (f"{machine.get('device', '?')} ({machine.get('cpu_capability', '?')})"
            + (f", {threads} thread{'s' if threads != 1 else ''}" if threads else ""))


def machine_section(cells: list[CellResult], exp: dict, methods: list[str], labels: dict) -> list[str]:
    """CPU seconds a training step per machine and network, with the first network's median over each:
    a step's cost is the network's, not the method's, so cells that train one network for different step
    counts pool, and ratios are only taken within one machine."""
    timed = [c for c in cells if c.cpu_per_step is not None]
    if not timed:
        return []
    presets = {m["name"]: m.get("preset") for m in exp.get("methods", [])}
    network = {m: presets.get(m) or next((c.preset for c in cells if c.method == m and c.preset), m) for m in methods}
    nets: list[str] = []  # in the experiment's method order; a network is named after its first method
    net_label: dict[str, str] = {}
    for m in methods:
        if network[m] not in nets:
            nets.append(network[m])
            net_label[network[m]] = labels[m]
    per: dict[tuple[str, str], list[float]] = {}
    for c in timed:
        per.setdefault((machine_name(c.machine), network[c.method]), []).append(c.cpu_per_step)
    machines = sorted({k[0] for k in per}, key=lambda n: (n == "not recorded", n))
    base = nets[0]
    rows = []
    for mach in machines:
        ref = per.get((mach, base))
        for n in nets:
            v = per.get((mach, n))
            if not v:
                continue
            med = float(np.median(v))
            ratio = f"{float(np.median(ref)) / med:.1f}" if ref and n != base else "–"
            rows.append([mach, net_label[n], str(len(v)), f"{med:.2f}", f"{min(v):.2f}–{max(v):.2f}", ratio])
    return ["## CPU seconds a training step, per machine", "",
            "Medians over the cells each machine trained, by network (methods that train one network for "
            f"different step counts pool); the last column is {net_label[base]}'s median on the same machine "
            "over this one's. The spread within a row is the machine's load.", "",
            _md_table(["Machine", "Network", "cells", "CPU s / step, median", "range",
                       f"{net_label[base]} ÷ this"], rows), ""]


def _pct(x: Optional[float]) -> str:
    return "–" if x is None else f"{100 * x:.1f}"


def _pm(mean: Optional[float], std: Optional[float]) -> str:
    return "–" if mean is None else f"{100 * mean:.1f} ± {100 * std:.1f}"


def _ci(lo_hi) -> str:
    lo, hi = lo_hi
    return f"[{100 * lo:.1f}, {100 * hi:.1f}]"


def _pooled(g: GroupStats) -> str:
    """All seeds' final episodes together: successes/episodes [Wilson 95% CI]."""
    if g.pooled is None:
        return "–"
    return f"{g.pooled['successes']}/{g.pooled['episodes']} {_ci(g.pooled['ci95'])}"


def _headers(tasks: list[str]) -> dict[str, str]:
    names = [t.split("/", 1)[1] for t in tasks]
    return {t: ("-".join(w.capitalize() for w in n.split("-")) if names.count(n) == 1 else t)
            for t, n in zip(tasks, names)}


def _md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _csv_text(header: list[str], rows: list[list[Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow(["" if v is None else (round(v, 6) if isinstance(v, float) else v) for v in r])
    return buf.getvalue()


# ------------------------------------------------------------------------------------------------ report


def make_report(sweep_dir: str | os.PathLike, out: str | os.PathLike | None = None) -> dict:
    """Write report.md, table.csv, cells.csv and the two plots; returns their paths and the statistics."""
    exp, cells, unfinished = load_sweep(sweep_dir)
    root = Path(sweep_dir)
    out_dir = Path(out) if out else SweepLayout(root).report
    out_dir.mkdir(parents=True, exist_ok=True)
    metric = exp.get("metric", "SR_5")
    if not cells:
        raise ValueError(f"no cell of {root} has finished yet ({len(unfinished)} unfinished); rerun the sweep")
    tasks, methods = _order(exp, cells)
    groups: dict[tuple[str, str], list[CellResult]] = {}
    for c in cells:
        groups.setdefault((c.task, c.method), []).append(c)
    stats = {key: group_stats(v) for key, v in groups.items()}
    labels = {m: next(c.label for c in cells if c.method == m) for m in methods}
    heads = _headers(tasks)
    present = [(t, m, stats[(t, m)]) for t in tasks for m in methods if (t, m) in stats]  # in table order

    name = exp.get("name") or root.name
    budget = exp.get("budget")
    lines = [f"# {name}" + (f" (budget {budget})" if budget else " (full budget)"), ""]
    if exp.get("description"):
        lines += [exp["description"], ""]
    if budget and exp.get("budgets", {}).get(budget, {}).get("description"):
        lines += [f"Budget {budget}: {exp['budgets'][budget]['description']}.", ""]
    # an archive holds only finished cells: the experiment's plan says how many there are to finish
    planned = len(exp.get("tasks", [])) * len(exp.get("methods", [])) * len(exp.get("seeds", []))
    total = max(len(cells) + len(unfinished), planned)
    lines += [f"Cells finished: {len(cells)} of {total}. Train preset `{exp.get('train_preset', '?')}`"
              + (f", overrides `{' '.join(exp['overrides'])}`" if exp.get("overrides") else "")
              + f". Paper reference: {exp.get('paper') or 'none given'}.", ""]
    seed_sets = {tuple(g.seeds) for g in stats.values()}
    if len(seed_sets) > 1:
        lines += ["**Not every task × method has the same seeds** (see the seeds columns): compare with care.", ""]

    # the paper's metric, in the shape of Tables I/II: methods × tasks
    lines += [f"## The paper's metric: {metric} (%), mean ± population std over seeds", "",
              f"{metric} = mean of the {metric[-1]} best evaluation success rates seen during a run "
              "(fewer evaluations: all of them), per seed; then mean ± std (ddof 0) over seeds.", ""]
    rows = []
    for m in methods:
        row = [labels[m]]
        vals = []
        for t in tasks:
            g = stats.get((t, m))
            row.append(_pm(g.sr_mean[metric], g.sr_std[metric]) if g else "–")
            if g and g.sr_mean[metric] is not None:
                vals.append(g.sr_mean[metric])
        row.append(_pct(float(np.mean(vals))) if len(vals) == len(tasks) else "–")
        rows.append(row)
    lines += [_md_table(["Method", *[heads[t] for t in tasks], "Avg"], rows), ""]
    if any(g.sr_mean[metric] is None for g in stats.values()):
        lines += ["– : no evaluation ran during training (train.eval_every 0), so there is no SR_K.", ""]

    # SR_5 / SR_3 / SR_1 per task, in the shape of Tables III/IV
    lines += ["## SR_5 / SR_3 / SR_1 per task (%), mean ± population std over seeds", ""]
    for t in tasks:
        rows = []
        for m in methods:
            g = stats.get((t, m))
            if g:
                rows.append([labels[m], *[_pm(g.sr_mean[k], g.sr_std[k]) for k in KS], ", ".join(map(str, g.seeds))])
        lines += [f"### {t}", "", _md_table(["Method", *KS, "seeds"], rows), ""]

    # the honest metric
    n_eps = sorted({c.final["episodes"] for c in cells if c.final})
    lines += ["## The honest metric: the final EMA checkpoint on fresh episodes", ""]
    if n_eps:
        lines += [f"Success of `checkpoints/last` (the EMA weights at the end of training, not a selected one) on "
                  f"{'/'.join(map(str, n_eps))} episodes per seed from an evaluation stream that training's "
                  "checks did not use; per seed with its Wilson 95% interval, then mean ± population std over "
                  "seeds and the Wilson interval of all seeds' episodes pooled (it ignores seed-to-seed "
                  f"variation). Gap = {metric} − final mean, in percentage points.", ""]
        if n_eps[0] < 100:
            lines += [f"Only {n_eps[0]} final episodes per seed (the honest number wants ≥ 100): the intervals "
                      "are wide.", ""]
        rows = []
        for t, m, g in present:
            if g.pooled is None:
                rows.append([t, labels[m], "not evaluated", "–", "–", _pct(g.sr_mean[metric]), "–"])
                continue
            finals = [c.final for c in sorted(groups[(t, m)], key=lambda c: c.seed)]
            per = "; ".join(f"s{c.seed}: {_pct(f['success_rate'])} {_ci(f['ci95'])}"
                            for c, f in zip(sorted(groups[(t, m)], key=lambda c: c.seed), finals))
            rows.append([t, labels[m], per, _pm(g.final_mean, g.final_std),
                         _pooled(g),
                         _pct(g.sr_mean[metric]),
                         "–" if g.gap[metric] is None else f"{100 * g.gap[metric]:+.1f}"])
        lines += [_md_table(["Task", "Method", "final success per seed [95% CI]", "mean ± std", "pooled [95% CI]",
                             metric, "gap"], rows), ""]
    else:
        lines += ["No cell ran a final evaluation (final_eval_episodes was 0): only the paper's metric is "
                  "available.", ""]

    lines += view_sections(exp.get("views") or [], groups, stats, tasks, methods, labels, metric)
    lines += machine_section(cells, exp, methods, labels)
    if any(c.budget for c in cells):
        lines += budget_section(groups, present, labels)

    curves, bars = out_dir / "training_curves.png", out_dir / "bars.png"
    draw_curves(groups, stats, tasks, methods, labels, curves)
    draw_bars(groups, stats, tasks, methods, labels, metric, bars)
    lines += ["## Plots", "", f"![success during training]({curves.name})", "", f"![per task]({bars.name})", ""]

    lines += ["## Cells", "", "train s: wall seconds of training; CPU s: the training process's CPU seconds; "
              "GFLOP/s: the machine's 1024² fp32 matmul rate on the run's threads, measured when training ended "
              "(– where the run did not record it), which tells apart chips that share a name.", ""]
    rows = []
    for t in tasks:
        for m in methods:
            for c in sorted(groups.get((t, m), []), key=lambda c: c.seed):
                f = c.final
                gflops = (c.machine or {}).get("fp32_matmul_gflops")
                rows.append([t, labels[m], str(c.seed), str(c.steps), str(c.epochs), f"{c.train_seconds:.0f}",
                             f"{c.train_cpu_seconds:.0f}" if c.train_cpu_seconds else "–",
                             f"{gflops:.0f}" if gflops else "–",
                             str(len(c.history)), *[_pct(c.sr[k]) for k in KS],
                             f"{_pct(f['success_rate'])} ({f['successes']}/{f['episodes']})" if f else "–"])
    lines += [_md_table(["Task", "Method", "seed", "steps", "epochs", "train s", "CPU s", "GFLOP/s", "evals", *KS,
                         "final"], rows), ""]
    if unfinished:
        lines += [f"Unfinished ({len(unfinished)}): " + ", ".join(f"`{u}`" for u in unfinished), ""]
    if total > len(cells) + len(unfinished):
        lines += [f"Not started, or not in this folder: {total - len(cells) - len(unfinished)}.", ""]
    atomic_write_text(out_dir / "report.md", "\n".join(lines))

    header = ["task", "method", "label", "seeds", "n_seeds"]
    for k in KS:
        header += [f"{k}_mean", f"{k}_std"]
    header += ["final_mean", "final_std", "final_pooled_successes", "final_pooled_episodes",
               "final_pooled_ci95_lo", "final_pooled_ci95_hi", *[f"gap_{k}" for k in KS]]
    rows = []
    for t, m, g in present:
        r: list[Any] = [t, m, g.label, " ".join(map(str, g.seeds)), g.n]
        for k in KS:
            r += [g.sr_mean[k], g.sr_std[k]]
        p = g.pooled or {}
        r += [g.final_mean, g.final_std, p.get("successes"), p.get("episodes"),
              *(p.get("ci95") or [None, None]), *[g.gap[k] for k in KS]]
        rows.append(r)
    atomic_write_text(out_dir / "table.csv", _csv_text(header, rows))

    header = ["task", "method", "label", "seed", "steps", "epochs", "train_seconds", "evaluations", *KS,
              "final_success_rate", "final_successes", "final_episodes", "final_ci95_lo", "final_ci95_hi"]
    rows = []
    for c in sorted(cells, key=lambda c: (tasks.index(c.task), methods.index(c.method), c.seed)):
        f = c.final or {}
        rows.append([c.task, c.method, c.label, c.seed, c.steps, c.epochs, c.train_seconds, len(c.history),
                     *[c.sr[k] for k in KS], f.get("success_rate"), f.get("successes"), f.get("episodes"),
                     *(f.get("ci95") or [None, None])])
    atomic_write_text(out_dir / "cells.csv", _csv_text(header, rows))
    return {"markdown": str(out_dir / "report.md"), "table_csv": str(out_dir / "table.csv"),
            "cells_csv": str(out_dir / "cells.csv"), "plots": [str(curves), str(bars)],
            "stats": stats, "unfinished": unfinished}


def archive_cells(sweep_dir: str | os.PathLike, dest: str | os.PathLike) -> list[Path]:
    """Copy what the tables need of each finished cell (specs, log, summary, final evaluation; no
    checkpoints) and ``sweep.json`` into ``dest``: a folder small enough to commit, from which ``report``
    rebuilds the same tables."""
    import shutil

    root, dest = Path(sweep_dir), Path(dest)
    copied = []
    for cell in SweepLayout(root).cells():
        if not cell.cell_done.is_file():
            continue
        for src in (cell.cell_spec, cell.cell_done, cell.run_spec, cell.summary, cell.log, cell.final_eval_info):
            if src.is_file():
                target = dest / src.relative_to(root)
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(src, target)
                copied.append(target)
    if SweepLayout(root).spec.is_file():
        dest.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(SweepLayout(root).spec, SweepLayout(dest).spec)
    return copied


def _run(args: argparse.Namespace) -> int:
    if args.archive:
        kept = archive_cells(args.sweep_dir, args.archive)
        print(f"copied {len(kept)} small files of the finished cells into {args.archive}")
    res = make_report(args.sweep_dir, args.out)
    for key in ("markdown", "table_csv", "cells_csv"):
        print(f"wrote {res[key]}")
    for p in res["plots"]:
        print(f"wrote {p}")
    if res["unfinished"]:
        print(f"{len(res['unfinished'])} cell(s) unfinished; rerun the sweep to complete them")
    return 0


def add_cli(sub) -> None:
    p = sub.add_parser(
        "report", help="tables and plots of a sweep: the paper's SR_K and the final checkpoint's success",
        description="Read a sweep folder and write report.md, table.csv, cells.csv, training_curves.png and "
        "bars.png: SR_1/SR_3/SR_5 per task and method (mean ± population std over seeds, the paper's tables), "
        "the final EMA checkpoint's success with Wilson 95% intervals, and the gap between them.",
    )
    p.add_argument("sweep_dir", help="the folder `mamba-policy sweep` wrote")
    p.add_argument("--out", help="output folder (default SWEEP_DIR/report)")
    p.add_argument("--archive", metavar="DIR",
                   help="also copy the finished cells' small files (no checkpoints) and sweep.json into DIR, "
                   "a folder to commit from which `report DIR` rebuilds the same tables")
    p.set_defaults(func=_run)
