"""The last layer before the robot: every command passes here, and nothing else holds the robot.

Its limits belong to the robot side. A :class:`SafetyConfig` holds the robot's own range, rate limit and
action mode; the policy server's hello can only narrow the range (:meth:`SafetyConfig.narrowed`), never
widen it, so a misbehaving or compromised server cannot loosen what guards the arm against it.

It refuses what a policy, a network or a bug can produce and a robot must never receive (NaN, a wrong
shape, a value outside the limits, a jump, including the first command after arming, which is limited
from where the robot is), tells the caller when a camera frame must not be used for inference (stale,
from the future, repeated, not finite), and keeps two watchdogs on the time since the last valid command:
one in the control loop on the loop's clock, and one on its own thread on the operating system's
monotonic clock, which stops the robot when the loop has crashed, hung or been fed a lying clock. A clock
that steps backwards or reads NaN is a fault: the robot stops. Every intervention is counted and logged.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any, Callable

import numpy as np

log = logging.getLogger("mamba_policy.safety")

ACTION_MODES = ("absolute", "delta")


class SafetyError(RuntimeError):
    """The robot cannot be armed or driven safely (no usable current action, a clock fault at arming)."""


def _vector(value: Any, name: str, dim: int | None = None) -> np.ndarray:
    try:
        a = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"safety: {name} must be numbers, got {value!r}") from None
    if dim is not None and a.ndim == 0:
        a = np.full(dim, float(a))
    if a.ndim != 1 or (dim is not None and a.shape != (dim,)) or a.size == 0:
        raise ValueError(f"safety: {name} must be a list of {dim or 'one or more'} numbers, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"safety: {name} must be finite (a limit of inf or NaN is no limit), got {a.tolist()}")
    return a


@dataclass(frozen=True)
class SafetyConfig:
    """The robot's own limits, set on the robot computer.

    ``low``/``high``: the range every action is clipped to (e.g. the joint-position window a task may use).
    ``max_delta``: the largest change of each dimension from one tick to the next (a number or one per
    dimension); it also applies to the first command after :meth:`SafetyLayer.arm`, from the robot's
    ``current_action()``. ``action_mode``: ``"absolute"`` (targets: repeating the last one keeps still)
    or ``"delta"`` (increments: repeating one keeps moving, so an empty queue holds at once).
    Without a valid command for ``hold_after`` seconds the robot holds (absolute actions: the last target
    is repeated until then); after ``stop_after`` it stops and stays stopped until re-armed. A frame older
    than ``max_frame_age`` or stamped more than ``max_frame_lead`` in the future is not used for inference.
    All limits must be finite; none has a default, because only the robot's owner knows them."""

    low: Sequence[float]
    high: Sequence[float]
    max_delta: float | Sequence[float]
    action_mode: str
    hold_after: float = 0.2
    stop_after: float = 1.0
    max_frame_age: float = 0.5
    max_frame_lead: float = 0.05
    repeat_last: bool = True
    watchdog: bool = True  # the watchdog thread (tests of the loop's own checks may turn it off)

    def __post_init__(self) -> None:
        if self.action_mode not in ACTION_MODES:
            raise ValueError(f"safety: action_mode must be 'absolute' or 'delta', got {self.action_mode!r}")
        low, high = _vector(self.low, "low"), _vector(self.high, "high")
        if low.shape != high.shape or not (low <= high).all():
            raise ValueError(f"safety: need low ≤ high of one length, got {low.tolist()} and {high.tolist()}")
        md = _vector(self.max_delta, "max_delta", len(low))
        if not (md > 0).all():
            raise ValueError(f"safety: max_delta must be > 0 in every dimension, got {md.tolist()}")
        for name in ("hold_after", "stop_after", "max_frame_age", "max_frame_lead"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"safety: {name} must be a finite number of seconds ≥ 0, got {v!r}")
        if not 0 < self.hold_after <= self.stop_after:
            raise ValueError(f"safety: need 0 < hold_after ≤ stop_after, got {self.hold_after} and {self.stop_after}")
        if self.max_frame_age <= 0:
            raise ValueError("safety: max_frame_age must be > 0 (a frame of unknown age must never feed the policy)")

    @property
    def dim(self) -> int:
        return len(self.low)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.low, np.float64), np.asarray(self.high, np.float64)

    def deltas(self) -> np.ndarray:
        return np.broadcast_to(np.asarray(self.max_delta, np.float64), (self.dim,)).copy()

    def narrowed(self, low: Sequence[float], high: Sequence[float], source: str = "the server") -> "SafetyConfig":
        """These limits intersected with another party's range (the hello's ``action_bounds``): it may only
        narrow them. A range that is malformed, not finite or outside these limits is refused."""
        lo = _vector(low, f"{source}'s action low bound")
        hi = _vector(high, f"{source}'s action high bound")
        if lo.shape != (self.dim,) or hi.shape != (self.dim,):
            raise ValueError(f"safety: {source}'s action bounds have {lo.size} and {hi.size} dimensions, "
                             f"the robot's limits {self.dim}")
        own_lo, own_hi = self.bounds()
        new_lo, new_hi = np.maximum(own_lo, lo), np.minimum(own_hi, hi)
        if not (new_lo <= new_hi).all():
            bad = int(np.argmax(new_lo > new_hi))
            raise ValueError(f"safety: {source}'s action range [{lo[bad]:.4g}, {hi[bad]:.4g}] of dimension {bad} "
                             f"lies outside the robot's limits [{own_lo[bad]:.4g}, {own_hi[bad]:.4g}]")
        return replace(self, low=new_lo.tolist(), high=new_hi.tolist())


class SafetyLayer:
    """Wraps the robot; the runner reaches the robot only through :meth:`observe`, :meth:`command`,
    :meth:`idle`, :meth:`hold` and :meth:`stop`. Starts disarmed: :meth:`arm` reads where the robot is,
    and the first command is rate-limited from there."""

    def __init__(self, robot: Any, config: SafetyConfig, clock: Callable[[], float] = time.monotonic,
                 max_events: int = 1000) -> None:
        if not isinstance(config, SafetyConfig):
            raise TypeError("the safety layer needs a SafetyConfig with the robot's own limits")
        if not callable(getattr(robot, "current_action", None)):
            raise TypeError("the robot must implement current_action() (the command that keeps it where it is), "
                            "so the first command after arming can be limited from there")
        self._robot = robot
        self.config = config
        self.low, self.high = config.bounds()
        self.dim = config.dim
        self.max_delta = config.deltas()
        self.clock = clock
        self.counts: Counter[str] = Counter()
        self.events: deque[tuple[float, str, str]] = deque(maxlen=max_events)
        self.armed = False
        self.state = "stopped"  # idle | running | repeating | holding | stopped
        self._ref: np.ndarray | None = None  # what the next command is rate-limited from (None: ask the robot)
        self._last_sent: np.ndarray | None = None
        self._last_now = -math.inf
        self._last_valid_t = self._now_unchecked()
        self._last_valid_os = time.monotonic()
        self._last_frame: Any = None
        self._clock_faulted = False
        self._lock = threading.RLock()
        self._closed = threading.Event()
        self._watchdog: threading.Thread | None = None
        if config.watchdog:
            self._watchdog = threading.Thread(target=self._watch, daemon=True, name="safety-watchdog")
            self._watchdog.start()

    @property
    def last_sent(self) -> np.ndarray | None:
        """The last action that reached the robot (after clipping and rate limit), or None."""
        return None if self._last_sent is None else self._last_sent.copy()

    @property
    def control_period(self) -> float:
        p = getattr(self._robot, "control_period", None)
        if isinstance(p, bool) or not isinstance(p, (int, float)) or not math.isfinite(p) or p <= 0:
            raise ValueError(f"the robot's control_period must be a positive number of seconds, got {p!r}")
        return float(p)

    def _event(self, kind: str, detail: str = "", level: int = logging.INFO) -> None:
        self.counts[kind] += 1
        self.events.append((self._last_now, kind, detail))
        log.log(level, "safety %s%s (count %d)", kind, f": {detail}" if detail else "", self.counts[kind])

    # ------------------------------------------------------------------ time

    def _now_unchecked(self) -> float:
        try:
            return float(self.clock())
        except (TypeError, ValueError):
            return math.nan

    def now(self) -> float:
        """The loop's clock, checked: a reading that is not finite or earlier than the last one is a clock
        fault and stops the robot (the reading returned is then the last good one); until the next
        :meth:`arm` no frame counts as usable, since its age can no longer be told."""
        with self._lock:
            t = self._now_unchecked()
            if not math.isfinite(t) or t < self._last_now:
                self._clock_faulted = True  # frame ages mean nothing now: no frame is usable until arm()
                if self.armed or not self.counts["clock_fault"]:
                    self._event("clock_fault", f"the clock read {t!r} after {self._last_now!r}", logging.ERROR)
                else:  # already stopped for it: count, do not flood the log every read
                    self.counts["clock_fault"] += 1
                if self.armed:
                    self.stop("clock fault")
                return self._last_now if math.isfinite(self._last_now) else 0.0
            self._last_now = t
            return t

    def _watch(self) -> None:
        """The independent watchdog: on the OS clock, whatever the loop's clock says or whether it runs."""
        c = self.config
        interval = max(0.005, min(c.stop_after / 10, 0.05))
        while not self._closed.wait(interval):
            if not self.armed:
                continue
            gap = time.monotonic() - self._last_valid_os
            if gap < c.stop_after:
                continue
            detail = f"watchdog: no valid command for {gap:.2f} s (the control loop is late, hung or gone)"
            if self._lock.acquire(timeout=c.stop_after):
                try:
                    if self.armed and time.monotonic() - self._last_valid_os >= c.stop_after:
                        self.stop(detail)
                finally:
                    self._lock.release()
            else:  # the loop is stuck inside the robot's driver holding the lock: stop regardless
                self._robot.stop()
                self.armed, self.state = False, "stopped"
                self._event("stop", detail + " (lock held)", logging.ERROR)

    def close(self) -> None:
        """End the watchdog thread (the layer can no longer be armed)."""
        self._closed.set()

    # ------------------------------------------------------------------ observations

    def observe(self) -> tuple[Any, bool]:
        """The robot's newest observation, and whether it may be used for inference (fresh, new, finite,
        stamped on this clock)."""
        obs = self._robot.get_observation()
        now = self.now()
        if self._clock_faulted:
            self.counts["frames_after_clock_fault"] += 1
            return obs, False
        fid = getattr(obs, "frame_id", None)
        try:
            stamp = float(getattr(obs, "timestamp", math.nan))
        except (TypeError, ValueError):
            stamp = math.nan
        if not math.isfinite(stamp):
            self._event("bad_timestamp", f"frame {fid} has timestamp {getattr(obs, 'timestamp', None)!r}",
                        logging.WARNING)
            return obs, False
        age = now - stamp
        if age < -self.config.max_frame_lead:
            self._event("future_frame", f"frame {fid} is stamped {-age * 1e3:.0f} ms in the future: the camera "
                        "stamps on another clock than the runner's", logging.WARNING)
            return obs, False
        if fid is not None and fid == self._last_frame:
            self._event("repeated_frame", f"frame {fid}")
            return obs, False
        if age > self.config.max_frame_age:
            self._event("stale_frame", f"frame {fid} is {age * 1e3:.0f} ms old")
            return obs, False
        data = getattr(obs, "data", None)
        if not isinstance(data, dict) or not data:
            self._event("bad_observation", "the observation holds no data map", logging.WARNING)
            return obs, False
        for key, value in data.items():
            try:
                finite = np.isfinite(np.asarray(value, np.float64)).all()
            except (TypeError, ValueError):
                finite = False
            if not finite:
                self._event("bad_observation", f"{key} has NaN, inf or non-numbers")
                return obs, False
        self._last_frame = fid
        return obs, True

    # ------------------------------------------------------------------ commands

    def _robot_action(self) -> np.ndarray | None:
        """Where the robot is, as a command; None if the robot does not say it in a usable form."""
        try:
            a = np.asarray(self._robot.current_action(), np.float64)
        except Exception as err:  # the robot's driver failed: no reference to limit from
            self._event("no_current_action", f"current_action() failed: {type(err).__name__}: {err}",
                        logging.WARNING)
            return None
        if a.shape != (self.dim,) or not np.isfinite(a).all():
            self._event("no_current_action", f"current_action() gave shape {a.shape} or non-finite values",
                        logging.WARNING)
            return None
        return a

    def arm(self) -> None:
        """The operator's go-ahead (also at start): the watchdogs start afresh, commands pass again, and the
        first one is limited from the robot's current action."""
        with self._lock:
            now = self.now()
            ref = self._robot_action()
            if ref is None:
                raise SafetyError("cannot arm: the robot's current_action() gave no finite action of size "
                                  f"{self.dim}, so the first command could not be limited from where it is")
            self._ref, self._last_sent = ref, None
            self._clock_faulted = False
            self.armed, self.state = True, "idle"
            self._last_valid_t, self._last_valid_os = now, time.monotonic()
            self._event("armed")

    def command(self, action: Any) -> str:
        """Send one action after checks; returns what reached the robot: sent | repeated | held | stopped."""
        with self._lock:
            now = self.now()
            if not self.armed:
                self._event("refused_disarmed")
                return "stopped"
            try:
                a = np.asarray(action, dtype=np.float64)
            except (TypeError, ValueError):
                a = np.full(0, np.nan)
            if a.shape != (self.dim,):
                self._event("invalid_shape", f"got shape {a.shape}, need ({self.dim},)", logging.WARNING)
                return self._without_command(now)
            if not np.isfinite(a).all():
                self._event("invalid_nan", "action has NaN or inf", logging.WARNING)
                return self._without_command(now)
            ref = self._ref if self._ref is not None else self._robot_action()
            if ref is None:
                return self._without_command(now)
            clipped = np.clip(a, self.low, self.high)
            if not np.array_equal(clipped, a):
                self._event("clipped", f"max excess {np.abs(clipped - a).max():.3g}")
            # the rate limit wins: a robot outside the range (moved by hand, or the hello narrowed the range
            # past where it stands) is brought into it at max_delta a tick, never in one jump
            out = np.clip(clipped, ref - self.max_delta, ref + self.max_delta)
            if not np.array_equal(out, clipped):
                self._event("rate_limited", f"max excess {np.abs(out - clipped).max():.3g}")
            self._robot.send_action(out.astype(np.float32))
            self._last_sent = self._ref = out
            self._last_valid_t, self._last_valid_os = now, time.monotonic()
            self.state = "running"
            return "sent"

    def idle(self) -> str:
        """A tick without a command (the queue is empty, or the link is down): the watchdog decides."""
        with self._lock:
            now = self.now()
            if not self.armed:
                return "stopped"
            return self._without_command(now)

    def _without_command(self, now: float) -> str:
        c = self.config
        gap = now - self._last_valid_t
        if gap >= c.stop_after:
            self.stop(f"no valid command for {gap:.2f} s")
            return "stopped"
        if (gap < c.hold_after and c.repeat_last and c.action_mode == "absolute"
                and self._last_sent is not None):
            self._robot.send_action(self._last_sent.astype(np.float32))
            self._event("repeated", f"{gap * 1e3:.0f} ms since the last valid command")
            self.state = "repeating"
            return "repeated"
        self._hold(f"{gap * 1e3:.0f} ms since the last valid command")
        return "held"

    def _hold(self, why: str, level: int = logging.WARNING) -> None:
        self._robot.hold()
        self._ref = None  # the robot settles where it is: the next command is limited from there
        if self.state != "holding":
            self._event("hold", why, level)
        else:
            self.counts["hold_ticks"] += 1
        self.state = "holding"

    def hold(self, why: str = "requested") -> None:
        """Hold now (the runner's last word before a stop); nothing if already stopped."""
        with self._lock:
            if self.armed:
                self._hold(why, logging.INFO)

    def stop(self, reason: str = "requested", kind: str = "stop") -> None:
        """Stop the robot and disarm; only :meth:`arm` lets commands through again. ``kind`` names the
        event: ``stop`` for a fault, ``run_end`` for the orderly end of a run."""
        with self._lock:
            try:
                self._robot.stop()
            finally:
                if self.armed:
                    self._event(kind, reason, logging.ERROR if kind == "stop" else logging.INFO)
                self.armed, self.state = False, "stopped"

    def summary(self) -> dict[str, int]:
        return dict(self.counts)
