"""The robot's control loop: action chunks on a timeline of absolute control ticks.

Every action of a chunk belongs to one tick (the first to the tick of the newest observation sent). The
runner asks for the next chunk while ``d̂ + margin`` ticks of the current one are still to run, ``d̂`` being
the recent round trips' 95th percentile in ticks (warm-up calls left out, so a slow first call is not
taken for the delay). When the reply arrives the ticks that passed meanwhile are dropped, a reply to any
request but the newest is discarded, and each tick's action becomes a weighted mean of what the newest
chunks predicted for it (temporal ensembling; or a crossfade of the first overlapping ticks). Optionally
a server that inpaints gets the actions the robot is committed to with each request. An empty queue
means the safety layer decides (repeat briefly, hold, stop). The runner refuses to start when the robot's
camera is not the one the policy was trained with. Needs no torch.

Nothing from the server is trusted: the hello's shapes are checked and its action range can only narrow the
robot's own limits, and every reply is checked against the hello (dtype, shape, finite, the tick it answers)
before it touches the queue; a bad reply counts as no reply. However :meth:`Runner.run` ends (a finished
task, an exception, Ctrl-C) it ends through the safety layer: hold, then stop.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from .client import ClientBase, ServerError
from .safety import SafetyConfig, SafetyError, SafetyLayer

log = logging.getLogger("mamba_policy.runner")


@dataclass
class Observation:
    """One observation step. ``timestamp``: when it was captured, on the runner's clock
    (``time.monotonic`` unless the runner is given another); ``frame_id``: the camera's frame counter."""

    data: dict[str, np.ndarray]
    timestamp: float
    frame_id: int | None = None


class Robot(Protocol):
    """What a user implements for an arm (see docs/robot.md for a Franka sketch)."""

    control_period: float  # seconds per control tick

    def get_observation(self) -> Observation: ...

    def send_action(self, action: np.ndarray) -> None: ...

    def hold(self) -> None: ...  # keep still (hold the current pose)

    def stop(self) -> None: ...  # stop safely; a re-arm is needed before the next command
    # (stop may be called from the safety watchdog's thread while the control loop is hung)

    def current_action(self) -> np.ndarray: ...  # the command that keeps the robot where it is now

    # optional: ``camera_config`` (a real.CameraConfig, or its hash as a str), compared with the checkpoint's


def age_weights(n: int, decay: float) -> np.ndarray:
    """Ensemble weights of n predictions for one tick, oldest first: exp(-decay * age in chunks), summing to 1."""
    w = np.exp(-decay * np.arange(n)[::-1])
    return w / w.sum()


class CameraMismatchError(RuntimeError):
    """The robot's camera config (intrinsics, pose, crop, points, filters) is not the checkpoint's."""


class ServerSpecError(ValueError):
    """The server's hello does not describe a policy this robot can run (sizes, bounds, horizons)."""


class StartError(RuntimeError):
    """The runner could not start safely (no usable frame, no valid first chunk); nothing has moved."""


def _positive_int(hello: dict, key: str, most: int) -> int:
    v = hello.get(key)
    if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= most:
        raise ServerSpecError(f"the server's hello has {key}={v!r}; need an integer in 1..{most}")
    return v


def check_camera(hello: dict, robot: Any) -> str | None:
    """Raise :class:`CameraMismatchError` when the robot's camera hash differs from the one the served
    checkpoint was trained with; returns the hash checked, or None when either side has none."""
    want = (hello.get("preprocessing") or {}).get("camera_config_hash")
    cam = getattr(robot, "camera_config", None)
    have = cam if isinstance(cam, str) or cam is None else cam.hash()
    if want is None or have is None:
        if want is not None:
            log.warning("the policy was trained on camera config %s but the robot declares no camera_config: "
                        "its clouds cannot be checked", want)
        return None
    if have != want:
        raise CameraMismatchError(
            f"the robot's camera config hash is {have} but the policy was trained with camera config {want}: "
            "another calibration, crop, point count or filter would feed it clouds it has never seen; make the "
            "robot's clouds with the camera config saved with the training data (the checkpoint's config.json has it)")
    return have


@dataclass
class RunnerConfig:
    margin_ticks: int = 1            # ask this many ticks earlier than the delay estimate needs
    warmup_requests: int = 2         # first round trips after a (re)connect not used for the estimate
    probe_requests: int = 3          # measured round trips at start, before the robot moves
    rtt_window: int = 20             # round trips kept for the estimate
    rtt_quantile: float = 0.95
    join: str = "ensemble"           # how a new chunk meets the queue: "ensemble" or "crossfade"
    ensemble_chunks: int = 3         # ensemble: the newest chunks that predicted a tick, averaged
    ensemble_decay: float = 0.5      # ensemble: weight exp(-decay * age in chunks), the newest weighs most
    crossfade_ticks: int = 2         # crossfade: overlapping ticks blended from the old chunk into the new one
    inpaint: bool = False            # send the committed actions for the server to inpaint (if it can)
    request_timeout: float = 1.0     # a request unanswered this long is given up (its reply will be stale)
    reconnect_interval: float = 0.5
    auto_rearm: bool = False         # re-arm after a stop once the server is back (simulators, tests)
    seed: int | None = None          # noise seed sent with every reset
    start_timeout: float = 30.0      # start(): each blocking round trip (a first chunk may compile a model)
    start_frame_timeout: float = 2.0  # start(): how long to wait for a usable (fresh, finite) frame
    max_open_loop: float = 2.0       # seconds of actions a chunk may queue ahead: a long chunk, then silence,
                                     # never runs the robot open loop for longer than this
    telemetry: Any = None            # hooks on_start/on_tick/on_chunk/on_end (mamba_policy.viz.telemetry.Telemetry)

    def __post_init__(self) -> None:
        if self.join not in ("ensemble", "crossfade"):
            raise ValueError(f"join must be 'ensemble' or 'crossfade', got {self.join!r}")
        if self.ensemble_chunks < 1 or self.ensemble_decay < 0:
            raise ValueError("ensemble_chunks must be >= 1 and ensemble_decay >= 0")
        for name in ("request_timeout", "start_timeout", "start_frame_timeout", "max_open_loop"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be a positive number of seconds, got {v!r}")


class Runner:
    """``safety`` holds the robot's own limits (required: a server cannot supply them); the hello's
    ``action_bounds`` only narrow them."""

    def __init__(self, client: ClientBase, robot: Robot, safety: SafetyConfig, config: RunnerConfig | None = None,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep) -> None:
        if not isinstance(safety, SafetyConfig):
            raise TypeError("Runner needs a SafetyConfig with the robot's own limits (low, high, max_delta, "
                            "action_mode); the server's action_bounds can only narrow them")
        self.client, self.config, self.clock, self.sleep = client, config or RunnerConfig(), clock, sleep
        if client.hello is None:
            client.connect()
        hello = client.hello
        self.camera_hash = check_camera(hello, robot)  # before anything can reach the robot
        self.n_obs_steps = _positive_int(hello, "n_obs_steps", 64)
        self.chunk_length = _positive_int(hello, "chunk_length", 4096)
        self.n_action_steps = _positive_int(hello, "n_action_steps", self.chunk_length)
        self.action_dim = _positive_int(hello, "action_dim", 4096)
        if self.action_dim != safety.dim:
            raise ServerSpecError(f"the served policy commands {self.action_dim} dimensions but the robot's "
                                  f"safety limits have {safety.dim}")
        bounds = hello.get("action_bounds")
        if bounds is not None:
            if not isinstance(bounds, dict) or set(bounds) != {"low", "high"}:
                raise ServerSpecError("the server's hello has action_bounds that are not {low, high}")
            try:
                safety = safety.narrowed(bounds["low"], bounds["high"], "the server")
            except ValueError as err:
                raise ServerSpecError(str(err)) from None
        self.safety = SafetyLayer(robot, safety, clock)  # the only path to the robot
        self.period = self.safety.control_period
        self.stats: Counter[str] = Counter()
        self.rtts: deque[float] = deque(maxlen=self.config.rtt_window)
        self.covers_delay = True
        self._reset_state()
        self._last_connect_try = -math.inf
        self._down = False

    def _reset_state(self) -> None:
        self.queue: dict[int, np.ndarray] = {}
        self.predictions: dict[int, list[np.ndarray]] = {}  # tick → what the recent chunks said for it
        self.executed: dict[int, np.ndarray] = {}  # tick → the action that reached the robot
        self.history: deque[tuple[int, dict]] = deque(maxlen=self.n_obs_steps)
        self._outstanding: tuple[int, float, int] | None = None  # request id, sent at, its step
        self._chunk_start: int | None = None
        self._chunk_at = -math.inf  # when the newest valid chunk arrived (the loop's clock)
        self._started = False  # a chunk has arrived since the last reset
        self._warmup_left = self.config.warmup_requests

    # ------------------------------------------------------------------ delay

    def delay_ticks(self) -> int:
        """Ticks a request takes to come back (its quantile over recent round trips), at least 1."""
        if not self.rtts:
            return 1
        q = float(np.quantile(np.asarray(self.rtts), self.config.rtt_quantile))
        return max(1, math.ceil(q / self.period))

    def _record_rtt(self, rtt: float) -> None:
        if self._warmup_left > 0:
            self._warmup_left -= 1
            return
        self.rtts.append(rtt)

    def _fresh_observation(self) -> dict[str, np.ndarray]:
        """A usable frame (fresh, new, finite, on this clock) for start(), waiting a little for one: a stale
        frame must never feed the chunk the robot starts with."""
        wait = min(self.period, 0.05)
        tries = max(1, math.ceil(self.config.start_frame_timeout / wait)) + 1  # bounded whatever the clock says
        faults = self.safety.counts["clock_fault"]
        deadline = self.safety.now() + self.config.start_frame_timeout
        for i in range(tries):
            seen = dict(self.safety.counts)
            obs, usable = self.safety.observe()
            if self.safety.counts["clock_fault"] > faults:
                raise StartError("the clock stepped backwards or read NaN while starting: the robot was not armed")
            if usable:
                return {k: np.asarray(v, np.float32) for k, v in obs.data.items()}
            if self.safety.now() >= deadline or i == tries - 1:
                why = [k for k, n in self.safety.counts.items() if n > seen.get(k, 0)]
                raise StartError(f"no usable camera frame within {self.config.start_frame_timeout:.1f} s "
                                 f"({', '.join(why) or 'no frame'}; the safety log names each): the robot was "
                                 "not armed")
            self.sleep(wait)
        raise AssertionError("unreachable")

    def _first_chunk(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        try:
            reply = self.client.infer_blocking({k: v[None] for k, v in obs.items()}, 0,
                                               timeout=self.config.start_timeout)
        except (ServerError, TimeoutError, ConnectionError) as err:
            raise StartError(f"no first chunk from the server: {err}; the robot was not armed") from None
        actions, why = self._check_reply(reply, 0)
        if actions is None:
            raise StartError(f"the server's first chunk was refused ({why}); the robot was not armed")
        return actions

    def start(self) -> dict:
        """Reset the session, measure the round trip with the robot still, say whether a chunk covers it,
        and fetch the first chunk (for tick 0 of :meth:`run`) from a fresh frame; then arm."""
        c = self.config
        faults = self.safety.counts["clock_fault"]
        self.client.reset(c.seed)
        stacked = {k: v[None] for k, v in self._fresh_observation().items()}
        for i in range(c.warmup_requests + c.probe_requests):
            t = self.safety.now()
            try:
                reply = self.client.infer_blocking(stacked, 0, timeout=c.start_timeout)
            except (ServerError, TimeoutError, ConnectionError) as err:
                raise StartError(f"round-trip probe {i + 1} failed: {err}; the robot was not armed") from None
            rtt = reply.get("rtt_s")
            self._record_rtt(rtt if isinstance(rtt, float) and math.isfinite(rtt) and rtt >= 0
                             else self.safety.now() - t)
        self._warmup_left = 0
        d = self.delay_ticks()
        # one request is in flight at a time, so a chunk arriving d ticks after its observation must
        # last until the next one, sent on its arrival, is back: d + d + margin ticks
        need = 2 * d + c.margin_ticks
        self.covers_delay = need <= self.chunk_length
        p95 = float(np.quantile(np.asarray(self.rtts), c.rtt_quantile)) if self.rtts else float("nan")
        info = {"rtt_p95_ms": p95 * 1e3, "delay_ticks": d, "needed_ticks": need, "chunk_length": self.chunk_length,
                "n_action_steps": self.n_action_steps, "period_s": self.period, "covers_delay": self.covers_delay}
        if not self.covers_delay:
            log.warning("a chunk holds %d actions but needs %d (twice the measured delay of %d ticks at %.0f ms "
                        "per tick, + %d margin): the queue will run dry; use a longer horizon, a faster sampler "
                        "or a slower control rate", self.chunk_length, need, d, self.period * 1e3, c.margin_ticks)
        elif d + c.margin_ticks > self.n_action_steps:
            log.info("the delay (%d ticks) exceeds n_action_steps (%d): chunks run past their trained "
                     "execution horizon", d, self.n_action_steps)
        log.info("runner start: %s", info)
        self.client.reset(c.seed)
        self._reset_state()
        # the first chunk is fetched with the robot still, from a fresh frame, so the timeline starts full
        obs = self._fresh_observation()
        self.history.append((0, obs))
        actions = self._first_chunk(obs)
        self._warmup_left = 0
        self._merge(actions, 0, 0)
        if self.safety.counts["clock_fault"] > faults:
            raise StartError("the clock stepped backwards or read NaN while starting: the robot was not armed")
        self.safety.arm()
        if c.telemetry is not None:
            c.telemetry.on_start(self, info)
        return info

    # ------------------------------------------------------------------ one tick

    def step(self, tick: int) -> str:
        """Observe, take replies, maybe ask for a chunk, then send this tick's action (or let safety decide)."""
        obs, usable = self.safety.observe()
        if usable:
            self.history.append((tick, {k: np.asarray(v, np.float32) for k, v in obs.data.items()}))
        if self._link(tick):
            self._take_replies(tick)
            self._maybe_request(tick, usable)
        for t in [t for t in self.queue if t < tick]:
            del self.queue[t]
        if self.queue and self.safety.now() - self._chunk_at > self.config.max_open_loop:
            self.stats["open_loop_expired"] += 1  # no valid chunk for too long: the plan is too old to follow
            self.queue.clear()
            self.predictions.clear()
        action = self.queue.pop(tick, None)
        if action is None:
            self.stats["empty_queue_ticks" if self._started else "waiting_ticks"] += 1
            outcome = self.safety.idle()
        else:
            outcome = self.safety.command(action)
        if self.config.inpaint:  # only a prefix for inpainting reads what was executed
            if outcome == "sent":
                self.executed[tick] = self.safety.last_sent
            for t in [t for t in self.executed if t <= tick - self.n_obs_steps]:
                del self.executed[t]
        self.stats[outcome] += 1
        if self.config.telemetry is not None:
            self.config.telemetry.on_tick(self, tick, outcome)
        return outcome

    def _link(self, tick: int) -> bool:
        if self.client.connected:
            return True
        if not self._down:
            self._lost(ConnectionError("the connection closed"))
        now = self.safety.now()
        if now - self._last_connect_try < self.config.reconnect_interval:
            return False
        self._last_connect_try = now
        try:
            self.client.connect(timeout=max(0.2, self.config.reconnect_interval))
            self.client.reset(self.config.seed)
        except (ConnectionError, TimeoutError, ServerError, OSError) as err:
            self.stats["reconnect_failures"] += 1
            log.debug("reconnect failed: %s", err)
            return False
        self.stats["reconnects"] += 1
        self._down = False
        log.warning("reconnected to the policy server at tick %d; session reset", tick)
        self._reset_state()
        self.rtts.clear()
        if not self.safety.armed and self.config.auto_rearm:
            try:
                self.safety.arm()
            except SafetyError as err:
                log.warning("could not re-arm: %s", err)
        return True

    def _lost(self, err: Exception) -> None:
        if not self._down:
            log.warning("lost the policy server: %s; the queue runs on, then the safety layer holds", err)
            self.stats["link_lost"] += 1
        self._down = True
        self.client.connected = False
        self._outstanding = None

    def _check_reply(self, reply: Any, step: int) -> tuple[np.ndarray | None, str]:
        """The reply's actions if it is a result for observation tick ``step`` of shape (chunk_length,
        action_dim), float32 and finite; else None and why."""
        if not isinstance(reply, dict) or reply.get("type") != "result":
            return None, "not a result"
        start = reply.get("start_step")
        if isinstance(start, bool) or not isinstance(start, int):
            return None, f"start_step {str(start)[:40]!r} is not an integer"
        if start != step:
            return None, f"start_step {start} answers another tick than the request's {step}"
        a = reply.get("actions")
        if not isinstance(a, np.ndarray) or a.dtype != np.float32:
            return None, f"actions are not a float32 array ({type(a).__name__})"
        if a.shape != (self.chunk_length, self.action_dim):
            return None, f"actions of shape {a.shape}, the hello says ({self.chunk_length}, {self.action_dim})"
        if not np.isfinite(a).all():
            return None, "actions hold NaN or inf"
        return a, ""

    def _take_replies(self, tick: int) -> None:
        try:
            replies = self.client.poll()
        except ConnectionError as err:
            return self._lost(err)
        now = self.safety.now()
        for reply in replies:
            if not isinstance(reply, dict):
                self.stats["bad_replies"] += 1
                continue
            rid = reply.get("request_id")
            if self._outstanding is None or isinstance(rid, bool) or rid != self._outstanding[0]:
                if reply.get("type") in ("result", "error"):
                    self.stats["stale_replies"] += 1
                continue
            _, sent_at, step = self._outstanding
            self._outstanding = None
            if reply.get("type") == "error":
                self.stats[f"server_error_{str(reply.get('code'))[:40]}"] += 1
                log.warning("server error: %s: %s", str(reply.get("code"))[:40], str(reply.get("message"))[:300])
                continue
            actions, why = self._check_reply(reply, step)
            if actions is None:  # counts as no reply: the queue (then the safety layer) covers the tick
                self.stats["bad_replies"] += 1
                log.warning("refused a reply to request %s: %s", rid, why)
                continue
            rtt = reply.get("rtt_s")
            rtt = rtt if isinstance(rtt, float) and math.isfinite(rtt) and rtt >= 0 else now - sent_at
            self._record_rtt(rtt)
            before = self.queue  # _merge makes a new queue: this is the plan the chunk replaces
            self._merge(actions, step, tick)
            if self.config.telemetry is not None:
                self.config.telemetry.on_chunk(self, step, tick, actions, rtt, before)
        if self._outstanding is not None and now - self._outstanding[1] > self.config.request_timeout:
            self.stats["timeouts"] += 1
            self._outstanding = None  # its reply, if it ever comes, is stale

    def _merge(self, actions: np.ndarray, start: int, tick: int) -> None:
        late = max(0, tick - start)
        self.stats["dropped_steps"] += min(late, len(actions))
        horizon = tick + max(1, math.floor(self.config.max_open_loop / self.period))
        new = {start + i: a for i, a in enumerate(actions) if tick <= start + i < horizon}
        if not new:
            return
        if self.config.join == "ensemble":
            self.queue = self._ensemble(new, tick)
        else:
            overlap = sorted(t for t in new if t in self.queue)[: self.config.crossfade_ticks]
            n = len(overlap)
            for i, t in enumerate(overlap):
                w = (i + 1) / (n + 1)
                new[t] = (1 - w) * self.queue[t] + w * new[t]
            self.queue = new
        self._chunk_start = start
        self._chunk_at = self.safety.now()
        self._started = True
        self.stats["chunks"] += 1

    def _ensemble(self, new: dict[int, np.ndarray], tick: int) -> dict[int, np.ndarray]:
        """Temporal ensembling: each tick's action is a weighted mean of what the newest chunks predicted
        for it. Under delay a chunk is computed from an observation several ticks old; averaging it with
        its predecessors' plans for the same ticks keeps one stale plan from steering alone."""
        c = self.config
        kept = {t: p for t, p in self.predictions.items() if t >= tick}
        for t, a in new.items():
            kept.setdefault(t, []).append(np.asarray(a, np.float64))
        out = {}
        for t, preds in kept.items():
            preds[:] = preds[-c.ensemble_chunks:]
            if t in new:  # a tick past the new chunk's end is no longer planned
                out[t] = (age_weights(len(preds), c.ensemble_decay) @ np.stack(preds)).astype(np.float32)
        self.predictions = {t: p for t, p in kept.items() if t in new}
        return out

    def _maybe_request(self, tick: int, usable: bool) -> None:
        if self._outstanding is not None or not self.history:
            return
        if self._chunk_start is not None:
            exec_end = self._chunk_start + self.n_action_steps
            remaining = sum(1 for t in self.queue if tick <= t < exec_end)
            queued = sum(1 for t in self.queue if t >= tick)
            if min(remaining, queued) > self.delay_ticks() + self.config.margin_ticks:
                return
        if not usable:  # only ask with a fresh frame; the queue (or the safety layer) covers the wait
            self.stats["skipped_requests"] += 1
            return
        newest = self.history[-1][0]
        obs = {k: np.stack([h[1][k] for h in self.history]) for k in self.history[-1][1]}
        try:
            rid = self.client.infer(obs, newest, prefix=self._committed(newest, tick))
        except ConnectionError as err:
            return self._lost(err)
        self._outstanding = (rid, self.safety.now(), newest)
        self.stats["requests"] += 1

    def _committed(self, newest: int, tick: int) -> tuple[int, np.ndarray] | None:
        """The actions this chunk cannot change, for a server that inpaints: those executed since the
        oldest observation sent, then the queued ones for the ticks the reply is expected to take."""
        if not (self.config.inpaint and self.client.hello.get("inpainting")):
            return None
        ticks = range(newest - self.n_obs_steps + 1, tick + self.delay_ticks() + self.config.margin_ticks)
        run: list[np.ndarray] = []
        first = None
        for t in ticks:
            a = self.executed.get(t) if t < tick else self.queue.get(t)
            if a is None:
                if run:
                    break  # a gap: only a contiguous run
                continue
            first = t if first is None else first
            run.append(np.asarray(a, np.float32))
        if not run:
            return None
        self.stats["inpainted_requests"] += 1
        return first, np.stack(run)

    # ------------------------------------------------------------------ the loop

    def run(self, max_ticks: int | None = None, until: Callable[[], bool] | None = None,
            start: bool = True) -> dict:
        """Tick at the robot's control period until ``until()`` or ``max_ticks``. However it ends (done, an
        exception, KeyboardInterrupt) the robot is held, then stopped; the next run's start() re-arms."""
        ended, kind = "the run finished", "run_end"
        try:
            info = self.start() if start else {}
            t0 = self.safety.now()
            tick = 0
            while (max_ticks is None or tick < max_ticks) and not (until and until()):
                self.step(tick)
                tick += 1
                now = self.safety.now()
                behind = math.floor((now - t0) / self.period) - tick
                if behind > 0:  # a tick took too long: the timeline moves on, the robot does not wait
                    self.stats["overrun_ticks"] += behind
                    tick += behind
                # never longer than a period, whatever the clock claims
                self.sleep(min(self.period, max(0.0, t0 + tick * self.period - self.safety.now())))
            self.stats["ticks"] = tick
            return {**info, **self.summary()}
        except BaseException as err:
            ended, kind = f"the runner failed: {type(err).__name__}: {' '.join(str(err).split())[:200]}", "stop"
            raise
        finally:
            try:
                self.safety.hold(ended)
            finally:
                self.safety.stop(ended, kind)
                if self.config.telemetry is not None:  # after the stop, so the log ends with it
                    self.config.telemetry.on_end(self)

    def close(self) -> None:
        """Stop the robot, end the watchdog thread and close the connection."""
        try:
            if self.safety.armed:  # a stopped robot was stopped through the layer already
                self.safety.stop("runner closed", "run_end")
        finally:
            self.safety.close()
            self.client.close()

    def summary(self) -> dict[str, Any]:
        rtts = np.asarray(self.rtts) * 1e3 if self.rtts else np.zeros(1)
        return {"runner": dict(self.stats), "safety": self.safety.summary(),
                "rtt_ms_p50": float(np.percentile(rtts, 50)), "rtt_ms_p95": float(np.percentile(rtts, 95))}
