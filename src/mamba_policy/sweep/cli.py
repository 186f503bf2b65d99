"""`mamba-policy sweep` on the command line, and ``python -m mamba_policy.sweep CELL_DIR`` (one cell)."""

from __future__ import annotations

import argparse
import sys


def _split(values: list[str] | None) -> list[str] | None:
    if not values:
        return None
    return [v.strip() for item in values for v in item.split(",") if v.strip()]


def _seeds(values: list[str] | None) -> list[int] | None:
    words = _split(values)
    if words is None:
        return None
    try:
        return [int(w) for w in words]
    except ValueError:
        raise SystemExit(f"mamba-policy sweep: --seeds takes integers, got {','.join(words)}") from None


def _run(args: argparse.Namespace) -> int:
    from .run import SweepOptions, sweep

    options = SweepOptions(executor=args.executor, jobs=args.jobs, dry_run=args.dry_run, out=args.out,
                           budget=args.budget, tasks=_split(args.tasks), methods=_split(args.methods),
                           seeds=_seeds(args.seeds),
                           sets=args.set or (), cluster=args.slurm_cluster, wait=not args.no_wait,
                           cluster_profile=args.cluster_profile, restore=args.restore)
    from .slurm import SlurmSubmitError

    try:
        outcomes = sweep(args.experiment, options, log=lambda *a: print(*a, flush=True))
    except KeyboardInterrupt:
        print("mamba-policy sweep: interrupted; the same command resumes", file=sys.stderr)
        return 130
    except SlurmSubmitError as err:
        print(f"mamba-policy sweep: {err}", file=sys.stderr)
        return 1
    return 1 if any(not o.ok for o in outcomes) else 0


def add_cli(sub) -> None:
    from .cluster import list_cluster_profiles
    from .experiment import list_experiments

    p = sub.add_parser(
        "sweep", help="run an experiment: tasks × methods × seeds, each trained and evaluated",
        description="Run every cell of an experiment (a preset name such as main_table, or a YAML file): train, "
        "then evaluate the final EMA checkpoint. Rerunning skips finished cells and resumes the rest from "
        f"their last checkpoint. Experiment presets: {', '.join(list_experiments())}.",
    )
    p.add_argument("experiment", help="experiment preset name or YAML file")
    p.add_argument("--executor", choices=("local", "slurm"), default="local",
                   help="local: subprocesses on this machine; slurm: a job array through submitit")
    p.add_argument("--jobs", type=int, default=1, help="cells at a time (local) / array parallelism (slurm)")
    p.add_argument("--dry-run", action="store_true", help="list the cells and their status, run nothing")
    p.add_argument("--out", help="sweep folder (default sweeps/<experiment>[-<budget>])")
    p.add_argument("--budget", help="a named reduced budget of the experiment (see its budgets:)")
    p.add_argument("--tasks", action="append", metavar="T[,T]",
                   help="only these tasks (task id, task name, or suite such as metaworld)")
    p.add_argument("--methods", action="append", metavar="M[,M]", help="only these methods")
    p.add_argument("--seeds", action="append", metavar="S[,S]",
                   help="only these of the experiment's seeds (unlike --set seeds=[..], the sweep record and the "
                   "report still plan against every seed)")
    p.add_argument("--restore", metavar="DIR",
                   help="first copy the finished cells in DIR (a `report --archive` folder, or another machine's "
                   "sweep folder) into the cells here that have not started, when their configuration is the "
                   "same: a study split over machines runs each cell once")
    p.add_argument("--set", action="append", metavar="key=value",
                   help="override an experiment field, e.g. --set seeds=[0] --set final_eval_envs=4")
    p.add_argument("--slurm-cluster", choices=("slurm", "local", "debug"), default="slurm",
                   help="submitit backend for --executor slurm (local/debug run here, for testing)")
    p.add_argument("--no-wait", action="store_true", help="slurm: submit and return without waiting")
    p.add_argument("--cluster-profile", metavar="NAME|YAML",
                   help="slurm: each cell's resources (partition, CPUs, GPUs, memory, time, account, QOS): a profile "
                   f"({', '.join(list_cluster_profiles())}; default gpu) or a YAML file; the experiment's "
                   "slurm: fields and --set slurm.KEY=VALUE change it")
    p.set_defaults(func=_run)


def _cell_main(argv: list[str]) -> int:
    """``python -m mamba_policy.sweep CELL_DIR``: what each local subprocess runs."""
    from .cells import CellBusy, run_cell

    if len(argv) != 1:
        print("usage: python -m mamba_policy.sweep CELL_DIR", file=sys.stderr)
        return 2
    try:
        run_cell(argv[0], log=lambda *a: print(*a, flush=True))
    except CellBusy as err:
        print(err, file=sys.stderr)
        return 3
    return 0
