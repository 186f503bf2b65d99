"""A training-time budget: stop after so many minutes of training, with the schedule fitted to them.

Comparing methods "at equal compute" means giving each the same training time, not the same steps. A
fixed-step schedule cannot serve: the number of steps a method reaches in the budget is known only at
the end. So under ``train.max_minutes`` the learning-rate schedule runs on the fraction of the budget
spent rather than on the step count: it keeps the shape of the step schedule (warm-up the same share of
it, then the cosine) and reaches its end exactly when the budget does (budget-aware schedules: Li, Yumer
and Ramanan, "Budgeted Training", ICLR 2020).

Only training counts against the budget (batches, forward, backward, optimizer, EMA), never evaluations
or checkpoint writes. ``train.budget_clock`` picks the clock: ``wall`` (time.perf_counter) or ``cpu``,
the CPU time of the training process (time.process_time), which other processes on a shared machine do
not inflate: on one torch thread it is the time of one core spent training. Both clocks are kept in the
checkpoint, so a resumed run spends only what is left.
"""

from __future__ import annotations

import math
import time
from typing import Callable

BUDGET_CLOCKS = ("wall", "cpu")


class TrainClock:
    """Training time spent so far by the run, on both clocks, excluding everything between epochs."""

    def __init__(self, wall_seconds: float = 0.0, cpu_seconds: float = 0.0) -> None:
        self.wall, self.cpu = wall_seconds, cpu_seconds
        self.mark()

    def mark(self) -> None:
        """Start counting now (the start of an epoch)."""
        self._w, self._c = time.perf_counter(), time.process_time()

    def bank(self) -> tuple[float, float]:
        """Add the time since the mark to the totals and stop counting; returns the totals."""
        self.wall += time.perf_counter() - self._w
        self.cpu += time.process_time() - self._c
        self.mark()
        return self.wall, self.cpu

    def spent(self, clock: str) -> float:
        """Seconds spent on ``clock`` including the epoch under way."""
        if clock == "cpu":
            return self.cpu + time.process_time() - self._c
        return self.wall + time.perf_counter() - self._w


class Budget:
    """``max_minutes`` of training on ``clock``; None minutes: no budget (every method says so)."""

    def __init__(self, max_minutes: float | None, clock: str, train_clock: TrainClock) -> None:
        if clock not in BUDGET_CLOCKS:
            raise ValueError(f"train.budget_clock must be one of {', '.join(BUDGET_CLOCKS)}, got {clock!r}")
        self.seconds = None if max_minutes is None else float(max_minutes) * 60.0
        self.clock, self.train_clock = clock, train_clock

    @property
    def active(self) -> bool:
        return self.seconds is not None

    def fraction(self) -> float:
        """Share of the budget spent, in [0, 1]."""
        return min(1.0, self.train_clock.spent(self.clock) / self.seconds)

    def exhausted(self) -> bool:
        return self.active and self.train_clock.spent(self.clock) >= self.seconds

    def fit_schedule(self, scheduler, total_steps: int) -> None:
        """Make ``scheduler`` (a LambdaLR over ``total_steps``) follow the budget instead of the step count:
        at each step its lambda sees the step the schedule would be at after the same share of its length."""
        if not self.active:
            return
        by_step: Callable[[float], float] = scheduler.lr_lambdas[0]
        scheduler.lr_lambdas[0] = lambda _step: by_step(self.fraction() * total_steps)


def minutes_crossed(interval_minutes: float | None, before_s: float, after_s: float) -> bool:
    """True when a multiple of ``interval_minutes`` lies in (before_s, after_s]: an epoch that crossed it is
    followed by a timed evaluation."""
    if not interval_minutes:
        return False
    step = interval_minutes * 60.0
    return math.floor(after_s / step) > math.floor(before_s / step)
