"""The names of everything inside a run directory and a sweep folder, in one place.

Training, resuming, sweeps, reports and the quickstart all read what another of them wrote, so the file
names are part of the on-disk format: change one here and every reader follows.
"""

from __future__ import annotations

import os
from pathlib import Path

STATE_DIR = "training_state"  # inside a checkpoint: what ``--resume`` needs beyond the weights


class RunLayout:
    """A run directory: the training run's files and, when it is a sweep cell, the cell's own."""

    RUN_SPEC = "run.json"
    LOG = "log.jsonl"
    TENSORBOARD = "tb"
    CHECKPOINTS = "checkpoints"
    SUMMARY = "summary.json"
    STATE_DIR = STATE_DIR
    STATE = "state.json"
    # a sweep cell
    CELL_SPEC = "cell.json"
    CELL_DONE = "cell_done.json"
    CELL_LOG = "cell.log"
    CELL_LOCK = ".lock"
    FINAL_EVAL = "final_eval"
    EVAL_INFO = "eval_info.json"

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)

    def __repr__(self) -> str:
        return f"RunLayout({str(self.root)!r})"

    @property
    def run_spec(self) -> Path:
        return self.root / self.RUN_SPEC

    @property
    def log(self) -> Path:
        return self.root / self.LOG

    @property
    def tensorboard(self) -> Path:
        return self.root / self.TENSORBOARD

    @property
    def checkpoints(self) -> Path:
        return self.root / self.CHECKPOINTS

    @property
    def last(self) -> Path:
        return self.checkpoints / "last"

    @property
    def best(self) -> Path:
        return self.checkpoints / "best"

    @property
    def summary(self) -> Path:
        return self.root / self.SUMMARY

    @staticmethod
    def state_dir(checkpoint: str | os.PathLike) -> Path:
        """The training state inside a checkpoint directory (only ``last`` has one)."""
        return Path(checkpoint) / STATE_DIR

    @property
    def last_state(self) -> Path:
        """``checkpoints/last/training_state/state.json``: present once a resumable checkpoint exists."""
        return self.state_dir(self.last) / self.STATE

    @property
    def training_files(self) -> tuple[Path, ...]:
        """What a training run writes, so a run killed before its first checkpoint can be cleared."""
        return (self.run_spec, self.log, self.tensorboard, self.checkpoints)

    @property
    def cell_spec(self) -> Path:
        return self.root / self.CELL_SPEC

    @property
    def cell_done(self) -> Path:
        return self.root / self.CELL_DONE

    @property
    def cell_log(self) -> Path:
        return self.root / self.CELL_LOG

    @property
    def cell_lock(self) -> Path:
        return self.root / self.CELL_LOCK

    @property
    def final_eval(self) -> Path:
        return self.root / self.FINAL_EVAL

    @property
    def final_eval_info(self) -> Path:
        return self.final_eval / self.EVAL_INFO


class SweepLayout:
    """A sweep folder: ``sweep.json`` beside one run directory per cell."""

    SPEC = "sweep.json"
    SUBMITIT = "submitit"
    JOBS = "jobs.json"
    REPORT = "report"

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)

    def __repr__(self) -> str:
        return f"SweepLayout({str(self.root)!r})"

    @property
    def spec(self) -> Path:
        return self.root / self.SPEC

    @property
    def submitit(self) -> Path:
        return self.root / self.SUBMITIT

    @property
    def jobs(self) -> Path:
        return self.submitit / self.JOBS

    @property
    def report(self) -> Path:
        return self.root / self.REPORT

    def cell(self, name: str) -> RunLayout:
        return RunLayout(self.root / name)

    def cells(self) -> list[RunLayout]:
        """The cell directories present, in name order (a cell exists once its ``cell.json`` does)."""
        return [RunLayout(p) for p in sorted(self.root.iterdir()) if (p / RunLayout.CELL_SPEC).is_file()]
