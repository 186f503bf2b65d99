"""One policy, many robots: the model behind the protocol, over websockets or in-process.

:class:`PolicyService` owns the model, the sampler and the sessions; it validates every message before any
of it reaches the model and runs inference on one worker thread. Each session keeps its own observation
history; while a session's request waits for the worker a newer one replaces it (the old one is answered
``superseded``), so a robot never gets a chunk computed from an observation it has already replaced.
:class:`PolicyServer` puts the service on a websocket (plus ``GET /healthz``); :class:`InProcessClient` calls
it directly with the robot client's interface.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import json
import logging
import queue
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from . import protocol as P
from .background import BackgroundServer
from .client import ClientBase

log = logging.getLogger("mamba_policy.serve")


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


@dataclass
class Session:
    id: str
    n_obs_steps: int
    history: OrderedDict = field(default_factory=OrderedDict)  # tick → {key: (…) array}
    generator: torch.Generator = field(default_factory=torch.Generator)
    requests: int = 0
    last_request_id: int = -1

    def reset(self, seed: int | None) -> None:
        self.history.clear()
        if seed is None:
            self.generator.seed()
        else:
            self.generator.manual_seed(int(seed))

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
    """Where replies of one client go; ``send`` must be callable from any thread."""

    def __init__(self, send: Callable[[dict], None]) -> None:
        self.send = send
        self.session: Session | None = None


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
    def __init__(self, policy, *, backend: str = "torch", precision: str = "fp32", threads: int | None = None,
                 checkpoint: str | Path | None = None, token: str | None = None, control_hz: float | None = None,
                 crop: Any = None, max_bytes: int = P.MAX_MESSAGE_BYTES) -> None:
        from .fast import make_sampler

        self.policy = policy.eval()
        self.sampler = make_sampler(policy, backend, precision, threads)
        c = policy.config
        self.config, self.token, self.max_bytes = c, token, max_bytes
        channels = 6 if c.use_pc_color else 3
        self.spec = P.ObsSpec({"point_cloud": (c.num_points, channels), "agent_pos": (c.state_dim,)},
                              n_obs_steps=c.n_obs_steps, frame="world")
        stats = policy.normalizer.stats("action")
        self.info = {
            "checkpoint_sha256": checkpoint_sha256(checkpoint) if checkpoint else None,
            "task": c.task, "policy": c.name, "obs_spec": self.spec.to_dict(),
            "horizon": c.horizon, "n_obs_steps": c.n_obs_steps, "n_action_steps": c.n_action_steps,
            # a result holds the actions from the newest observation's tick to the end of the horizon
            "chunk_length": c.horizon - c.n_obs_steps + 1,
            "action_dim": c.action_dim,
            "action_bounds": {"low": stats["min"].tolist(), "high": stats["max"].tolist()},
            "control_hz": control_hz, "preprocessing": preprocessing_info(c, crop, checkpoint_camera(checkpoint)),
            "inference": backend, "precision": precision, "sampler": c.sampler, "steps": c.num_inference_steps,
            "spacing": c.timestep_spacing,
            # infer may carry the actions the robot has committed to; they are inpainted into the chunk
            "inpainting": True,
        }
        self.sessions: dict[str, Session] = {}
        self.counts = {"requests": 0, "results": 0, "ignored_old_requests": 0, "inpainted": 0,
                       **{f"error_{code}": 0 for code in P.ERROR_CODES}}
        self._pending: OrderedDict[str, _Job] = OrderedDict()
        self._cv = threading.Condition()
        self._closed = False
        self._t0 = time.monotonic()
        self._worker = threading.Thread(target=self._work, daemon=True, name="policy-worker")
        self._worker.start()

    # ------------------------------------------------------------------ messages

    def handle(self, data: Any, conn: Connection) -> None:
        """One message from a client; every reply (or error) goes through ``conn.send``."""
        t_recv = time.perf_counter()
        sid = rid = None
        try:
            msg = P.unpack(data, self.max_bytes)
            sid, rid = msg["session_id"], msg["request_id"]
            self.counts["requests"] += 1
            kind = msg["type"]
            if kind == "hello":
                return conn.send(self._hello(msg, conn))
            if kind == "health":
                return conn.send(P.message("health", sid, rid, **self.health()))
            if kind not in ("infer", "reset"):
                raise P.ProtocolError("unknown_type", f"a client may not send {kind!r} messages")
            session = conn.session
            if session is None or session.id != sid:
                raise P.ProtocolError("hello_required", "send hello (with this session_id) first")
            if kind == "reset":
                seed = msg.get("seed")
                if seed is not None and (not isinstance(seed, int) or isinstance(seed, bool) or seed < 0):
                    raise P.ProtocolError("bad_request", "seed must be a non-negative integer or nil")
                session.reset(seed)
                self._drop_pending(session.id)
                return conn.send(P.message("reset", sid, rid))
            if isinstance(rid, int) and rid <= session.last_request_id:
                self.counts["ignored_old_requests"] += 1  # a duplicate or overtaken copy: answered once already
                return None
            session.last_request_id = rid if isinstance(rid, int) else session.last_request_id
            self._queue(self._infer_job(msg, conn, session, t_recv))
        except P.ProtocolError as err:
            self.counts[f"error_{err.code}"] += 1
            conn.send(P.error(err.code, err.message, sid, rid))

    def _hello(self, msg: dict, conn: Connection) -> dict:
        token = msg.get("token")
        if self.token is not None and not (isinstance(token, str)
                                           and hmac.compare_digest(token.encode(), self.token.encode())):
            raise P.ProtocolError("unauthorized", "wrong or missing token")
        sid = msg["session_id"]
        if not sid:
            raise P.ProtocolError("bad_envelope", "hello needs a session_id")
        if conn.session is not None and conn.session.id != sid:
            self.close_session(conn.session.id)
        session = self.sessions.get(sid) or Session(sid, self.config.n_obs_steps)
        session.reset(None)
        self.sessions[sid] = conn.session = session
        return P.message("hello", sid, msg["request_id"], **self.info)

    def _infer_job(self, msg: dict, conn: Connection, session: Session, t_recv: float) -> _Job:
        step = msg.get("step")
        if not isinstance(step, int) or isinstance(step, bool):
            raise P.ProtocolError("bad_request", "infer needs an integer step (the newest observation's tick)")
        obs = self.spec.check(msg.get("obs"), self.max_bytes)
        noise = msg.get("noise")
        if noise is not None:
            noise = P.decode_array(noise, "noise", self.max_bytes)
            shape = (self.config.horizon, self.config.action_dim)
            if noise.dtype != np.float32 or noise.shape != shape:
                raise P.ProtocolError("bad_shape", f"noise must be float32 of shape {shape}, got "
                                                   f"{noise.dtype.name} {noise.shape}")
        return _Job(conn, session, msg["request_id"], obs, step, noise, self._check_prefix(msg.get("prefix")),
                    t_recv, (time.perf_counter() - t_recv) * 1e3)

    def _check_prefix(self, prefix: Any) -> tuple[int, np.ndarray] | None:
        """``{"start_step": tick, "actions": (k, Da) float32}`` → (tick, actions), checked; None if absent."""
        if prefix is None:
            return None
        c = self.config
        if not isinstance(prefix, dict) or set(prefix) != {"start_step", "actions"}:
            raise P.ProtocolError("bad_request", "prefix must be a map with exactly start_step and actions")
        start = prefix["start_step"]
        if not isinstance(start, int) or isinstance(start, bool):
            raise P.ProtocolError("bad_request", "prefix start_step must be an integer tick")
        actions = P.decode_array(prefix["actions"], "prefix actions", self.max_bytes)
        if actions.dtype != np.float32 or actions.ndim != 2 or actions.shape[1] != c.action_dim \
                or not 1 <= actions.shape[0] <= c.horizon:
            raise P.ProtocolError("bad_shape", f"prefix actions must be float32 (k, {c.action_dim}) with 1 <= k <= "
                                               f"{c.horizon}, got {actions.dtype.name} {actions.shape}")
        return start, actions  # decode_array refused NaN and inf

    def health(self) -> dict:
        with self._cv:
            pending = len(self._pending)
        return {"status": "ok", "uptime_s": round(time.monotonic() - self._t0, 3), "sessions": len(self.sessions),
                "pending": pending, "counts": {k: v for k, v in self.counts.items() if v},
                "checkpoint_sha256": self.info["checkpoint_sha256"]}

    def close_session(self, session_id: str) -> None:
        self._drop_pending(session_id)
        self.sessions.pop(session_id, None)

    # ------------------------------------------------------------------ the worker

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
            job.conn.send(reply)

    @torch.inference_mode()
    def _run(self, job: _Job) -> dict:
        t_start = time.perf_counter()
        c = self.config
        obs = job.session.observe(job.obs, job.step)
        noise = (torch.from_numpy(job.noise.copy()) if job.noise is not None
                 else torch.randn((c.horizon, c.action_dim), generator=job.session.generator))
        batch = {k: torch.from_numpy(v.astype(np.float32))[None] for k, v in obs.items()}
        known, mask = self._inpainting(job)
        traj = self.sampler.predict_trajectory(batch, noise=noise[None], known=known, mask=mask)
        t_done = time.perf_counter()
        actions = traj[0, c.n_obs_steps - 1:].cpu().numpy().astype(np.float32)
        job.session.requests += 1
        self.counts["results"] += 1
        timings = {"decode_ms": job.decode_ms, "queue_ms": (t_start - job.t_recv) * 1e3 - job.decode_ms,
                   "infer_ms": (t_done - t_start) * 1e3, "server_ms": (time.perf_counter() - job.t_recv) * 1e3}
        return P.message("result", job.session.id, job.request_id, actions=P.encode_array(actions),
                         start_step=job.step, timings=timings)

    def _inpainting(self, job: _Job) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """The job's prefix on the trajectory's steps: step j of the trajectory is tick job.step − To + 1 + j."""
        if job.prefix is None:
            return None, None
        c = self.config
        start, actions = job.prefix
        first = start - (job.step - c.n_obs_steps + 1)
        idx = np.arange(len(actions)) + first
        inside = (idx >= 0) & (idx < c.horizon)
        if not inside.any():
            return None, None
        known = torch.zeros((1, c.horizon, c.action_dim))
        mask = torch.zeros((1, c.horizon), dtype=torch.bool)
        known[0, idx[inside]] = torch.from_numpy(actions[inside])
        mask[0, idx[inside]] = True
        self.counts["inpainted"] += 1
        return known, mask

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()


class InProcessClient(ClientBase):
    """The robot client's interface on a service in this process: no socket, same bytes and checks."""

    def __init__(self, service: PolicyService, session_id: str | None = None, token: str | None = None) -> None:
        super().__init__(session_id, token)
        self.service = service
        self._conn: Connection | None = None

    def _open(self, timeout: float) -> None:
        self._inbox = queue.Queue()
        inbox = self._inbox
        self._conn = Connection(lambda msg: inbox.put((time.monotonic(), P.pack(msg))))
        self.connected = True

    def _send_bytes(self, data: bytes) -> None:
        if self._conn is None:
            raise ConnectionError("not connected")
        self.service.handle(data, self._conn)

    def _close(self) -> None:
        if self._conn is not None and self._conn.session is not None:
            self.service.close_session(self._conn.session.id)
        self._conn = None


class PolicyServer(BackgroundServer):
    """The service on a websocket: binary msgpack messages on any path, ``GET /healthz`` as JSON."""

    def __init__(self, service: PolicyService, host: str = "127.0.0.1", port: int = 0) -> None:
        super().__init__()
        self.service, self.host, self.port = service, host, port
        if host not in ("127.0.0.1", "localhost", "::1") and service.token is None:
            log.warning("serving on %s without a token: anyone who can reach this port can drive the robot", host)
        self._loop_thread = -1

    async def _handler(self, ws) -> None:
        loop = asyncio.get_running_loop()

        def send(msg: dict) -> None:
            data = P.pack(msg)
            if threading.get_ident() == self._loop_thread:
                loop.create_task(self._safe_send(ws, data))
            else:
                asyncio.run_coroutine_threadsafe(self._safe_send(ws, data), loop)

        conn = Connection(send)
        try:
            async for data in ws:
                self.service.handle(data, conn)
        except Exception as err:  # a client that vanished mid-message
            log.info("connection ended: %s", err)
        finally:
            if conn.session is not None:
                self.service.close_session(conn.session.id)

    @staticmethod
    async def _safe_send(ws, data: bytes) -> None:
        try:
            await ws.send(data)
        except Exception:  # the client is gone; its session is closed by the handler
            pass

    def _health(self, connection, request):
        if request.path.split("?")[0] == "/healthz":
            return connection.respond(200, json.dumps(self.service.health()) + "\n")
        return None

    async def serve(self, ready: Callable[[int], None] | None = None) -> None:
        from websockets.asyncio.server import serve

        stop = self._serving()
        self._loop_thread = threading.get_ident()
        async with serve(self._handler, self.host, self.port, process_request=self._health, compression=None,
                         max_size=2 * self.service.max_bytes) as server:
            self.port = server.sockets[0].getsockname()[1]
            log.info("serving %s on ws://%s:%d", self.service.info["policy"], self.host, self.port)
            if ready:
                ready(self.port)
            await stop.wait()

    def start_in_thread(self, timeout: float = 10.0, name: str = "policy server") -> str:
        """Serve from a background thread (tests, benchmarks, a simulator); returns the ws:// URL."""
        super().start_in_thread(timeout, name)
        return self.url

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"
