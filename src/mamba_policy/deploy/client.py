"""The robot's side of the protocol: requests that do not block, replies collected when the caller polls.

A control loop cannot wait on the network, so :meth:`ClientBase.infer` only sends and returns the request
id; replies arrive on a reader thread and are handed over by :meth:`ClientBase.poll`. The same interface is
served by :class:`PolicyClient` (websockets) and by ``server.InProcessClient`` (no transport, for a robot
whose computer runs the model itself). The server issues the session id and a resume token in its hello;
a reconnect presents both, so the session (its history and noise) carries over, and falls back to a new
session when the server no longer knows it. Needs numpy, msgpack and websockets; never torch.
"""

from __future__ import annotations

import logging
import queue
import ssl
import threading
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from . import protocol as P

log = logging.getLogger("mamba_policy.client")

# a hello carries the camera config and bounds: more objects than a request, still bounded
REPLY_MAX_OBJECTS, REPLY_MAX_DEPTH = 65536, 32


class ServerError(RuntimeError):
    """The server answered with an ``error`` message."""

    def __init__(self, reply: Mapping[str, Any]) -> None:
        super().__init__(f"{reply.get('code')}: {reply.get('message')}")
        self.code = reply.get("code")


class ClientBase:
    """Request bookkeeping shared by every transport; subclasses move bytes (``_open``, ``_send_bytes``,
    ``_close``) and put received bytes into ``self._inbox``."""

    def __init__(self, session_id: str | None = None, token: str | None = None,
                 resume_token: str | None = None) -> None:
        # both come from the server's hello; given here, they resume a session of an earlier client
        self.session_id, self.resume_token = session_id, resume_token
        self.token = token
        self.hello: dict | None = None
        self.bad_replies = 0  # replies that did not decode (e.g. truncated on the way)
        self._next_id = 0
        self._inbox: queue.Queue[tuple[float, bytes] | None] = queue.Queue()
        self._stash: list[dict] = []
        self._sent_at: dict[int, float] = {}  # request id → when sent, for the reply's round trip
        self._lock = threading.Lock()

    # -- transport hooks
    connected = False

    def _open(self, timeout: float) -> None:
        raise NotImplementedError

    def _send_bytes(self, data: bytes) -> None:
        raise NotImplementedError

    def _close(self) -> None:
        pass

    # -- requests
    def _send(self, type: str, **body: Any) -> int:
        with self._lock:
            self._next_id += 1
            rid = self._next_id
            if len(self._sent_at) > 256:  # never answered (dropped on the way): forget the oldest
                for old in sorted(self._sent_at)[:128]:
                    del self._sent_at[old]
            self._sent_at[rid] = time.monotonic()
        self._send_bytes(P.pack(P.message(type, self.session_id, rid, **body)))
        return rid

    def connect(self, timeout: float = 10.0) -> dict:
        """Open the transport and exchange hellos; returns the server's hello (the policy's spec).
        Resumes this client's session when it has one and the server still knows it."""
        deadline = time.monotonic() + timeout
        self._open(timeout)
        resume = self.session_id is not None and self.resume_token is not None
        reply = self._hello(resume, deadline)
        if reply["type"] == "error" and reply.get("code") == "bad_resume":
            log.warning("the server does not know session %s any more; starting a new one", self.session_id)
            reply = self._hello(False, deadline)
        if reply["type"] == "error":
            self.close()
            raise ServerError(reply)
        if not isinstance(reply.get("session_id"), str):
            self.close()
            raise ConnectionError("the server's hello carries no session_id")
        self.session_id, self.resume_token = reply["session_id"], reply.get("resume_token")
        self.hello = reply
        return reply

    def _hello(self, resume: bool, deadline: float) -> dict:
        if not resume:
            self.session_id = self.resume_token = None
        body = {"token": self.token}
        if resume:
            body["resume_token"] = self.resume_token
        try:
            rid = self._send("hello", **body)
        except ConnectionError:  # closed at once: a refusal (too_many_connections) may be waiting
            rid = None
        while (left := deadline - time.monotonic()) > 0:
            try:
                replies = self.poll(timeout=left)
            except ConnectionError:
                raise ConnectionError("the policy server closed the connection during the hello") from None
            for i, reply in enumerate(replies):
                # the server refusing the connection itself answers no request
                if (rid is not None and reply.get("request_id") == rid) or (
                        reply["type"] == "error" and reply.get("code") == "too_many_connections"):
                    self._stash = replies[i + 1:] + self._stash
                    return reply
        self.close()
        raise TimeoutError("no hello from the policy server within the timeout")

    @property
    def spec(self) -> P.ObsSpec:
        if self.hello is None:
            raise RuntimeError("connect() first")
        return P.ObsSpec.from_dict(self.hello["obs_spec"])

    def infer(self, obs: Mapping[str, np.ndarray], step: int, noise: np.ndarray | None = None,
              prefix: tuple[int, np.ndarray] | None = None) -> int:
        """Send observations (key → (k, ...) arrays, newest last; the newest is control tick ``step``).
        ``prefix`` (first tick, (k, Da) actions): actions the robot executes regardless of this reply,
        for a server that inpaints them (its hello says ``inpainting``)."""
        body: dict[str, Any] = {"obs": {k: P.encode_array(v, "float32") for k, v in obs.items()}, "step": int(step)}
        if noise is not None:
            body["noise"] = P.encode_array(noise, "float32")
        if prefix is not None:
            body["prefix"] = {"start_step": int(prefix[0]), "actions": P.encode_array(prefix[1], "float32")}
        return self._send("infer", **body)

    def reset(self, seed: int | None = None) -> int:
        """Forget this session's observation history; ``seed`` fixes the noise of the chunks that follow."""
        return self._send("reset", seed=seed)

    def health(self) -> int:
        return self._send("health")

    def poll(self, timeout: float = 0.0) -> list[dict]:
        """Every reply received so far (waiting up to ``timeout`` for the first); results carry
        ``actions`` as an ndarray, and each reply to a request of ours ``rtt_s``: its round trip from
        sending to the moment it arrived (not to this poll). Raises ConnectionError once the connection
        is gone and drained."""
        out, self._stash = self._stash, []
        deadline = time.monotonic() + timeout
        while True:
            try:
                wait = max(0.0, deadline - time.monotonic())
                data = self._inbox.get(timeout=wait) if not out and wait > 0 else self._inbox.get_nowait()
            except queue.Empty:
                break
            if data is None:  # the reader saw the connection close
                self._inbox.put(None)
                if out:
                    break
                raise ConnectionError("the policy server connection is closed")
            received_at, data = data
            try:
                reply = P.unpack(data, max_objects=REPLY_MAX_OBJECTS, max_depth=REPLY_MAX_DEPTH)
                if reply["type"] == "result":
                    reply["actions"] = P.decode_array(reply["actions"], "actions")
                sent_at = self._sent_at.pop(reply.get("request_id"), None)
                reply["rtt_s"] = None if sent_at is None else received_at - sent_at
            except (P.ProtocolError, KeyError, TypeError) as err:
                self.bad_replies += 1
                log.warning("dropped a reply that did not decode: %s", err)
                continue
            out.append(reply)
        return out

    def wait_for(self, request_id: int, timeout: float = 10.0) -> dict:
        """Block until the reply to ``request_id`` arrives; other replies stay for the next poll."""
        deadline = time.monotonic() + timeout
        kept: list[dict] = []
        try:
            while (left := deadline - time.monotonic()) > 0:
                for reply in self.poll(timeout=left):
                    if reply.get("request_id") == request_id:
                        return reply
                    kept.append(reply)
            raise TimeoutError(f"no reply to request {request_id} within {timeout:.1f} s")
        finally:
            self._stash = kept + self._stash

    def infer_blocking(self, obs: Mapping[str, np.ndarray], step: int, noise: np.ndarray | None = None,
                       timeout: float = 10.0, prefix: tuple[int, np.ndarray] | None = None) -> dict:
        reply = self.wait_for(self.infer(obs, step, noise, prefix), timeout)
        if reply["type"] == "error":
            raise ServerError(reply)
        return reply

    def close(self) -> None:
        self._close()
        self.connected = False


class PolicyClient(ClientBase):
    """A websocket connection to ``mamba-policy serve`` (``ws://host:port``, or ``wss://`` for a server
    with ``--tls-cert``: the certificate is verified against ``ca_file`` (a self-signed one: the cert
    itself) or the system's CAs, host name included; or pass a ready ``ssl_context``)."""

    def __init__(self, url: str, session_id: str | None = None, token: str | None = None,
                 max_bytes: int = 2 * P.MAX_MESSAGE_BYTES, ca_file: str | None = None,
                 ssl_context: ssl.SSLContext | None = None, resume_token: str | None = None) -> None:
        super().__init__(session_id, token, resume_token)
        self.url, self.max_bytes = url, max_bytes
        secure = url.startswith("wss://")
        if (ca_file or ssl_context) and not secure:
            raise ValueError(f"ca_file / ssl_context need a wss:// URL, got {url!r}")
        self.ssl_context = (ssl_context or ssl.create_default_context(cafile=ca_file)) if secure else None
        self._ws = None

    def _open(self, timeout: float) -> None:
        import inspect

        from websockets.sync.client import connect

        # never through an HTTP proxy (websockets ≥ 15 would use one from the environment); websockets ≥ 16
        # warns unless a connection kept outside a `with` block says so (legacy=True)
        params = inspect.signature(connect).parameters
        direct = {k: v for k, v in (("proxy", None), ("legacy", True)) if k in params}
        self._close()
        self._inbox = queue.Queue()
        self._stash = []
        try:
            if self.ssl_context is not None:
                direct["ssl"] = self.ssl_context
            self._ws = connect(self.url, open_timeout=timeout, compression=None, max_size=self.max_bytes,
                               **direct)
        except (OSError, TimeoutError) as err:
            raise ConnectionError(f"cannot reach the policy server at {self.url}: {err}") from None
        except Exception as err:  # websockets' handshake errors
            raise ConnectionError(f"cannot open a websocket to {self.url}: {err}") from None
        self.connected = True
        threading.Thread(target=self._reader, args=(self._ws, self._inbox), daemon=True,
                         name="policy-client-reader").start()

    def _reader(self, ws, inbox: queue.Queue) -> None:
        try:
            for data in ws:
                inbox.put((time.monotonic(), data))
        except Exception as err:  # any close, clean or not, ends the connection for the runner
            log.info("policy server connection ended: %s", err)
        finally:
            self.connected = self.connected and ws is not self._ws
            inbox.put(None)

    def _send_bytes(self, data: bytes) -> None:
        if self._ws is None or not self.connected:
            raise ConnectionError("not connected to the policy server")
        try:
            self._ws.send(data)
        except Exception as err:
            self.connected = False
            raise ConnectionError(f"sending to the policy server failed: {err}") from None

    def _close(self) -> None:
        ws, self._ws = self._ws, None
        if ws is not None:
            try:
                ws.close()
            except Exception:  # closing a connection that is already gone
                pass
