"""`mamba-policy train` on the command line: a new run from presets (on a simulator task, or with no
``--task`` on a recorded dataset), or ``--resume RUN_DIR``.

The options and the start/resume of a run directory are shared with ``distill`` (:func:`add_run_options`,
:func:`start_run`, :func:`resume_run`), so both commands treat a run directory the same way.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Callable

from ..fileio import check_writable, recover_leftovers
from ..layout import RunLayout
from .rundir import run_lock

Job = Callable[..., dict]  # job(run, run_dir, resume=False) -> summary: train or distill


# ---------------------------------------------------------------------------------- shared with distill


def add_run_options(p: argparse.ArgumentParser, data: str, out: str, settings: str) -> None:
    """The options every run command takes: its demonstrations, its run directory, ``--resume`` and the
    ``key=value`` settings (the help texts say what each command does with them)."""
    p.add_argument("--data", help=data)
    p.add_argument("--out", help=out)
    p.add_argument("--resume", metavar="RUN_DIR", help="continue a stopped run from its last checkpoint")
    p.add_argument("overrides", nargs="*", metavar="key=value", help=settings)


def read_run_spec(layout: RunLayout, read: Callable[[dict], Any]):
    """The run that ``layout``'s run.json describes (``read`` builds it), or an error saying it is damaged."""
    try:
        return read(json.loads(layout.run_spec.read_text()))
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{layout.run_spec} is damaged: {' '.join(str(err).split())[:300]}") from None
    except Exception as err:
        if type(err).__module__.startswith("omegaconf"):  # omegaconf's own error types
            raise ValueError(f"{layout.run_spec} is damaged: {' '.join(str(err).split())[:300]}") from None
        raise


def resume_run(run_dir: Path, read: Callable[[dict], Any], job: Job) -> dict:
    """``--resume RUN_DIR``: continue the run its run.json describes from the last checkpoint, or start it
    over when it was stopped before the first."""
    layout = RunLayout(run_dir)
    if not layout.run_spec.is_file():
        raise FileNotFoundError(f"{run_dir} is not a run directory (no {RunLayout.RUN_SPEC})")
    with run_lock(run_dir, "run directory"):  # the run may still be going in another process
        run = read_run_spec(layout, read)
        recover_leftovers(layout.last)
        started = layout.state_dir(layout.last).is_dir()
        if not started:
            print(f"{run_dir} has no checkpoint yet: starting it from the beginning", file=sys.stderr)
        return job(run, run_dir, resume=started)


def start_run(run_dir: Path, run, job: Job) -> dict:
    """A new run into ``run_dir``, refused when the directory holds one already."""
    check_writable(run_dir)
    with run_lock(run_dir):  # held before the check, so two runs into one --out cannot both pass it
        if RunLayout(run_dir).run_spec.exists():
            raise ValueError(f"{run_dir} already holds a run; use --resume {run_dir} or another --out")
        return job(run, run_dir)


def print_summary(summary: dict) -> int:
    print(json.dumps({k: v for k, v in summary.items() if k != "eval_history"}, indent=2))
    return 0


def settings_after_options(p: argparse.ArgumentParser) -> None:
    """Let key=value settings follow the options (``distill CKPT --steps 1 max_steps=2000``): argparse's
    plain parse gives a second positional no chance once options came between them."""
    plain, busy = p.parse_known_args, []

    def parse_known_args(args=None, namespace=None):
        if busy:  # parse_known_intermixed_args calls parse_known_args itself
            return plain(args, namespace)
        busy.append(True)
        try:
            return p.parse_known_intermixed_args(args, namespace)
        finally:
            busy.pop()

    p.parse_known_args = parse_known_args


# ---------------------------------------------------------------------------------- train


def _new_run(args: argparse.Namespace):
    """The run and its directory, from the presets and overrides (a simulator task, or a recorded dataset)."""
    from .config import load_recorded_run_config, load_run_config

    policy, preset = args.policy or "mamba_policy", args.train_preset or "paper"
    if args.task:
        if args.control_hz is not None:
            raise ValueError("--control-hz is for a recorded dataset trained without --task; a simulator "
                             "task has its own rate")
        run = load_run_config(args.task, policy, preset, args.overrides, args.data, args.out)
        name = run.task.replace("/", "_")
    elif args.data:
        run = load_recorded_run_config(args.data, policy, preset, args.overrides, args.out, args.control_hz)
        name = Path(args.data).name.removesuffix(".zarr") or "recorded"
    else:
        raise ValueError("pass --task TASK (a simulator's demonstrations), --data DATASET.zarr (a recorded "
                         "robot's, no simulator) or --resume RUN_DIR")
    return run, Path(args.out) if args.out else Path("runs") / f"{name}_{run.preset}_seed{run.train.seed}"


def _run(args: argparse.Namespace) -> int:
    from .config import run_config_from_dict
    from .loop import train

    if args.resume:
        given = [f"--{n.replace('_', '-')}" for n in ("task", "policy", "train_preset", "data", "out", "control_hz")
                 if getattr(args, n) is not None] + list(args.overrides)
        if given:
            raise ValueError(f"--resume continues the run exactly as it was configured (its run.json); "
                             f"{', '.join(given)} would be ignored: drop them, or start a new run with --out")
        return print_summary(resume_run(Path(args.resume), run_config_from_dict, train))
    run, run_dir = _new_run(args)
    return print_summary(start_run(run_dir, run, train))


def add_cli(sub) -> None:
    from ..config import list_presets

    p = sub.add_parser(
        "train", help="train a policy on a task's demonstrations or on a recorded robot's data",
        description="Train a policy preset on a task. Missing MetaWorld and Adroit demonstrations are collected first. "
        "Without --task, --data names a recorded dataset (mamba-policy import, or the Recorder): its state and "
        "action sizes, control rate, action range and camera config make the run, and the policy is evaluated "
        "offline on held-out episodes (train.val_ratio) instead of in a simulator. "
        "Overrides address the policy (policy.down_dims=[64,128,256]) or the training loop (train.lr=3e-4, "
        "train.epochs=100, train.max_steps=2000, train.batch_size=64, train.eval_every=50).",
    )
    p.add_argument("--policy", help=f"policy preset (default mamba_policy): {', '.join(list_presets())}")
    p.add_argument("--task", help="task id, e.g. metaworld/assembly or adroit/door; leave it out to train on a "
                   "recorded dataset (--data)")
    p.add_argument("--train-preset", help="training preset: paper (3000 epochs, the default), cpu, quickstart")
    p.add_argument("--control-hz", type=float, help="without --task: the control rate of a dataset that records "
                   "neither control_hz nor timestamps")
    add_run_options(p, data="demonstrations (zarr); default data/<suite>_<task>_<P>pts.zarr; without --task a "
                    "recorded dataset", out="run directory (default runs/<task or dataset>_<policy>_seed<seed>)",
                    settings="policy.* / train.* overrides")
    p.set_defaults(func=_run)
