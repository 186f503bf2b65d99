"""Hostile clients against the real PolicyServer on loopback, written from docs/robot.md with raw bytes.

Each attack class is bounded in count and time. After each one (and during the load-shaped ones) a
well-behaved client on its own connection must still be served within its usual latency: the median of
its round trips is compared with a baseline measured in the same test, with a generous factor because
this machine is shared.
"""

import base64
import math
import multiprocessing
import os
import socket
import statistics
import struct
import threading
import time

import msgpack
import numpy as np
import pytest
from test_server import observation, tiny_policy

from mamba_policy.deploy import protocol as P
from mamba_policy.deploy.client import PolicyClient, ServerError
from mamba_policy.deploy.server import PRE_HELLO_BYTES, PRE_HELLO_MESSAGES, PolicyServer, PolicyService

pytestmark = pytest.mark.timeout(120)

MAX_CONNECTIONS = 10
FACTOR, SLACK_S = 4.0, 0.25  # served "within its usual latency": ≤ max(4 × baseline, baseline + 0.25 s)


class RawWS:
    """A websocket client in a few lines over a plain socket: nothing reads unless asked to."""

    def __init__(self, port: int, rcvbuf: int | None = None, origin: str | None = None) -> None:
        self.sock = socket.socket()
        if rcvbuf:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.settimeout(10)
        self.sock.connect(("127.0.0.1", port))
        key = base64.b64encode(os.urandom(16)).decode()
        extra = f"Origin: {origin}\r\n" if origin else ""
        self.sock.sendall(f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                          f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n{extra}\r\n".encode())
        buf = b""
        while b"\r\n\r\n" not in buf:
            chunk = self.sock.recv(4096)
            assert chunk, "the server closed during the handshake"
            buf += chunk
        head, self.buf = buf.split(b"\r\n\r\n", 1)
        self.status = int(head.split()[1])

    @staticmethod
    def frame(payload: bytes, opcode: int = 2) -> bytes:
        n, mask = len(payload), b"\x11\x22\x33\x44"
        head = bytes([0x80 | opcode])
        head += bytes([0x80 | n]) if n < 126 else (b"\xfe" + struct.pack(">H", n) if n < 2**16
                                                   else b"\xff" + struct.pack(">Q", n))
        key = np.resize(np.frombuffer(mask, np.uint8), n)
        return head + mask + (np.frombuffer(payload, np.uint8) ^ key).tobytes()

    def send(self, payload: bytes | str) -> None:
        text = isinstance(payload, str)
        self.sock.sendall(self.frame(payload.encode() if text else payload, 1 if text else 2))

    def _read(self, n: int) -> bytes:
        while len(self.buf) < n:
            chunk = self.sock.recv(1 << 16)
            if not chunk:
                raise EOFError("connection closed")
            self.buf += chunk
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def recv(self):
        """The next message as a dict, or ("close", code) for a close frame."""
        b0, b1 = self._read(2)
        n = b1 & 0x7F
        if n == 126:
            n = struct.unpack(">H", self._read(2))[0]
        elif n == 127:
            n = struct.unpack(">Q", self._read(8))[0]
        payload = self._read(n)
        if b0 & 0x0F == 8:
            return ("close", struct.unpack(">H", payload[:2])[0] if len(payload) >= 2 else None)
        return P.unpack(payload, max_objects=65536)

    def until_close(self, limit: int = 100_000) -> tuple[list, int | None]:
        """Every message up to the close frame, and its code (None if the link just ended)."""
        got = []
        try:
            for _ in range(limit):
                m = self.recv()
                if isinstance(m, tuple):
                    return got, m[1]
                got.append(m)
        except (EOFError, ConnectionError, TimeoutError, OSError):
            pass
        return got, None

    def roundtrip(self, payload):
        self.send(payload)
        return self.recv()

    def hello(self, rid: int = 1) -> str:
        reply = self.roundtrip(P.pack(P.message("hello", None, rid)))
        assert reply["type"] == "hello", reply
        return reply["session_id"]

    def close(self) -> None:
        self.sock.close()


def _server(**service_kw):
    service = PolicyService(tiny_policy(steps=1), **service_kw)
    server = PolicyServer(service, max_connections=MAX_CONNECTIONS, outbound_queue=32)
    server.start_in_thread()
    return service, server


@pytest.fixture(scope="module")
def target():
    service, server = _server()
    good = PolicyClient(server.url)
    good.connect()
    yield service, server, good
    good.close()
    server.stop()
    service.close()


class Good:
    """The well-behaved robot: its median round trip, now."""

    step = 0

    @classmethod
    def median_rtt(cls, client, n: int = 5) -> float:
        rtts = []
        for _ in range(n):
            cls.step += 1
            reply = client.infer_blocking(observation(seed=cls.step % 3), cls.step, timeout=30)
            assert np.isfinite(reply["actions"]).all()
            rtts.append(reply["rtt_s"])
        return statistics.median(rtts)

    @classmethod
    def check(cls, client, baseline: float, n: int = 5) -> float:
        now = cls.median_rtt(client, n)
        assert now <= max(FACTOR * baseline, baseline + SLACK_S), (now, baseline)
        return now


def _under_attack_from_processes(good, attack, seconds: float, n: int = 2) -> tuple[list[float], list]:
    """Run ``attack(stop_event) -> list`` in ``n`` processes of its own while the good client measures;
    returns the round trips and what the attackers collected. A remote attacker shares neither the
    server's interpreter lock nor its CPU: on this 2-core machine one attacking process at full speed
    leaves the server a core, as a second machine would leave it both."""
    ctx = multiprocessing.get_context("fork")
    stop, results = ctx.Event(), ctx.Queue()
    procs = [ctx.Process(target=lambda: results.put(attack(stop)), daemon=True) for _ in range(n)]
    [p.start() for p in procs]
    rtts, end = [], time.monotonic() + seconds
    try:
        while time.monotonic() < end:
            rtts.append(Good.median_rtt(good, 1))
    finally:
        stop.set()
        got = [results.get(timeout=20) for _ in procs]
        [p.join(10) for p in procs]
    assert not any(p.is_alive() for p in procs)
    return rtts, [x for part in got for x in part]


# ------------------------------------------------------------------ malformed messages


_rids = iter(range(100, 10**9))


def _env(sid, rid=None, **body):
    """An infer envelope with a request id above every earlier one (a lower one is dropped as a duplicate)."""
    return P.message("infer", sid, next(_rids), step=0, **body)


def _nested(depth):
    x = None
    for _ in range(depth):
        x = {"a": x}
    return x


def malformed(sid):
    """(expected code, bytes or text) for every class of malformed message, after a hello."""
    obs = observation()
    pc = P.encode_array(obs["point_cloud"])
    arr = lambda shape, dtype="float32", data=b"": {"dtype": dtype, "shape": shape, "data": data}  # noqa: E731
    infer = lambda ap: P.pack(_env(sid, obs={"point_cloud": pc, "agent_pos": ap}))  # noqa: E731
    env = P.pack(P.message("health", sid, 0))[1:]  # the envelope's pairs, to splice a bad one in front
    cases = [
        ("too_complex", P.pack({**_env(sid), "x": _nested(40)})),
        ("too_complex", b"\x91" * 5000 + b"\xc0"),
        ("too_complex", b"\xdd\xff\xff\xff\xff"),  # an array header claiming 4 G items
        ("too_complex", P.pack({**_env(sid), "x": list(range(5000))})),
        ("malformed", bytes([0x80 | 6]) + env + msgpack.packb(1) + msgpack.packb(2)),  # an integer key
        ("malformed", bytes([0x80 | 6]) + env + msgpack.packb(b"proto", use_bin_type=True) + msgpack.packb(1)),
        ("malformed", P.pack({**_env(sid), "obs": {"point_cloud": pc}})[:-7]),  # truncated
        ("malformed", P.pack(_env(sid)) + b"\x00"),  # bytes after the message
        ("malformed", b"\x81\xa2\xff\xfe\x01"),  # a key that is not UTF-8
        ("malformed", "{\"type\": \"hello\"}"),  # a text frame
        ("malformed", b""),
        ("too_large", infer(arr([0, 2**63]))),
        ("too_large", infer(arr([2**40, 2**40, 2**40]))),
        ("too_large", infer(arr([0, 2**31, 2**31, 2**31, 2**31, 2**31]))),
        ("bad_array", infer(arr([2, -9]))),
        ("bad_array", infer(arr([2, 9] * 4))),
    ]
    # every extension type, the timestamp (-1) in its three sizes included, where a value belongs
    ext = [msgpack.packb(msgpack.ExtType(code, b"x")) for code in range(128)]
    ext += [bytes([0xD4, (code + 256) % 256, 0x78]) for code in range(-128, 0)]
    ext += [msgpack.packb(msgpack.Timestamp(s, ns)) for s, ns in ((1, 0), (1, 5), (2**40, 5))]
    for e in ext:
        cases.append(("malformed", bytes([0x80 | 6]) + env + msgpack.packb("when") + e))
    return cases


def test_every_malformed_class_is_answered_and_the_connection_stays_usable(target):
    service, server, good = target
    baseline = Good.median_rtt(good)
    ws = RawWS(server.port)
    sid = ws.hello()
    t0 = time.monotonic()
    cases = malformed(sid)
    timestamp_codes = []
    for i, (code, data) in enumerate(cases):
        if isinstance(data, bytes) and data[:1] and data[0] & 0xF0 == 0x80 and b"\xa4when" in data:
            timestamp_codes.append(i)
        reply = ws.roundtrip(data)
        assert isinstance(reply, dict) and reply["type"] == "error", (i, code, reply)
        assert reply["code"] == code, (i, code, reply)
        assert "\n" not in reply["message"] and len(reply["message"]) <= 300
    assert len(timestamp_codes) == 259
    assert "type -1" in ws.roundtrip(cases[-1][1])["message"]  # refused by the scan: no Timestamp was built
    ok = ws.roundtrip(P.pack(P.message("infer", sid, 10**6, obs={k: P.encode_array(v) for k, v in
                                                              observation().items()}, step=0)))
    assert ok["type"] == "result" and np.isfinite(P.decode_array(ok["actions"], "a")).all()
    ws.close()
    assert time.monotonic() - t0 < 20
    Good.check(good, baseline)


def test_extreme_finite_observations_are_out_of_range_never_nan(target):
    service, server, good = target
    baseline = Good.median_rtt(good)
    ws = RawWS(server.port)
    sid = ws.hello()
    for value in (3.4e38, -3.4e38, 1e20, 1e6, -1e6):
        for key in ("agent_pos", "point_cloud"):
            obs = observation()
            obs[key][-1, ...] = value
            reply = ws.roundtrip(P.pack(_env(sid, obs={k: P.encode_array(v) for k, v in obs.items()})))
            assert reply["type"] == "error" and reply["code"] == "out_of_range", (key, value, reply)
            assert key in reply["message"]
    ws.close()
    Good.check(good, baseline)


# ------------------------------------------------------------------ sessions


def test_a_hijack_attempt_leaves_the_victim_alone(target):
    service, server, good = target
    baseline = Good.median_rtt(good)
    owner = service.sessions[good.session_id].owner
    for _ in range(20):
        ws = RawWS(server.port)
        for rid, body in enumerate(({}, {"resume_token": ""}, {"resume_token": "A" * 32}), start=1):
            reply = ws.roundtrip(P.pack(P.message("hello", good.session_id, rid, **body)))
            assert reply["code"] == "bad_resume", reply
        assert ws.roundtrip(P.pack(P.message("reset", good.session_id, 9, seed=1)))["code"] == "hello_required"
        ws.close()
    assert service.sessions[good.session_id].owner is owner
    Good.check(good, baseline)


# ------------------------------------------------------------------ resources


def test_a_client_that_never_reads_is_closed_and_memory_stays_bounded():
    import psutil

    service, server = _server(rate_limit=math.inf)
    good = PolicyClient(server.url)
    try:
        good.connect()
        baseline = Good.median_rtt(good)
        proc = psutil.Process()
        rss0 = proc.memory_info().rss
        ws = RawWS(server.port, rcvbuf=4096)
        ws.hello()
        reply_bytes = len(P.pack(P.message("hello", "x" * 16, 1, resume_token="x" * 32, **service.info)))
        sent, deadline, peak = 0, time.monotonic() + 15, 0
        try:  # each hello is answered with the whole hello; nothing is read
            while time.monotonic() < deadline and sent < 40_000 and not service.counts["closed_slow_reader"]:
                ws.sock.sendall(RawWS.frame(P.pack(P.message("hello", None, 2 + sent))))
                sent += 1
                if sent % 500 == 0:
                    peak = max(peak, proc.memory_info().rss - rss0)
        except OSError:  # the server cut the connection off
            pass
        deadline = time.monotonic() + 10
        while not service.counts["closed_slow_reader"] and time.monotonic() < deadline:
            time.sleep(0.05)
        peak = max(peak, proc.memory_info().rss - rss0)
        assert service.counts["closed_slow_reader"] == 1, (service.counts, sent)
        # the replies it asked for (sent × reply_bytes, ~14 MB here before the kernel's buffers filled) never
        # pile up in the server: at most outbound_queue of them wait in this process
        assert peak < 16 * 2**20, (peak / 2**20, sent, reply_bytes)
        # what the socket still holds ends with the close code (the data before it is bounded)
        ws.sock.settimeout(5)
        replies, code = ws.until_close()
        assert code in (1008, None) and len(replies) < sent, (code, len(replies), sent)
        ws.close()
        Good.check(good, baseline)
    finally:
        good.close()
        server.stop()
        service.close()


def test_large_complex_messages_before_hello_do_not_delay_others(target):
    service, server, good = target
    baseline = Good.median_rtt(good)
    # the largest a stranger may send, as costly to take apart as it is allowed to be
    body = msgpack.packb([[b"x" * 200] * 15] * 15) + b"\x00"
    big = RawWS.frame(body[:PRE_HELLO_BYTES - 16])

    def attack(stop):
        bursts = []
        while not stop.is_set():
            try:
                ws = RawWS(server.port)
                for _ in range(PRE_HELLO_MESSAGES + 2):
                    ws.sock.sendall(big)
                got, code = ws.until_close(limit=100)
                bursts.append((len(got), code))
                ws.close()
            except OSError:
                pass
            time.sleep(0.01)  # ~1 MB a connection, ~60 MB/s: a flood, but one this test's CPU can afford
        return bursts

    rtts, bursts = _under_attack_from_processes(good, attack, 3.0, n=1)
    assert len(bursts) >= 4 and all(code == 1008 for _, code in bursts), bursts[:5]
    assert all(n <= PRE_HELLO_MESSAGES + 2 for n, _ in bursts)
    assert statistics.median(rtts) <= max(FACTOR * baseline, baseline + SLACK_S), (rtts, baseline)
    # one frame over the cap before a hello closes the connection at once with 1009
    ws = RawWS(server.port)
    ws.sock.sendall(RawWS.frame(b"\x00" * (PRE_HELLO_BYTES + 1)))
    assert ws.until_close()[1] == 1009
    ws.close()
    Good.check(good, baseline)


def test_a_flood_is_rate_limited_then_closed(target):
    service, server, good = target
    baseline = Good.median_rtt(good)
    ws = RawWS(server.port)
    sid = ws.hello()
    flood = b"".join(RawWS.frame(P.pack(P.message("health", sid, rid))) for rid in range(2, 2 + 3 * service.burst))
    ws.sock.sendall(flood)
    replies, code = ws.until_close()
    kinds = [r.get("code", r["type"]) for r in replies]
    assert kinds.count("health") >= service.burst // 2 and kinds.count("rate_limited") >= service.burst // 2, \
        {k: kinds.count(k) for k in set(kinds)}
    assert code == 1008
    ws.close()
    Good.check(good, baseline)


def test_the_connection_cap_refuses_with_a_named_code(target):
    service, server, good = target
    baseline = Good.median_rtt(good)
    held = []
    try:
        while server.active < MAX_CONNECTIONS:
            held.append(RawWS(server.port))
            held[-1].hello()
        extra = RawWS(server.port)
        reply = extra.recv()
        assert reply["type"] == "error" and reply["code"] == "too_many_connections"
        assert extra.until_close()[1] == 1013
        extra.close()
        with pytest.raises(ServerError, match="too_many_connections"):
            PolicyClient(server.url).connect(timeout=5)
        Good.check(good, baseline)  # the connections already open are served
    finally:
        for ws in held:
            ws.close()
    deadline = time.monotonic() + 10
    while server.active >= MAX_CONNECTIONS and time.monotonic() < deadline:
        time.sleep(0.02)
    late = PolicyClient(server.url)
    late.connect(timeout=5)
    late.close()


def test_a_browser_origin_is_refused_before_the_websocket_opens(target):
    service, server, good = target
    baseline = Good.median_rtt(good)
    for _ in range(20):
        ws = RawWS(server.port, origin="http://evil.example")
        assert ws.status == 403
        ws.close()
    Good.check(good, baseline)
