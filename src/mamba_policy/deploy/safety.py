"""The last layer before the robot: every command passes here, and nothing else holds the robot.

It refuses what a policy, a network or a bug can produce and a robot must never receive (NaN, a wrong
shape, a value outside the range the demonstrations covered, a jump), keeps a watchdog on the time since
the last valid command, and tells the caller when a camera frame must not be used for inference. Every
intervention is counted and logged. All times come from one injectable clock (the robot computer's),
so tests run on a fake one and no two clocks are ever compared.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

log = logging.getLogger("mamba_policy.safety")


@dataclass
class SafetyConfig:
    """Limits on commands. ``low``/``high``: the demonstrations' action range (the server's hello has it);
    ``user_low``/``user_high`` only tighten them. ``max_delta``: the largest change of a dimension from one
    tick to the next (a number or one per dimension; None: no limit). Without a valid command the last one
    is repeated until ``hold_after`` seconds, then the robot holds; after ``stop_after`` it stops and
    stays stopped until :meth:`SafetyLayer.arm`. A frame older than ``max_frame_age`` seconds, or with
    the previous frame's id, is not used for inference."""

    low: Sequence[float]
    high: Sequence[float]
    user_low: Sequence[float] | None = None
    user_high: Sequence[float] | None = None
    max_delta: float | Sequence[float] | None = None
    hold_after: float = 0.2
    stop_after: float = 1.0
    max_frame_age: float | None = 0.5
    repeat_last: bool = True

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        low, high = np.asarray(self.low, np.float64), np.asarray(self.high, np.float64)
        if low.shape != high.shape or low.ndim != 1 or not (low <= high).all():
            raise ValueError(f"safety bounds need low ≤ high of one length, got {low} and {high}")
        if self.user_low is not None:
            low = np.maximum(low, np.asarray(self.user_low, np.float64))
        if self.user_high is not None:
            high = np.minimum(high, np.asarray(self.user_high, np.float64))
        if not (low <= high).all():
            raise ValueError(f"the user limits leave no room inside the demonstrations' range: {low} > {high}")
        if not 0 < self.hold_after <= self.stop_after:
            raise ValueError(f"need 0 < hold_after ≤ stop_after, got {self.hold_after} and {self.stop_after}")
        return low, high


class SafetyLayer:
    """Wraps the robot; the runner reaches the robot only through :meth:`observe`, :meth:`command`,
    :meth:`idle` and :meth:`stop`. Starts armed; a watchdog stop disarms it."""

    def __init__(self, robot: Any, config: SafetyConfig, clock: Callable[[], float] = time.monotonic,
                 max_events: int = 1000) -> None:
        self._robot = robot
        self.config = config
        self.low, self.high = config.bounds()
        self.dim = len(self.low)
        md = config.max_delta
        self.max_delta = None if md is None else np.broadcast_to(np.asarray(md, np.float64), (self.dim,)).copy()
        self.clock = clock
        self.counts: Counter[str] = Counter()
        self.events: deque[tuple[float, str, str]] = deque(maxlen=max_events)
        self.armed = True
        self.state = "idle"  # idle | running | repeating | holding | stopped
        self._last_sent: np.ndarray | None = None
        self._last_valid_t = clock()
        self._last_frame: Any = None
        self._lock = threading.RLock()

    @property
    def last_sent(self) -> np.ndarray | None:
        """The last action that reached the robot (after clipping and rate limit), or None."""
        return None if self._last_sent is None else self._last_sent.copy()

    @property
    def control_period(self) -> float:
        return float(self._robot.control_period)

    def _event(self, kind: str, detail: str = "", level: int = logging.INFO) -> None:
        self.counts[kind] += 1
        self.events.append((self.clock(), kind, detail))
        log.log(level, "safety %s%s (count %d)", kind, f": {detail}" if detail else "", self.counts[kind])

    def arm(self) -> None:
        """The operator's go-ahead after a stop: the watchdog starts afresh and commands pass again."""
        with self._lock:
            self.armed, self.state = True, "idle"
            self._last_valid_t = self.clock()
            self._last_sent = None
            self._event("armed")

    # ------------------------------------------------------------------ observations

    def observe(self) -> tuple[Any, bool]:
        """The robot's newest observation, and whether it may be used for inference (fresh, new, finite)."""
        obs = self._robot.get_observation()
        fid = getattr(obs, "frame_id", None)
        if fid is not None and fid == self._last_frame:
            self._event("repeated_frame", f"frame {fid}")
            return obs, False
        self._last_frame = fid
        age = self.clock() - float(obs.timestamp)
        if self.config.max_frame_age is not None and age > self.config.max_frame_age:
            self._event("stale_frame", f"frame {fid} is {age * 1e3:.0f} ms old")
            return obs, False
        for key, value in obs.data.items():
            if not np.isfinite(np.asarray(value, np.float64)).all():
                self._event("bad_observation", f"{key} has NaN or inf")
                return obs, False
        return obs, True

    # ------------------------------------------------------------------ commands

    def command(self, action: Any) -> str:
        """Send one action after checks; returns what reached the robot: sent | repeated | held | stopped."""
        with self._lock:
            if not self.armed:
                self._event("refused_disarmed")
                return "stopped"
            a = np.asarray(action, dtype=np.float64)
            if a.shape != (self.dim,):
                self._event("invalid_shape", f"got shape {a.shape}, need ({self.dim},)", logging.WARNING)
                return self._without_command()
            if not np.isfinite(a).all():
                self._event("invalid_nan", "action has NaN or inf", logging.WARNING)
                return self._without_command()
            clipped = np.clip(a, self.low, self.high)
            if not np.array_equal(clipped, a):
                self._event("clipped", f"max excess {np.abs(clipped - a).max():.3g}")
            if self.max_delta is not None and self._last_sent is not None:
                limited = np.clip(clipped, self._last_sent - self.max_delta, self._last_sent + self.max_delta)
                if not np.array_equal(limited, clipped):
                    self._event("rate_limited", f"max excess {np.abs(limited - clipped).max():.3g}")
                clipped = limited
            self._robot.send_action(clipped.astype(np.float32))
            self._last_sent = clipped
            self._last_valid_t = self.clock()
            self.state = "running"
            return "sent"

    def idle(self) -> str:
        """A tick without a command (the queue is empty, or the link is down): the watchdog decides."""
        with self._lock:
            if not self.armed:
                return "stopped"
            return self._without_command()

    def _without_command(self) -> str:
        gap = self.clock() - self._last_valid_t
        if gap >= self.config.stop_after:
            self.stop(f"no valid command for {gap:.2f} s")
            return "stopped"
        if gap < self.config.hold_after and self.config.repeat_last and self._last_sent is not None:
            self._robot.send_action(self._last_sent.astype(np.float32))
            self._event("repeated", f"{gap * 1e3:.0f} ms since the last valid command")
            self.state = "repeating"
            return "repeated"
        self._robot.hold()
        if self.state != "holding":
            self._event("hold", f"{gap * 1e3:.0f} ms since the last valid command", logging.WARNING)
        else:
            self.counts["hold_ticks"] += 1
        self.state = "holding"
        return "held"

    def stop(self, reason: str = "requested") -> None:
        """Stop the robot and disarm; only :meth:`arm` lets commands through again."""
        with self._lock:
            self._robot.stop()
            if self.armed:
                self._event("stop", reason, logging.ERROR)
            self.armed, self.state = False, "stopped"

    def summary(self) -> dict[str, int]:
        return dict(self.counts)
