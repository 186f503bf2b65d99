"""A whole sweep: plan the cells, refuse what cannot run, write the sweep record, then hand the cells left to an
executor (plan → check → submit → wait/report)."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional, Sequence

from omegaconf import OmegaConf

from ..fileio import atomic_write_text
from ..layout import SweepLayout
from .cells import Outcome, make_plan, read_json, restore_cells, write_cell_spec
from .experiment import Experiment
from .local import LocalExecutor
from .slurm import SlurmExecutor

EXECUTORS = ("local", "slurm")


@dataclass
class SweepOptions:
    """How to run an experiment: the command line's flags (`mamba-policy sweep --help`)."""

    executor: str = "local"  # local | slurm
    jobs: int = 1  # cells at a time (local) / array parallelism (slurm)
    dry_run: bool = False  # list the cells and their status, run nothing
    out: Optional[str] = None  # sweep folder (default sweeps/<experiment>[-<budget>])
    budget: Optional[str] = None
    tasks: Optional[list[str]] = None  # task ids, names or suites
    methods: Optional[list[str]] = None
    seeds: Optional[list[int]] = None  # only these of the experiment's seeds (the record keeps them all)
    sets: Sequence[str] = ()  # key=value overrides of experiment fields
    cluster: str = "slurm"  # submitit backend for the slurm executor (local/debug run here)
    wait: bool = True  # slurm: wait for the jobs
    cluster_profile: Optional[str] = None  # slurm: resources per cell (presets/clusters; default gpu)
    restore: Optional[str] = None  # a folder of finished cells (report --archive) to take instead of rerunning


def make_executor(options: SweepOptions, exp: Experiment, out_dir: Path, log: Callable[..., None] = print):
    """The executor that ``options.executor`` names; it has ``check(cells)`` and ``run(cells)``."""
    if options.executor == "local":
        return LocalExecutor(options.jobs, log)
    if options.executor == "slurm":
        return SlurmExecutor(exp, SweepLayout(out_dir).submitit, options.jobs if options.jobs > 1 else None,
                             options.cluster, options.wait, log, options.cluster_profile)
    raise ValueError(f"--executor must be local or slurm, got {options.executor!r}")


def _shown(path: Path) -> str:
    """A path relative to the working directory when it lies below it (shorter listings)."""
    try:
        return str(path.relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" + ("" if n == 1 else "s")


def _print_table(rows: list[list[str]], header: list[str], log) -> None:
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    for r in [header, *rows]:
        log("  ".join(str(v).ljust(w) for v, w in zip(r, widths)).rstrip())


def sweep(experiment: str, options: SweepOptions | None = None, log: Callable[..., None] = print
          ) -> list[Outcome]:
    """Plan the experiment's cells, print them (dry run) or run the ones not done yet."""
    o = options or SweepOptions()
    plan = make_plan(experiment, o.out, o.budget, o.tasks, o.methods, o.sets, o.seeds)
    exp, out_dir, cells, statuses, missing, blocked = (plan.experiment, plan.out, plan.cells, plan.statuses,
                                                       plan.missing, plan.blocked)
    n_t, n_m = len({c.spec.task for c in cells}), len({c.spec.method for c in cells})
    log(f"experiment {exp.name}" + (f" (budget {exp.budget})" if exp.budget else " (full budget)")
        + f": {_plural(len(cells), 'cell')} = {_plural(n_t, 'task')} × {_plural(n_m, 'method')} × "
        f"{_plural(len({c.spec.seed for c in cells}), 'seed')}; train preset "
        f"{exp.train_preset}; final evaluation {exp.final_eval_episodes} episodes per cell; folder {out_dir}")
    if exp.overrides:
        log(f"overrides of every cell: {' '.join(exp.overrides)}")
    if o.restore:
        if o.dry_run:
            log(f"dry run: nothing restored from {o.restore}")
        else:
            restored = set(restore_cells(cells, o.restore, log))
            statuses.update({k: "done" for k in restored})
            blocked = [c for c in blocked if c.key not in restored]
    if o.dry_run:
        rows = [[str(i + 1), c.spec.task, c.spec.method, str(c.spec.seed), statuses[c.key], _shown(c.run_dir),
                 " ".join([c.spec.preset, *c.method.overrides])] for i, c in enumerate(cells)]
        _print_table(rows, ["#", "task", "method", "seed", "status", "run dir", "preset + method overrides"], log)
    for t, why in missing.items():
        log(f"{t} cannot run here: {why}")
    if missing and blocked:
        runnable = [t for t in exp.tasks if t not in missing and any(c.spec.task == t for c in cells)]
        hint = (f"run the others with --tasks {','.join(runnable)}" if runnable
                else "none of the selected tasks can run on this install")
        if o.dry_run:
            log(hint)
        else:
            raise ValueError(f"{len(blocked)} cell(s) need a simulator this install lacks "
                             f"({', '.join(missing)}); {hint}")
    if o.dry_run:
        return []
    changed = [c.key for c in cells if statuses[c.key] == "changed"]
    if changed:
        raise ValueError(f"{len(changed)} cell(s) in {out_dir} were started with a different configuration "
                         f"(e.g. {changed[0]}); delete them or sweep into another --out")
    todo = [c for c in cells if statuses[c.key] != "done"]
    executor = None
    if todo:  # refuse what cannot run before anything is written
        executor = make_executor(o, exp, out_dir, log)
        executor.check(todo)
    out_dir.mkdir(parents=True, exist_ok=True)
    spec_path = SweepLayout(out_dir).spec
    # a study split by --methods/--seeds or resumed over sessions is built by several commands: keep each once
    before = read_json(spec_path) or {}
    commands = before.get("commands") or ([before["command"]] if before.get("command") else [])
    command = " ".join(sys.argv)
    atomic_write_text(spec_path, json.dumps(
        {"experiment": OmegaConf.to_container(OmegaConf.structured(exp)), "source": str(experiment),
         "command": command, "commands": commands if command in commands else [*commands, command]}, indent=2))
    for c in cells:
        if statuses[c.key] == "done":
            log(f"skipped {c.key}: done")
    for c in todo:
        write_cell_spec(c)
    if executor is None:
        log("every cell is done; `mamba-policy report " + str(out_dir) + "` makes the tables")
        return []
    resumed = sum(statuses[c.key].startswith('resume') or statuses[c.key] == 'trained' for c in todo)
    log(f"{len(todo)} cell(s) to run ({resumed} resumed)")
    outcomes = executor.run(todo)
    submitted = [x for x in outcomes if x.submitted]
    if submitted:
        ids = [x.job_id for x in submitted]
        log(f"submitted {_plural(len(submitted), 'job')} (ids {', '.join(ids)}); not waiting for them: "
            f"`squeue -j {','.join(sorted({i.split('_')[0] for i in ids}))}` shows where they stand; once they "
            f"have ended, `mamba-policy report {out_dir}` makes the tables and rerunning this command retries the "
            f"cells that did not finish")
        return outcomes
    failed = [x for x in outcomes if not x.ok]
    log(f"{len(outcomes) - len(failed)} of {len(outcomes)} cell(s) finished"
        + (f"; {len(failed)} did not ({', '.join(f'{x.cell.key}: {x.message}' for x in failed)}); rerun to retry"
           if failed else "")
        + f"; `mamba-policy report {out_dir}` makes the tables")
    return outcomes
