"""A run directory as one job's: its lock, its log, a fresh start, run.json, and writes the disk refuses.

``train`` and ``distill`` both write a :class:`~mamba_policy.layout.RunLayout`; what keeps a run directory
whole (one job at a time, a half-written log line taken back, a refused write reported with what is kept)
lives here so both do it the same way.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import time
from pathlib import Path
from typing import Any, Callable

from ..fileio import WriteFailed, atomic_write_text, check_writable, exclusive, write_failure
from ..layout import RunLayout
from ..nn.fast import enabled_paths

# what run.json records beside the configuration: which policy, sampler and fast paths the run ran
RUN_RECORD = ("policy_type", "sampler", "sampling_steps", "fast_paths")


class RunLog:
    """``log.jsonl`` (and TensorBoard when installed). A line the disk refuses is taken back whole, so the
    log never ends in half a line that a resumed run would append after."""

    def __init__(self, layout: RunLayout, enabled: bool) -> None:
        self.enabled = enabled
        self.path = layout.log
        self.tb = None
        self.fd = None
        if enabled:
            self.fd = os.open(layout.log, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(layout.tensorboard))
            except Exception:  # tensorboard missing: JSONL still records everything
                self.tb = None

    def log(self, step: int, **values: Any) -> None:
        if not self.enabled:
            return
        line = (json.dumps({"step": step, "time": time.time(), **values}) + "\n").encode()
        size = os.fstat(self.fd).st_size
        try:
            view = memoryview(line)
            while view:
                view = view[os.write(self.fd, view):]
        except OSError as err:
            os.ftruncate(self.fd, size)
            reason = write_failure(err)
            if reason:
                raise WriteFailed(f"writing {self.path} failed: {reason}") from None
            raise
        if self.tb is not None:
            for k, v in values.items():
                if isinstance(v, (int, float)) and not isinstance(v, bool):
                    self.tb.add_scalar(k, v, step)

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None
        if self.tb is not None:
            tb, self.tb = self.tb, None
            tb.close()


def trim_log(path: Path, step: int) -> None:
    """Drop what a stopped run logged after its last checkpoint (and any unreadable line): the resumed run
    logs those steps again."""
    if not path.is_file():
        return
    kept, dropped = [], False
    for line in path.read_text(errors="replace").splitlines():
        try:
            ok = json.loads(line)["step"] <= step
        except (ValueError, TypeError, KeyError):
            ok = False
        kept.append(line) if ok else None
        dropped = dropped or not ok
    if dropped:
        atomic_write_text(path, "".join(f"{ln}\n" for ln in kept))


def is_main_rank() -> bool:
    """Whether this process is the one that writes (rank 0 under ``accelerate launch``, or alone)."""
    return os.environ.get("RANK", "0") in ("", "0")


def run_lock(run_dir: Path, what: str = "--out", reentrant: bool = False):
    """The run directory's lock, taken by the process that writes (the others of an ``accelerate launch``
    write nothing, and wait for it at the process group's start)."""
    if not is_main_rank():
        return contextlib.nullcontext()
    return exclusive(Path(run_dir), what, reentrant=reentrant)


# ------------------------------------------------------------------------------------------------ run.json


def run_record(policy) -> dict:
    """What run.json records of the policy that ran: its family, its sampler and step count, and the fast
    paths (``nn.fast``) its modules took, so a reader knows which code produced the run's numbers."""
    return {"policy_type": getattr(policy.config, "type", "diffusion"), "sampler": policy.config.sampler,
            "sampling_steps": policy.config.num_inference_steps, "fast_paths": sorted(enabled_paths(policy))}


def write_run_spec(layout: RunLayout, run, policy) -> None:
    """run.json: the run's configuration (a dataclass, what ``--resume`` reads back) and its record."""
    atomic_write_text(layout.run_spec, json.dumps({**dataclasses.asdict(run), **run_record(policy)}, indent=2))


def _same_spec(layout: RunLayout, run) -> bool:
    """Whether run.json holds ``run``'s configuration (the record beside it aside)."""
    try:
        spec = json.loads(layout.run_spec.read_text())
        spec = {k: v for k, v in spec.items() if k not in RUN_RECORD}
    except (OSError, ValueError, AttributeError):
        return False
    return spec == json.loads(json.dumps(dataclasses.asdict(run)))


def start_fresh(layout: RunLayout, run, resume: bool) -> None:
    """A new run never lands on another: a directory holding a run is refused, except the same run killed
    before its first checkpoint, whose leftovers (log, TensorBoard files) are cleared to start it over."""
    if resume or not layout.run_spec.exists():
        return
    if layout.last_state.is_file() or not _same_spec(layout, run):
        raise ValueError(f"{layout.root} already holds a run; use --resume {layout.root} or another --out")
    for path in (layout.log, layout.summary):
        path.unlink(missing_ok=True)
    for path in (layout.tensorboard, layout.checkpoints):
        shutil.rmtree(path, ignore_errors=True)


# ------------------------------------------------------------------------------------------------ refused writes


def failed_write(err: BaseException, layout: RunLayout, ours: bool, created: bool, command: str = "train"
                 ) -> OSError | None:
    """A write the disk refused, as one error that says what is kept and how to go on. Before the first
    checkpoint a new run's files (``ours``: the directory held no run when it started) are taken away, and
    the directory if the run made it; a run started over by ``--resume`` keeps its run.json. None: not a
    failed write."""
    if isinstance(err, WriteFailed):
        what = str(err)
    elif write_failure(err):
        what = f"writing in {layout.root} failed: {write_failure(err)}"
    else:
        return None
    if layout.last_state.is_file():
        try:
            step = f" (step {json.loads(layout.last_state.read_text())['progress']['step']})"
        except (OSError, ValueError, KeyError, TypeError):
            step = ""
        return WriteFailed(f"{what}; the last checkpoint {layout.last}{step} is kept: free space and continue "
                           f"with `mamba-policy {command} --resume {layout.root}`")
    if not ours:
        return WriteFailed(f"{what}; {layout.root} has no checkpoint yet: free space and start it again with "
                           f"`mamba-policy {command} --resume {layout.root}`")
    for path in (layout.run_spec, layout.log, layout.summary):
        path.unlink(missing_ok=True)
    for path in (layout.tensorboard, layout.checkpoints):
        shutil.rmtree(path, ignore_errors=True)
    if created:
        try:
            layout.root.rmdir()
        except OSError:
            pass
    return WriteFailed(f"{what}; nothing of the run is left in {layout.root}: free space and start it again")


def guarded_run(run_dir: Path, resume: bool, body: Callable[[], dict], command: str = "train") -> dict:
    """``body()`` as one job of a run directory: under its lock, and a write the disk refuses ends it with
    the last checkpoint kept (``failed_write``), shared by ``train`` and ``distill``."""
    check_writable(run_dir)
    main = is_main_rank()
    with run_lock(run_dir, reentrant=True):
        created = not run_dir.exists()
        ours = not resume and not RunLayout(run_dir).run_spec.exists()
        try:
            return body()
        except Exception as err:
            failed = failed_write(err, RunLayout(run_dir), ours, created, command) if main else None
            if failed is None:
                raise
            raise failed from None
