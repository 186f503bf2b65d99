"""The local executor: cells in subprocesses on this machine, K at a time, each logging to ``<cell>/cell.log``.

Each subprocess is ``python -m mamba_policy.sweep CELL_DIR`` with ``OMP_NUM_THREADS`` = cores / K unless
set; it dies with the sweep (Linux), and Ctrl-C or SIGTERM stops the running cells, so the same command
resumes them later.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

from .cells import Cell, Outcome, cell_status, done_line, read_json


def _set_parent_death_signal() -> None:
    """Linux: a cell process gets SIGTERM when its sweep dies, so no orphan keeps writing a cell."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except Exception:
        pass


def _cell_env(jobs: int) -> dict[str, str]:
    env = dict(os.environ)
    threads = str(max(1, (os.cpu_count() or 1) // jobs))
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(var, threads)
    src = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = src + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def _tail(path: Path, lines: int = 8) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except FileNotFoundError:
        return ""


class LocalExecutor:
    """Run cells in subprocesses, ``jobs`` at a time."""

    name = "local"

    def __init__(self, jobs: int = 1, log: Callable[..., None] = print) -> None:
        self.jobs, self.log = jobs, log

    def check(self, cells: list[Cell]) -> None:
        """Refuse before anything starts."""
        if self.jobs < 1:
            raise ValueError(f"--jobs must be ≥ 1, got {self.jobs}")

    def run(self, cells: list[Cell]) -> list[Outcome]:
        """Start cells as slots free up and wait for all of them (after :meth:`check`); the outcomes in the
        order cells finish."""
        jobs, log = self.jobs, self.log
        pending = list(cells)
        running: dict[subprocess.Popen, tuple[Cell, float, Any]] = {}
        outcomes: list[Outcome] = []
        env = _cell_env(jobs)
        total = len(cells)

        def on_term(signum, frame):
            raise KeyboardInterrupt

        previous = signal.signal(signal.SIGTERM, on_term)
        try:
            while pending or running:
                while pending and len(running) < jobs:
                    cell = pending.pop(0)
                    status = cell_status(cell)
                    logf = open(cell.layout.cell_log, "a")
                    logf.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} {status}\n")
                    logf.flush()
                    proc = subprocess.Popen([sys.executable, "-m", "mamba_policy.sweep", str(cell.run_dir)],
                                            stdout=logf, stderr=subprocess.STDOUT, env=env,
                                            preexec_fn=_set_parent_death_signal)
                    running[proc] = (cell, time.perf_counter(), logf)
                    log(f"[{len(outcomes) + len(running)}/{total}] started {cell.key} ({status})")
                time.sleep(0.2)
                for proc in [p for p in running if p.poll() is not None]:
                    cell, t0, logf = running.pop(proc)
                    logf.close()
                    seconds = time.perf_counter() - t0
                    done = read_json(cell.layout.cell_done)
                    if proc.returncode == 0 and done is not None:
                        outcomes.append(Outcome(cell, True, done_line(done), seconds))
                        log(f"finished {cell.key} in {seconds:.0f} s: {done_line(done)}")
                    else:
                        cell_log = cell.layout.cell_log
                        tail = _tail(cell_log)
                        msg = ("busy (another sweep runs it)" if proc.returncode == 3
                               else f"failed (exit {proc.returncode})")
                        outcomes.append(Outcome(cell, False, msg, seconds))
                        log(f"{msg}: {cell.key}; last lines of {cell_log}:\n{tail}")
        except KeyboardInterrupt:
            log(f"interrupted: stopping {len(running)} running cell(s); rerun the same command to resume")
            for proc in running:
                proc.terminate()
            for proc, (_, _, logf) in running.items():
                try:
                    proc.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
                logf.close()
            raise
        finally:
            signal.signal(signal.SIGTERM, previous)
        return outcomes


def run_local(cells: list[Cell], jobs: int = 1, log: Callable[..., None] = print) -> list[Outcome]:
    """Run cells in subprocesses, ``jobs`` at a time; each writes its output to ``<cell>/cell.log``."""
    executor = LocalExecutor(jobs, log)
    executor.check(cells)
    return executor.run(cells)
