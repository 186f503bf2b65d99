"""One policy, many robots: the model behind the protocol, over websockets or in-process.

:class:`PolicyService` owns the model, the sampler and the sessions; it validates every message before any
of it reaches the model and runs inference on one worker thread. Each session keeps its own observation
history; while a session's request waits for the worker a newer one replaces it (the old one is answered
``superseded``), so a robot never gets a chunk computed from an observation it has already replaced.
A session belongs to the connection whose hello created it: the server issues its id and a resume token,
and only that token moves it to another connection. :class:`PolicyServer` puts the service on a websocket
(plus ``GET /healthz``) with a connection cap, a bounded outbound queue per connection, optional TLS and an
Origin allow-list; :class:`InProcessClient` calls the service directly with the robot client's interface.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import ipaddress
import json
import logging
import math
import queue
import secrets
import socket
import ssl
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from . import protocol as P
from .background import BackgroundServer
from .client import ClientBase

log = logging.getLogger("mamba_policy.serve")

# Before a successful hello a connection is anyone: its messages are small, simple and few.
PRE_HELLO_BYTES = 64 * 2**10
PRE_HELLO_OBJECTS = 256
PRE_HELLO_MESSAGES = 16
# An observation is refused when a value lies more than this many training ranges outside the range
# (in normalised units the range is [-1, 1], so accepted is [-1 - 2·margin, 1 + 2·margin]).
RANGE_MARGIN = 1.0
# close codes (RFC 6455): 1008 policy violation (slow reader, flooding), 1013 try again later (full)
CLOSE_POLICY, CLOSE_FULL = 1008, 1013


def is_loopback(host: str | None) -> bool:
    if host in ("localhost", "127.0.0.1", "::1"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except (TypeError, ValueError):
        return False


def checkpoint_sha256(directory: str | Path) -> str:
    """sha256 over model.safetensors then config.json: what the robot should check it is talking to."""
    h = hashlib.sha256()
    for name in ("model.safetensors", "config.json"):
        with open(Path(directory) / name, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def checkpoint_camera(checkpoint: str | Path | None) -> dict:
    """The ``camera_config`` and its hash a checkpoint trained on recorded data keeps ({} otherwise)."""
    try:
        meta = json.loads((Path(checkpoint) / "config.json").read_text()) if checkpoint else {}
    except (OSError, ValueError):
        return {}
    return {k: meta[k] for k in ("camera_config", "camera_config_hash") if k in meta}


def checkpoint_control_hz(checkpoint: str | Path | None) -> float | None:
    """The control rate a checkpoint trained on recorded data keeps in its config.json (None otherwise)."""
    try:
        hz = json.loads((Path(checkpoint) / "config.json").read_text()).get("control_hz") if checkpoint else None
    except (OSError, ValueError, AttributeError):
        return None
    return float(hz) if isinstance(hz, (int, float)) and not isinstance(hz, bool) and hz > 0 else None


def preprocessing_info(config, crop: Any = None, camera: dict | None = None) -> dict:
    """What turns a depth image into the policy's input (crop box, point count, colour, and the camera
    config with its hash for a checkpoint trained on recorded data), and a hash of it all."""
    if crop is None and config.task and config.task.startswith("metaworld/"):
        try:
            from ..sim.metaworld import crop_for

            box = crop_for(config.task)
            crop = {"low": list(box.low), "high": list(box.high)}
        except Exception:  # no simulator installed on this machine: the crop is unknown here
            crop = None
    info = {"num_points": config.num_points, "crop": crop, "use_pc_color": config.use_pc_color, **(camera or {})}
    info["sha256"] = hashlib.sha256(json.dumps(info, sort_keys=True).encode()).hexdigest()[:16]
    return info


class Session:
    """One robot's state; ``owner`` is the connection it belongs to (None while it waits to be resumed)."""

    def __init__(self, n_obs_steps: int, owner: "Connection | None",
                 new_generator: Callable[[int | None], Any]) -> None:
        self.id = secrets.token_hex(8)
        self.resume_token = secrets.token_urlsafe(24)
        self.n_obs_steps = n_obs_steps
        self.owner = owner
        self.detached_at: float | None = None
        self.history: OrderedDict = OrderedDict()  # tick → {key: (…) array}
        self._new_generator = new_generator  # seed (None: a fresh one) → the model's noise generator
        self.generator = new_generator(None)
        self.lock = threading.Lock()  # the worker reads the history while the loop may reset it
        self.requests = 0
        self.last_request_id = -1

    def reset(self, seed: int | None) -> None:
        with self.lock:
            self.history.clear()
            self.generator = self._new_generator(None if seed is None else int(seed))

    def observe(self, obs: dict[str, np.ndarray], step: int) -> dict[str, np.ndarray]:
        """Add the request's steps (the newest is ``step``) and return the model's To steps, the oldest
        repeated after a reset as DP3's multi-step wrapper does."""
        k = next(iter(obs.values())).shape[0]
        for i in range(k):
            self.history[step - k + 1 + i] = {key: a[i] for key, a in obs.items()}
        for tick in [t for t in self.history if t > step]:  # a reply for an earlier tick: forget the newer
            del self.history[tick]
        while len(self.history) > self.n_obs_steps:
            self.history.popitem(last=False)
        ticks = sorted(self.history)[-self.n_obs_steps:]
        ticks = [ticks[0]] * (self.n_obs_steps - len(ticks)) + ticks
        return {key: np.stack([self.history[t][key] for t in ticks]) for key in obs}


class Connection:
    """One client: where its replies go (``send``, callable from any thread), how it is closed
    (``close(code, reason)``), its session and its message budget (a token bucket)."""

    def __init__(self, send: Callable[[dict], None], close: Callable[[int, str], None] | None = None,
                 rate: float = math.inf, burst: int = 1) -> None:
        self.send, self.close = send, close or (lambda code, reason: None)
        self.session: Session | None = None
        self.authorized = False  # a hello passed the token check
        self.last_request_id = -1
        self.messages = 0
        self.rate, self.burst = float(rate), max(1, int(burst))
        self._tokens, self._t = float(self.burst), time.monotonic()
        self._refused = 0.0  # refused messages, forgiven at ``rate`` a second

    def allow(self) -> bool:
        """Take one message from the bucket (``rate`` a second, at most ``burst`` saved up)."""
        if math.isinf(self.rate):
            return True
        now = time.monotonic()
        dt, self._t = now - self._t, now
        self._tokens = min(self.burst, self._tokens + dt * self.rate)
        self._refused = max(0.0, self._refused - dt * self.rate)
        if self._tokens >= 1:
            self._tokens -= 1
            return True
        self._refused += 1
        return False

    @property
    def flooding(self) -> bool:
        """Refused faster than they are forgiven, ``burst`` times over: more than twice the rate."""
        return self._refused > self.burst


@dataclass
class _Job:
    conn: Connection
    session: Session
    request_id: int
    obs: dict
    step: int
    noise: np.ndarray | None
    prefix: tuple[int, np.ndarray] | None  # (first tick, committed actions) to inpaint
    t_recv: float
    decode_ms: float


class PolicyService:
    """The model, its sessions and one inference worker; transport-independent (``handle`` + ``Connection``).

    ``rate_limit`` (messages a second, ``burst`` saved up) applies to every connection; a session whose
    connection was lost is kept ``resume_s`` seconds for a hello with its resume token. ``warmup`` runs one
    full chunk on a dummy observation here, so a lazily compiled backend is ready before any client.
    ``range_margin``: observations more than this many training ranges outside the range are refused
    (``out_of_range``); None turns the check off (synthetic robots in tests).

    ``policy`` is a torch policy, sampled by the backend ``backend`` names (:class:`.engine.TorchEngine`), or
    any model with that engine's methods (``config``, ``stats``, ``generator``, ``noise``, ``trajectory``):
    ``mamba_policy.edge.EdgePolicy`` serves an exported policy without torch through this same service."""

    def __init__(self, policy, backend: str = "torch", precision: str = "fp32", threads: int | None = None,
                 checkpoint: str | Path | None = None, token: str | None = None, control_hz: float | None = None,
                 crop: Any = None, max_bytes: int = P.MAX_MESSAGE_BYTES, rate_limit: float = 500.0,
                 burst: int = 500, resume_s: float = 60.0, max_detached: int = 64, warmup: bool = True,
                 range_margin: float | None = RANGE_MARGIN) -> None:
        if hasattr(policy, "trajectory"):  # a model that needs no torch (an exported policy)
            self.engine = policy
        else:
            from .engine import TorchEngine

            self.engine = TorchEngine(policy, backend, precision, threads)
            self.policy, self.sampler = self.engine.policy, self.engine.sampler
        c = self.engine.config
        self.config, self.token, self.max_bytes = c, token, max_bytes
        self.rate_limit, self.burst, self.resume_s, self.max_detached = rate_limit, burst, resume_s, max_detached
        if range_margin is not None and not (math.isfinite(range_margin) and range_margin >= 0):
            raise ValueError(f"range_margin must be a finite number >= 0 or None, got {range_margin!r}")
        self.range_margin = range_margin
        # health details without a token: only where no token is set and nothing beyond this machine can ask
        # (PolicyServer sets this from its address; an in-process service is this machine)
        self.details_without_token = True
        channels = 6 if c.use_pc_color else 3
        self.spec = P.ObsSpec({"point_cloud": (c.num_points, channels), "agent_pos": (c.state_dim,)},
                              n_obs_steps=c.n_obs_steps, frame="world")
        self._ranges = self._training_ranges()
        stats = self.engine.stats("action")
        self.info = {
            "checkpoint_sha256": self.engine.checkpoint_sha256 or (checkpoint_sha256(checkpoint) if checkpoint else None),
            "task": c.task, "policy": c.name, "obs_spec": self.spec.to_dict(),
            "horizon": c.horizon, "n_obs_steps": c.n_obs_steps, "n_action_steps": c.n_action_steps,
            # a result holds the actions from the newest observation's tick to the end of the horizon
            "chunk_length": c.horizon - c.n_obs_steps + 1,
            "action_dim": c.action_dim,
            "action_bounds": {"low": stats["min"].tolist(), "high": stats["max"].tolist()},
            "control_hz": control_hz if control_hz is not None else checkpoint_control_hz(checkpoint),
            "preprocessing": preprocessing_info(c, crop, checkpoint_camera(checkpoint)),
            "inference": self.engine.backend, "precision": self.engine.precision, "sampler": c.sampler, "steps": c.num_inference_steps,
            "spacing": c.timestep_spacing,
            # infer may carry the actions the robot has committed to; they are inpainted into the chunk
            "inpainting": True,
            "warmup_ms": None,
            # observations more than this many training ranges outside the range are refused (null: not checked)
            "range_margin": range_margin,
        }
        self.sessions: dict[str, Session] = {}
        self.counts = {"requests": 0, "results": 0, "ignored_old_requests": 0, "inpainted": 0, "resumed": 0,
                       "closed_slow_reader": 0, "closed_flooding": 0,
                       **{f"error_{code}": 0 for code in P.ERROR_CODES}}
        self._pending: OrderedDict[str, _Job] = OrderedDict()
        self._cv = threading.Condition()
        self._closed = False
        self._t0 = time.monotonic()
        if warmup:
            self.info["warmup_ms"] = round(self._warm_up(), 1)
        self._worker = threading.Thread(target=self._work, daemon=True, name="policy-worker")
        self._worker.start()

    def connection(self, send: Callable[[dict], None], close: Callable[[int, str], None] | None = None) -> Connection:
        """A new client of this service, with its rate limit."""
        return Connection(send, close, self.rate_limit, self.burst)

    # ------------------------------------------------------------------ messages

    def handle(self, data: Any, conn: Connection) -> None:
        """One message from a client; every reply (or error) goes through ``conn.send``."""
        t_recv = time.perf_counter()
        sid = rid = None
        try:
            conn.messages += 1
            if not conn.allow():
                if conn.flooding:  # it ignores the errors: stop reading it
                    self.counts["closed_flooding"] += 1
                    conn.close(CLOSE_POLICY, "rate limit exceeded")
                raise P.ProtocolError("rate_limited", f"over {self.rate_limit:g} messages a second "
                                                      f"(burst {self.burst}); message dropped")
            hello_done = conn.authorized
            if not hello_done and conn.messages > PRE_HELLO_MESSAGES:
                self.counts["closed_flooding"] += 1
                conn.close(CLOSE_POLICY, "too many messages before a hello")
                raise P.ProtocolError("hello_required", f"no successful hello in {PRE_HELLO_MESSAGES} messages")
            if hello_done:
                msg = P.unpack(data, self.max_bytes)
            else:
                msg = P.unpack(data, min(self.max_bytes, PRE_HELLO_BYTES), PRE_HELLO_OBJECTS)
            sid, rid = msg["session_id"], msg["request_id"]
            kind = msg["type"]
            if kind not in ("hello", "infer", "reset", "health"):
                raise P.ProtocolError("unknown_type", f"a client may not send {kind!r} messages")
            if rid is None:
                raise P.ProtocolError("bad_envelope", f"{kind} needs an integer request_id")
            if rid <= conn.last_request_id:
                self.counts["ignored_old_requests"] += 1  # a duplicate or overtaken copy: answered once already
                return None
            conn.last_request_id = rid
            self.counts["requests"] += 1
            if kind == "hello":
                return conn.send(self._hello(msg, conn))
            if kind == "health":
                return conn.send(P.message("health", sid, rid, **self.health(self._details_for(conn))))
            session = conn.session
            if session is None or session.id != sid:
                raise P.ProtocolError("hello_required", "send hello first and use the session_id its reply gives")
            session.last_request_id = rid
            if kind == "reset":
                seed = msg.get("seed")
                if seed is not None and (not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed < 2**63):
                    raise P.ProtocolError("bad_request", "seed must be an integer in [0, 2**63) or nil")
                session.reset(seed)
                self._drop_pending(session.id)
                return conn.send(P.message("reset", sid, rid))
            self._queue(self._infer_job(msg, conn, session, t_recv))
        except P.ProtocolError as err:
            self.counts[f"error_{err.code}"] += 1
            conn.send(P.error(err.code, err.message, sid if isinstance(sid, str) else None,
                              rid if isinstance(rid, int) else None))
        except Exception as err:  # a check this side lacks: the log gets the traceback, the client one line
            log.exception("refusing a message that broke a check")
            self.counts["error_internal"] += 1
            conn.send(P.error("internal", f"the server could not check this message ({type(err).__name__})",
                              sid if isinstance(sid, str) else None, rid if isinstance(rid, int) else None))

    def _details_for(self, conn: Connection) -> bool:
        return conn.authorized if self.token is not None else self.details_without_token

    def _hello(self, msg: dict, conn: Connection) -> dict:
        token = msg.get("token")
        if self.token is not None and not (isinstance(token, str)
                                           and hmac.compare_digest(token.encode(), self.token.encode())):
            raise P.ProtocolError("unauthorized", "wrong or missing token")
        sid, resume = msg["session_id"], msg.get("resume_token")
        if sid is None:  # a new session; a connection holds one at a time
            session = Session(self.config.n_obs_steps, conn, self.engine.generator)
            if conn.session is not None:
                self.close_session(conn.session.id)
            self.sessions[session.id] = session
        else:
            session = self.sessions.get(sid)
            if session is None or not (isinstance(resume, str)
                                       and hmac.compare_digest(resume.encode(), session.resume_token.encode())):
                raise P.ProtocolError("bad_resume", "session unknown here or wrong resume_token; send hello "
                                                    "with a nil session_id for a new session")
            if session.owner is not conn:  # the owner's link is gone (or half-open): the session moves here
                if conn.session is not None:
                    self.close_session(conn.session.id)
                if session.owner is not None:
                    session.owner.session = None
                session.owner, session.detached_at = conn, None
                self.counts["resumed"] += 1
        conn.session, conn.authorized = session, True
        conn.last_request_id = session.last_request_id = max(conn.last_request_id, session.last_request_id)
        return P.message("hello", session.id, msg["request_id"], resume_token=session.resume_token, **self.info)

    def disconnect(self, conn: Connection, clean: bool) -> None:
        """The connection is gone: its session is closed after a clean close, kept for a resume otherwise."""
        session, conn.session = conn.session, None
        if session is None or session.owner is not conn:
            return
        if clean:
            self.close_session(session.id)
            return
        session.owner, session.detached_at = None, time.monotonic()
        self._drop_pending(session.id)
        self._prune_detached()

    def _prune_detached(self) -> None:
        now = time.monotonic()
        detached = sorted((s.detached_at, s.id) for s in list(self.sessions.values()) if s.owner is None)
        for i, (at, sid) in enumerate(detached):
            if now - at > self.resume_s or len(detached) - i > self.max_detached:
                self.close_session(sid)

    def _infer_job(self, msg: dict, conn: Connection, session: Session, t_recv: float) -> _Job:
        step = msg.get("step")
        if not isinstance(step, int) or isinstance(step, bool) or not -2**62 < step < 2**62:
            raise P.ProtocolError("bad_request", "infer needs an integer step (the newest observation's tick)")
        obs = self.spec.check(msg.get("obs"), self.max_bytes)
        self._check_range(obs)
        noise = msg.get("noise")
        if noise is not None:
            noise = P.decode_array(noise, "noise", self.max_bytes)
            shape = (self.config.horizon, self.config.action_dim)
            if noise.dtype != np.float32 or noise.shape != shape:
                raise P.ProtocolError("bad_shape", f"noise must be float32 of shape {shape}, got "
                                                   f"{noise.dtype.name} {noise.shape}")
            if np.abs(noise).max(initial=0.0) > 100:
                raise P.ProtocolError("out_of_range", "noise values must be standard normal draws (|x| <= 100)")
        return _Job(conn, session, msg["request_id"], obs, step, noise, self._check_prefix(msg.get("prefix")),
                    t_recv, (time.perf_counter() - t_recv) * 1e3)

    def _training_ranges(self) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        """key → (scale, offset, min, max) of the normaliser, for the keys whose statistics fit the spec."""
        out = {}
        for key, tail in self.spec.shapes.items():
            try:
                st = self.engine.stats(key)
            except KeyError:
                continue
            if st["scale"].shape == (tail[-1],):
                out[key] = (st["scale"], st["offset"], st["min"], st["max"])
        return out

    def _check_range(self, obs: dict[str, np.ndarray]) -> None:
        """Refuse values far outside what the policy was trained on: their actions are meaningless (and
        extreme ones overflow to NaN)."""
        if self.range_margin is None:
            return
        limit = 1.0 + 2.0 * self.range_margin
        for key, (scale, offset, lo, hi) in self._ranges.items():
            z = np.abs(obs[key].astype(np.float64) * scale + offset)
            if (z > limit).any():
                idx = np.unravel_index(int(np.argmax(z > limit)), z.shape)
                d = idx[-1]
                raise P.ProtocolError("out_of_range", f"{key}{list(map(int, idx))} = {float(obs[key][idx]):.4g} is "
                                                      f"far outside the training range [{lo[d]:.4g}, {hi[d]:.4g}] "
                                                      f"(more than {self.range_margin:g} range beyond it)")

    def _check_prefix(self, prefix: Any) -> tuple[int, np.ndarray] | None:
        """``{"start_step": tick, "actions": (k, Da) float32}`` → (tick, actions), checked; None if absent."""
        if prefix is None:
            return None
        c = self.config
        if not isinstance(prefix, dict) or set(prefix) != {"start_step", "actions"}:
            raise P.ProtocolError("bad_request", "prefix must be a map with exactly start_step and actions")
        start = prefix["start_step"]
        if not isinstance(start, int) or isinstance(start, bool) or not -2**62 < start < 2**62:
            raise P.ProtocolError("bad_request", "prefix start_step must be an integer tick")
        actions = P.decode_array(prefix["actions"], "prefix actions", self.max_bytes)
        if actions.dtype != np.float32 or actions.ndim != 2 or actions.shape[1] != c.action_dim \
                or not 1 <= actions.shape[0] <= c.horizon:
            raise P.ProtocolError("bad_shape", f"prefix actions must be float32 (k, {c.action_dim}) with 1 <= k <= "
                                               f"{c.horizon}, got {actions.dtype.name} {actions.shape}")
        a = self.engine.stats("action")
        lo, hi = a["min"], a["max"]
        span, m = np.maximum(hi - lo, 1.0), self.range_margin
        if m is not None and ((actions < lo - m * span) | (actions > hi + m * span)).any():
            raise P.ProtocolError("out_of_range", "prefix actions lie far outside the demonstrations' action range")
        return start, actions  # decode_array refused NaN and inf

    def health(self, details: bool = True) -> dict:
        """Liveness for anyone; uptime, sessions, counts and the checkpoint only for ``details``."""
        if not details:
            return {"status": "ok"}
        with self._cv:
            pending = len(self._pending)
        attached = sum(s.owner is not None for s in list(self.sessions.values()))
        return {"status": "ok", "uptime_s": round(time.monotonic() - self._t0, 3), "sessions": attached,
                "detached_sessions": len(self.sessions) - attached, "pending": pending,
                "counts": {k: v for k, v in self.counts.items() if v},
                "checkpoint_sha256": self.info["checkpoint_sha256"], "warmup_ms": self.info["warmup_ms"]}

    def close_session(self, session_id: str) -> None:
        self._drop_pending(session_id)
        session = self.sessions.pop(session_id, None)
        if session is not None and session.owner is not None and session.owner.session is session:
            session.owner.session = None

    # ------------------------------------------------------------------ the worker

    def _warm_up(self) -> float:
        """One full chunk on an observation at the middle of the training range; its time in ms."""
        c = self.config
        batch = {}
        for key, tail in self.spec.shapes.items():
            a = np.zeros((1, c.n_obs_steps, *tail), np.float32)
            if key in self._ranges:
                _, _, lo, hi = self._ranges[key]
                a[...] = ((lo + hi) / 2).astype(np.float32)
            batch[key] = a
        t = time.perf_counter()
        traj = self.engine.trajectory(batch, np.zeros((1, c.horizon, c.action_dim), np.float32))
        if not np.isfinite(traj).all():
            raise ValueError("warm-up: the policy produced NaN or inf actions on a mid-range observation")
        return (time.perf_counter() - t) * 1e3

    def _queue(self, job: _Job) -> None:
        with self._cv:
            old = self._pending.get(job.session.id)
            self._pending[job.session.id] = job  # keeps the session's place in line: fair between sessions
            self._cv.notify()
        if old is not None:
            self.counts["error_superseded"] += 1
            old.conn.send(P.error("superseded", f"request {job.request_id} replaced it", old.session.id,
                                  old.request_id))

    def _drop_pending(self, session_id: str) -> None:
        with self._cv:
            self._pending.pop(session_id, None)

    def _work(self) -> None:
        while True:
            with self._cv:
                while not self._pending and not self._closed:
                    self._cv.wait()
                if self._closed:
                    return
                _, job = self._pending.popitem(last=False)
            try:
                reply = self._run(job)
            except Exception as err:  # the model failed: the log gets the traceback, the robot one line
                log.exception("inference failed for session %s request %s", job.session.id, job.request_id)
                self.counts["error_internal"] += 1
                reply = P.error("internal", f"inference failed: {type(err).__name__}", job.session.id,
                                job.request_id)
            try:
                job.conn.send(reply)
            except Exception:  # the connection's loop is gone (server stopped)
                log.debug("could not hand a reply to a closed connection", exc_info=True)

    def _run(self, job: _Job) -> dict:
        t_start = time.perf_counter()
        c = self.config
        with job.session.lock:
            obs = job.session.observe(job.obs, job.step)
            noise = (job.noise.copy() if job.noise is not None
                     else self.engine.noise(job.session.generator, (c.horizon, c.action_dim)))
        batch = {k: v.astype(np.float32)[None] for k, v in obs.items()}
        known, mask = self._inpainting(job)
        traj = self.engine.trajectory(batch, noise[None], known, mask)
        t_done = time.perf_counter()
        actions = traj[0, c.n_obs_steps - 1:].astype(np.float32)
        if not np.isfinite(actions).all():  # never hand a robot NaN or inf
            raise FloatingPointError("the policy produced NaN or inf actions")
        job.session.requests += 1
        self.counts["results"] += 1
        timings = {"decode_ms": job.decode_ms, "queue_ms": (t_start - job.t_recv) * 1e3 - job.decode_ms,
                   "infer_ms": (t_done - t_start) * 1e3, "server_ms": (time.perf_counter() - job.t_recv) * 1e3}
        return P.message("result", job.session.id, job.request_id, actions=P.encode_array(actions),
                         start_step=job.step, timings=timings)

    def _inpainting(self, job: _Job) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The job's prefix on the trajectory's steps: step j of the trajectory is tick job.step − To + 1 + j."""
        if job.prefix is None:
            return None, None
        c = self.config
        start, actions = job.prefix
        first = start - (job.step - c.n_obs_steps + 1)
        if abs(first) > 4 * c.horizon:
            return None, None
        idx = np.arange(len(actions)) + first
        inside = (idx >= 0) & (idx < c.horizon)
        if not inside.any():
            return None, None
        known = np.zeros((1, c.horizon, c.action_dim), np.float32)
        mask = np.zeros((1, c.horizon), bool)
        known[0, idx[inside]] = actions[inside]
        mask[0, idx[inside]] = True
        self.counts["inpainted"] += 1
        return known, mask

    def close(self, timeout: float = 60.0) -> None:
        """Stop the worker and wait for the chunk it is computing: a native runtime (OpenVINO) still
        running in a daemon thread at interpreter exit aborts the process."""
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        if self._worker is not threading.current_thread():
            self._worker.join(timeout)


class InProcessClient(ClientBase):
    """The robot client's interface on a service in this process: no socket, same bytes and checks."""

    def __init__(self, service: PolicyService, session_id: str | None = None, token: str | None = None,
                 resume_token: str | None = None) -> None:
        super().__init__(session_id, token, resume_token)
        self.service = service
        self._conn: Connection | None = None

    def _open(self, timeout: float) -> None:
        self._close()
        self._inbox = queue.Queue()
        self._stash = []
        inbox = self._inbox

        def close(code: int, reason: str) -> None:
            self.connected = False
            inbox.put(None)

        self._conn = self.service.connection(lambda msg: inbox.put((time.monotonic(), P.pack(msg))), close)
        self.connected = True

    def _send_bytes(self, data: bytes) -> None:
        if self._conn is None or not self.connected:
            raise ConnectionError("not connected")
        self.service.handle(data, self._conn)

    def _close(self) -> None:
        if self._conn is not None:
            self.service.disconnect(self._conn, clean=True)
        self._conn = None


class PolicyServer(BackgroundServer):
    """The service on a websocket: binary msgpack messages on any path, ``GET /healthz`` as JSON.

    ``max_connections`` caps open connections (one more is answered ``too_many_connections`` and closed
    with 1013); each connection has at most ``outbound_queue`` replies waiting to be sent, and a client
    that lets them pile up is closed with 1008. ``ssl_context`` serves wss://; ``allow_origins`` lists the
    browser Origins accepted (clients that send no Origin, as robots do, always are). ``sock``: a socket
    already bound (``serve`` binds before loading the model, so a busy port fails at once)."""

    def __init__(self, service: PolicyService, host: str = "127.0.0.1", port: int = 0, *,
                 max_connections: int = 64, outbound_queue: int = 64, ssl_context: ssl.SSLContext | None = None,
                 allow_origins: Iterable[str] = (), sock: socket.socket | None = None) -> None:
        super().__init__()
        self.service, self.host, self.port = service, host, port
        self.max_connections, self.outbound_queue = int(max_connections), int(outbound_queue)
        self.ssl_context, self.allow_origins, self.sock = ssl_context, list(allow_origins), sock
        if sock is not None:
            self.host, self.port = sock.getsockname()[:2]
        service.details_without_token = is_loopback(self.host)
        if not is_loopback(self.host) and service.token is None:
            log.warning("serving on %s without a token: anyone who can reach this port can drive the robot", host)
        self.active = 0
        self._loop_thread = -1

    async def _handler(self, ws) -> None:
        loop = asyncio.get_running_loop()
        if self.active >= self.max_connections:
            self.service.counts["error_too_many_connections"] += 1
            try:
                await asyncio.wait_for(ws.send(P.pack(P.error(
                    "too_many_connections", f"the server holds its maximum of {self.max_connections} connections; "
                                            "try again later"))), 2.0)
            finally:
                await self._close(ws, CLOSE_FULL, "too many connections")
            return
        self.active += 1
        out: asyncio.Queue[bytes] = asyncio.Queue()
        writer = asyncio.create_task(self._writer(ws, out))
        state = {"closing": False}

        def close(code: int, reason: str) -> None:  # on the loop's thread
            if not state["closing"]:
                state["closing"] = True
                writer.cancel()
                loop.create_task(self._close(ws, code, reason))

        def put(data: bytes) -> None:  # on the loop's thread
            if state["closing"]:
                return
            if out.qsize() >= self.outbound_queue:
                self.service.counts["closed_slow_reader"] += 1
                log.warning("closing a connection that does not read its replies (%d waiting)", out.qsize())
                close(CLOSE_POLICY, "outbound queue full: the client does not read its replies")
                return
            out.put_nowait(data)

        def send(msg: dict) -> None:
            data = P.pack(msg)
            if threading.get_ident() == self._loop_thread:
                put(data)
            else:
                loop.call_soon_threadsafe(put, data)

        def close_from_any_thread(code: int, reason: str) -> None:
            if threading.get_ident() == self._loop_thread:
                close(code, reason)
            else:
                loop.call_soon_threadsafe(close, code, reason)

        conn = self.service.connection(send, close_from_any_thread)
        try:
            async for data in ws:
                authorized = conn.authorized
                self.service.handle(data, conn)
                if conn.authorized and not authorized:  # after the hello the full message size is allowed
                    ws.protocol.max_message_size = 2 * self.service.max_bytes
                # let the writer hand the reply to the socket before the next message is taken: the queue
                # then holds only what the client has not read, not what arrived in one burst
                await asyncio.sleep(0)
        except Exception as err:  # a client that vanished mid-message
            log.info("connection ended: %s", err)
        finally:
            self.active -= 1
            writer.cancel()
            self.service.disconnect(conn, clean=ws.close_code == 1000 and not state["closing"])

    @staticmethod
    async def _writer(ws, out: asyncio.Queue) -> None:
        try:
            while True:
                await ws.send(await out.get())
        except Exception:  # the client is gone; the handler closes its session
            pass

    @staticmethod
    async def _close(ws, code: int, reason: str) -> None:
        """Close with ``code``; a peer that does not read the close frame is cut off after 2 s."""
        try:
            await asyncio.wait_for(ws.close(code, reason), 2.0)
        except Exception:  # includes the timeout
            pass
        finally:
            ws.transport.abort()

    def _health(self, connection, request):
        if request.path.split("?")[0] != "/healthz":
            return None
        svc = self.service
        if svc.token is not None:
            auth = request.headers.get("Authorization", "")
            details = auth.startswith("Bearer ") and hmac.compare_digest(auth[7:].strip().encode(), svc.token.encode())
        else:
            details = svc.details_without_token
        return connection.respond(200, json.dumps(svc.health(details)) + "\n")

    async def serve(self, ready: Callable[[int], None] | None = None) -> None:
        from websockets.asyncio.server import serve

        stop = self._serving()
        self._loop_thread = threading.get_ident()
        where = {"sock": self.sock} if self.sock is not None else {"host": self.host, "port": self.port}
        # until its hello succeeds a connection may send frames of PRE_HELLO_BYTES only (larger: close 1009)
        async with serve(self._handler, **where, process_request=self._health, compression=None,
                         max_size=PRE_HELLO_BYTES, ssl=self.ssl_context, origins=[None, *self.allow_origins],
                         write_limit=2**16) as server:
            self.port = server.sockets[0].getsockname()[1]
            log.info("serving %s on %s", self.service.info["policy"], self.url)
            if ready:
                ready(self.port)
            await stop.wait()

    def start_in_thread(self, timeout: float = 10.0, name: str = "policy server") -> str:
        """Serve from a background thread (tests, benchmarks, a simulator); returns the ws:// URL."""
        super().start_in_thread(timeout, name)
        return self.url

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in str(self.host) else self.host
        return f"{'wss' if self.ssl_context else 'ws'}://{host}:{self.port}"
