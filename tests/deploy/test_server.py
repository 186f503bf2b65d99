"""The policy server over real websockets: every bad message gets a named error and the server keeps
serving; hello describes the checkpoint; sessions are issued by the server, belong to their connection and
resume only with their token; health details need the token; TLS; four sessions under load."""

import hashlib
import json
import os
import pickle
import threading
import time
import urllib.request

import numpy as np
import pytest
import torch
from test_policy import make_policy  # tests/ is on sys.path (its conftest.py)

from mamba_policy.deploy import protocol as P
from mamba_policy.deploy.client import PolicyClient
from mamba_policy.deploy.server import InProcessClient, PolicyServer, PolicyService

pytestmark = pytest.mark.timeout(120)


def tiny_policy(horizon=16, n_action_steps=8, steps=2):
    torch.manual_seed(0)
    return make_policy(overrides=[f"horizon={horizon}", f"n_action_steps={n_action_steps}",
                                  f"num_inference_steps={steps}"]).eval()


def observation(steps=2, points=512, seed=0):
    rng = np.random.default_rng(seed)
    return {"point_cloud": rng.normal(size=(steps, points, 3)).astype(np.float32),
            "agent_pos": rng.normal(size=(steps, 9)).astype(np.float32)}


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    ckpt = tiny_policy().save_pretrained(tmp_path_factory.mktemp("ckpt") / "ckpt")
    from mamba_policy.policy import DiffusionPolicy

    service = PolicyService(DiffusionPolicy.from_pretrained(ckpt), checkpoint=ckpt)
    server = PolicyServer(service)
    url = server.start_in_thread()
    yield service, url, ckpt
    server.stop()
    service.close()


def raw(url):
    from websockets.sync.client import connect

    return connect(url, compression=None, max_size=None, proxy=None)


def roundtrip(ws, data):
    ws.send(data)
    return P.unpack(ws.recv(timeout=30), max_objects=65536)


def hello(ws, rid=1, **body):
    """A raw hello; returns the session id the server issued."""
    reply = roundtrip(ws, P.pack(P.message("hello", None, rid, **body)))
    assert reply["type"] == "hello", reply
    return reply["session_id"]


def infer_msg(obs, sid, rid=2, step=0, **extra):
    return P.message("infer", sid, rid, obs={k: P.encode_array(v) for k, v in obs.items()}, step=step, **extra)


class Evil:
    def __reduce__(self):
        return (os.system, ("touch /tmp/pwned-by-pickle",))


def _array(dtype="float32", shape=(2, 9), data=None):
    return {"dtype": dtype, "shape": list(shape), "data": data if data is not None else bytes(4 * int(np.prod(shape)))}


def bad_messages(sid="s"):
    obs = observation()
    good_pc = P.encode_array(obs["point_cloud"])
    nan = obs["agent_pos"].copy()
    nan[1, 3] = np.nan
    env = lambda **b: P.message("infer", sid, 2, step=0, **b)  # noqa: E731
    return [
        ("malformed", b"\xc1\xc1 not msgpack"),
        ("malformed", pickle.dumps(Evil())),
        ("malformed", P.pack([1, 2, 3])),
        ("malformed", P.pack({"proto": "mamba-policy"})[:-3]),
        ("bad_envelope", P.pack({"type": "infer"})),
        ("version_mismatch", P.pack({**env(obs={}), "version": "2.0"})),
        ("unknown_type", P.pack({**env(obs={}), "type": "explode"})),
        ("unknown_type", P.pack({**env(obs={}), "type": "result"})),
        ("bad_dtype", P.pack(env(obs={"point_cloud": good_pc, "agent_pos": P.encode_array(obs["agent_pos"].astype(np.float64))}))),
        ("bad_dtype", P.pack(env(obs={"point_cloud": good_pc, "agent_pos": _array("object", data=pickle.dumps(Evil()))}))),
        ("too_large", P.pack(env(obs={"point_cloud": good_pc, "agent_pos": _array(shape=(2, 10**7), data=b"")}))),
        ("too_large", P.pack(env(obs={"point_cloud": good_pc, "agent_pos": P.encode_array(obs["agent_pos"])}, pad=bytes(9 * 2**20)))),
        ("bad_length", P.pack(env(obs={"point_cloud": good_pc, "agent_pos": _array(data=bytes(10))}))),
        ("not_finite", P.pack(env(obs={"point_cloud": good_pc, "agent_pos": P.encode_array(nan)}))),
        ("bad_shape", P.pack(env(obs={"point_cloud": P.encode_array(obs["point_cloud"][:, :100]), "agent_pos": P.encode_array(obs["agent_pos"])}))),
        ("bad_shape", P.pack(env(obs={k: P.encode_array(v) for k, v in observation(3).items()}))),
        ("bad_shape", P.pack(env(obs={"point_cloud": good_pc, "agent_pos": P.encode_array(obs["agent_pos"][:1])}))),
        ("bad_request", P.pack(env(obs={"point_cloud": good_pc}))),
        ("bad_request", P.pack({**infer_msg(obs, sid), "step": "now"})),
        ("bad_array", P.pack(env(obs={"point_cloud": good_pc, "agent_pos": {"dtype": "float32", "shape": [2, -9], "data": b""}}))),
    ]


@pytest.mark.parametrize("i", range(len(bad_messages())), ids=[c for c, _ in bad_messages()])
def test_a_bad_message_gets_a_named_error_and_the_server_keeps_serving(served, i):
    service, url, _ = served
    with raw(url) as ws:
        sid = hello(ws)
        code, data = bad_messages(sid)[i]
        reply = roundtrip(ws, data)
        assert reply["type"] == "error" and reply["code"] == code, reply
        assert "\n" not in reply["message"] and "Traceback" not in reply["message"]
        ok = roundtrip(ws, P.pack(infer_msg(observation(), sid, rid=3)))
        assert ok["type"] == "result" and ok["request_id"] == 3
        assert P.decode_array(ok["actions"], "a").shape == (15, 4)
    assert not os.path.exists("/tmp/pwned-by-pickle")


def test_requests_before_hello_and_text_frames_are_refused(served):
    _, url, _ = served
    with raw(url) as ws:
        assert roundtrip(ws, P.pack(infer_msg(observation(), "s")))["code"] == "hello_required"
        assert roundtrip(ws, "a text frame")["code"] == "malformed"


def test_hello_describes_the_checkpoint_and_health_answers(served):
    service, url, ckpt = served
    client = PolicyClient(url)
    hello = client.connect()
    assert client.session_id == hello["session_id"] and len(hello["session_id"]) == 16
    assert isinstance(hello["resume_token"], str) and len(hello["resume_token"]) >= 24
    assert hello["warmup_ms"] > 0  # one chunk ran before the server took connections
    digest = hashlib.sha256((ckpt / "model.safetensors").read_bytes() + (ckpt / "config.json").read_bytes())
    assert hello["checkpoint_sha256"] == digest.hexdigest()
    assert (hello["horizon"], hello["n_obs_steps"], hello["n_action_steps"], hello["chunk_length"]) == (16, 2, 8, 15)
    stats = service.policy.normalizer.stats("action")
    np.testing.assert_allclose(hello["action_bounds"]["low"], stats["min"].numpy())
    np.testing.assert_allclose(hello["action_bounds"]["high"], stats["max"].numpy())
    spec = client.spec
    assert spec.shapes == {"point_cloud": (512, 3), "agent_pos": (9,)} and spec.dtype == "float32"
    assert hello["control_hz"] is None and hello["preprocessing"]["num_points"] == 512
    assert len(hello["preprocessing"]["sha256"]) == 16
    health = client.wait_for(client.health())  # loopback, no token: the details are open
    assert health["status"] == "ok" and health["checkpoint_sha256"] == digest.hexdigest()
    client.close()
    with urllib.request.urlopen(url.replace("ws://", "http://") + "/healthz", timeout=10) as r:
        body = json.loads(r.read())
        assert r.status == 200 and body["status"] == "ok" and body["checkpoint_sha256"] == digest.hexdigest()


def test_a_token_is_required_when_set():
    service = PolicyService(tiny_policy(steps=1), token="s3cret")
    try:
        with pytest.raises(Exception, match="unauthorized"):
            InProcessClient(service, token="wrong").connect()
        assert InProcessClient(service, token="s3cret").connect()["type"] == "hello"
    finally:
        service.close()


def test_session_history_and_seeded_noise_reproduce_the_policy():
    policy = tiny_policy()
    service = PolicyService(policy)
    try:
        client = InProcessClient(service)
        client.connect()
        obs = observation()
        client.wait_for(client.reset(seed=7))
        one = client.infer_blocking({k: v[:1] for k, v in obs.items()}, 0)  # first step repeated
        two = client.infer_blocking({k: v[1:] for k, v in obs.items()}, 1)  # history supplies step 0
        g = torch.Generator().manual_seed(7)
        for step, reply, stacked in ((0, one, {k: v[[0, 0]] for k, v in obs.items()}), (1, two, obs)):
            noise = torch.randn((16, 4), generator=g)
            expected = policy.predict_trajectory({k: torch.from_numpy(v)[None] for k, v in stacked.items()},
                                                 noise=noise[None])[0, 1:]
            np.testing.assert_allclose(reply["actions"], expected.numpy(), atol=1e-4)
            assert reply["start_step"] == step
            assert set(reply["timings"]) == {"decode_ms", "queue_ms", "infer_ms", "server_ms"}
    finally:
        service.close()


def test_the_newest_request_of_a_session_wins():
    service = PolicyService(tiny_policy(steps=10))
    try:
        busy, client = InProcessClient(service), InProcessClient(service)
        busy.connect(), client.connect()
        obs = observation()
        busy.infer(obs, 0)  # keeps the worker busy while the next three queue up
        ids = [client.infer(obs, t) for t in range(3)]
        replies = {}
        deadline = time.monotonic() + 60
        while len(replies) < 3 and time.monotonic() < deadline:
            replies.update({r["request_id"]: r for r in client.poll(timeout=1)})
        assert [replies[i]["type"] for i in ids] == ["error", "error", "result"]
        assert {replies[i]["code"] for i in ids[:2]} == {"superseded"}
    finally:
        service.close()


def _rss_mb():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def test_four_sessions_under_sustained_load_without_errors_or_growth(served):
    service, url, _ = served
    seconds = float(os.environ.get("MAMBA_POLICY_LOAD_SECONDS", "4"))
    errors, counts, rss = [], [0] * 4, []

    def session(i):
        client = PolicyClient(url)
        client.connect()
        obs, end, step = observation(seed=i), time.monotonic() + seconds, 0
        try:
            while time.monotonic() < end:
                r = client.infer_blocking(obs, step, timeout=30)
                assert r["actions"].shape == (15, 4) and np.isfinite(r["actions"]).all()
                step, counts[i] = step + 1, counts[i] + 1
                if i == 0 and step == 3:
                    rss.append(_rss_mb())  # after warm-up
        except Exception as err:  # collected and asserted below
            errors.append(repr(err))
        finally:
            client.close()

    threads = [threading.Thread(target=session, args=(i,)) for i in range(4)]
    [t.start() for t in threads]
    [t.join(seconds + 60) for t in threads]
    assert not errors and min(counts) >= 3, (errors, counts)
    rss.append(_rss_mb())
    time.sleep(0.2)
    health = service.health()
    assert health["sessions"] == 0 and health["pending"] == 0
    assert rss[-1] - rss[0] < 50, rss


# ------------------------------------------------------------------ sessions belong to their connection


def _steps(client, obs, n, seed=7):
    client.wait_for(client.reset(seed=seed))
    return [client.infer_blocking({k: v[i:i + 1] for k, v in obs.items()}, i)["actions"] for i in range(n)]


def _reference_steps(url, obs, n):
    """What an undisturbed session of its own computes for these observations."""
    reference = PolicyClient(url)
    reference.connect()
    try:
        return _steps(reference, obs, n)
    finally:
        reference.close()


def test_a_hello_naming_another_connections_session_does_not_touch_it(served):
    service, url, _ = served
    obs = observation(seed=3)
    expected = _reference_steps(url, obs, 2)
    victim = PolicyClient(url)
    victim.connect()
    first = _steps(victim, obs, 1)
    with raw(url) as ws:
        sid = victim.session_id
        for rid, body in enumerate(({}, {"resume_token": "guess"}, {"resume_token": victim.resume_token[:-1] + "x"})):
            reply = roundtrip(ws, P.pack(P.message("hello", sid, rid + 1, **body)))
            assert reply["type"] == "error" and reply["code"] == "bad_resume", reply
        # no session on this connection: the victim's id opens nothing
        assert roundtrip(ws, P.pack(P.message("reset", sid, 50, seed=99)))["code"] == "hello_required"
        assert roundtrip(ws, P.pack(infer_msg(observation(seed=9), sid, rid=51, step=1)))["code"] == "hello_required"
        hello(ws, rid=52)  # a session of its own; closing this connection must not remove the victim's
    second = victim.infer_blocking({k: v[1:2] for k, v in obs.items()}, 1)["actions"]
    np.testing.assert_array_equal(first[0], expected[0])
    np.testing.assert_array_equal(second, expected[1])  # same history, same noise stream: untouched
    victim.close()


def _cut(client):
    """Lose the link without a closing handshake, as a cable pulled out does."""
    import socket

    client._ws.socket.shutdown(socket.SHUT_RDWR)
    deadline = time.monotonic() + 10
    while client.connected and time.monotonic() < deadline:
        time.sleep(0.01)


def test_a_session_resumes_after_a_lost_link_only_with_its_token(served):
    service, url, _ = served
    obs = observation(seed=4)
    expected = _reference_steps(url, obs, 2)
    client = PolicyClient(url)
    client.connect()
    sid, token = client.session_id, client.resume_token
    assert _steps(client, obs, 1)[0].tolist() == expected[0].tolist()
    resumed = service.counts["resumed"]
    _cut(client)
    deadline = time.monotonic() + 10
    while service.sessions.get(sid) is None or service.sessions[sid].owner is not None:
        assert time.monotonic() < deadline, "the server did not notice the lost link"
        time.sleep(0.01)
    assert client.connect()["session_id"] == sid and service.counts["resumed"] == resumed + 1
    again = client.infer_blocking({k: v[1:2] for k, v in obs.items()}, 1)["actions"]
    np.testing.assert_array_equal(again, expected[1])  # the history and noise stream came along
    # a second client with the token takes the session over; the first one loses it
    other = PolicyClient(url, session_id=sid, resume_token=token)
    assert other.connect()["session_id"] == sid
    with pytest.raises(Exception, match="hello_required"):
        client.infer_blocking(obs, 2)
    # a clean close ends the session: its token resumes nothing, the client starts a new one
    other.close()
    deadline = time.monotonic() + 10
    while sid in service.sessions:  # the server's handler ends just after the closing handshake
        assert time.monotonic() < deadline, "a cleanly closed session was kept"
        time.sleep(0.01)
    late = PolicyClient(url, session_id=sid, resume_token=token)
    assert late.connect()["session_id"] != sid
    late.close()
    client.close()


def test_request_ids_must_be_integers_and_increase(served):
    _, url, _ = served
    with raw(url) as ws:
        sid = hello(ws, rid=5)
        for rid in ("7", -1, 2**64 - 1, 1.5, None):
            reply = roundtrip(ws, P.pack(P.message("health", sid, 0) | {"request_id": rid}))
            assert reply["code"] == "bad_envelope", (rid, reply)
        ws.send(P.pack(infer_msg(observation(), sid, rid=5)))  # not above the hello's: a duplicate
        ws.send(P.pack(infer_msg(observation(), sid, rid=3)))  # overtaken
        assert roundtrip(ws, P.pack(P.message("health", sid, 6)))["type"] == "health"  # the first answer
        ok = roundtrip(ws, P.pack(infer_msg(observation(), sid, rid=7)))
        assert ok["type"] == "result" and ok["request_id"] == 7
        ws.send(P.pack(infer_msg(observation(), sid, rid=7)))  # the same request again: ignored
        assert roundtrip(ws, P.pack(P.message("health", sid, 8)))["request_id"] == 8


# ------------------------------------------------------------------ observations and results


def test_observations_far_outside_the_training_range_are_refused(served):
    service, url, _ = served
    lo = service.policy.normalizer.stats("agent_pos")["min"].numpy()
    hi = service.policy.normalizer.stats("agent_pos")["max"].numpy()
    client = PolicyClient(url)
    client.connect()
    obs = observation()
    inside = {**obs, "agent_pos": np.stack([hi + 0.9 * (hi - lo)] * 2).astype(np.float32)}  # within the margin
    assert np.isfinite(client.infer_blocking(inside, 0)["actions"]).all()
    for key, value in (("agent_pos", 3e38), ("agent_pos", -1e6), ("point_cloud", 1e30)):
        bad = {k: v.copy() for k, v in obs.items()}
        bad[key][1, 0, ...] = value if key == "agent_pos" else np.float32(value)
        with pytest.raises(Exception, match="out_of_range") as err:
            client.infer_blocking(bad, 1)
        assert key in str(err.value)
    beyond = {**obs, "agent_pos": np.stack([hi + 1.1 * (hi - lo)] * 2).astype(np.float32)}
    with pytest.raises(Exception, match="out_of_range"):
        client.infer_blocking(beyond, 2)
    client.close()


def test_the_range_check_can_be_turned_off_for_synthetic_robots():
    service = PolicyService(tiny_policy(steps=1), range_margin=None)
    try:
        client = InProcessClient(service)
        assert client.connect()["range_margin"] is None
        obs = observation()
        obs["agent_pos"][:] = 1e3
        assert np.isfinite(client.infer_blocking(obs, 0)["actions"]).all()
    finally:
        service.close()
    with pytest.raises(ValueError, match="range_margin"):
        PolicyService(tiny_policy(steps=1), range_margin=float("inf"), warmup=False)


def test_a_non_finite_result_becomes_an_internal_error():
    service = PolicyService(tiny_policy(steps=1))
    try:
        client = InProcessClient(service)
        client.connect()
        assert np.isfinite(client.infer_blocking(observation(), 0)["actions"]).all()
        with torch.no_grad():  # a broken model: its output overflows
            for p in service.policy.model.parameters():
                p.fill_(3e38)
        with pytest.raises(Exception, match="internal"):
            client.infer_blocking(observation(), 1)
        assert service.counts["results"] == 1
    finally:
        service.close()


# ------------------------------------------------------------------ health, TLS, the command line


def test_health_details_need_the_token(tmp_path):
    service = PolicyService(tiny_policy(steps=1), token="s3cret")
    server = PolicyServer(service)
    url = server.start_in_thread()
    http = url.replace("ws://", "http://") + "/healthz"
    try:
        for headers in ({}, {"Authorization": "Bearer nope"}, {"Authorization": "s3cret"}):
            with urllib.request.urlopen(urllib.request.Request(http, headers=headers), timeout=10) as r:
                assert json.loads(r.read()) == {"status": "ok"}, headers
        with urllib.request.urlopen(urllib.request.Request(http, headers={"Authorization": "Bearer s3cret"}),
                                    timeout=10) as r:
            body = json.loads(r.read())
            assert body["status"] == "ok" and "counts" in body and "sessions" in body
        with raw(url) as ws:
            before = roundtrip(ws, P.pack(P.message("health", None, 1)))
            assert {k: v for k, v in before.items() if k not in ("proto", "version", "type", "session_id",
                                                                 "request_id")} == {"status": "ok"}
            assert roundtrip(ws, P.pack(P.message("hello", None, 2, token="nope")))["code"] == "unauthorized"
            sid = hello(ws, rid=3, token="s3cret")
            assert "counts" in roundtrip(ws, P.pack(P.message("health", sid, 4)))
    finally:
        server.stop()
        service.close()
    # no token and reachable beyond this machine: liveness only
    assert not PolicyServer(service, host="0.0.0.0").service.details_without_token


def _self_signed(tmp_path):
    import shutil
    import subprocess

    if not shutil.which("openssl"):
        pytest.skip("needs the openssl command to make a certificate")
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out",
                    str(cert), "-days", "1", "-subj", "/CN=localhost", "-addext",
                    "subjectAltName=IP:127.0.0.1,DNS:localhost"], check=True, capture_output=True, timeout=60)
    return cert, key


def test_tls_serves_wss_and_the_client_verifies_the_certificate(tmp_path):
    from mamba_policy.deploy.listen import tls_context as _tls

    cert, key = _self_signed(tmp_path)
    service = PolicyService(tiny_policy(steps=1))
    server = PolicyServer(service, ssl_context=_tls(str(cert), str(key)))
    url = server.start_in_thread()
    assert url.startswith("wss://127.0.0.1:")
    try:
        client = PolicyClient(url, ca_file=str(cert))
        client.connect()
        assert client.infer_blocking(observation(), 0)["actions"].shape == (15, 4)
        client.close()
        with pytest.raises(ConnectionError, match="certificate"):  # not signed by a CA it trusts
            PolicyClient(url).connect(timeout=5)
        with pytest.raises(ConnectionError):  # plain websocket on a TLS port
            PolicyClient(url.replace("wss://", "ws://")).connect(timeout=5)
        with pytest.raises(ValueError, match="wss"):
            PolicyClient(url.replace("wss://", "ws://"), ca_file=str(cert))
    finally:
        server.stop()
        service.close()


def test_browser_origins_are_refused_unless_allowed(served):
    from websockets.sync.client import connect

    _, url, _ = served
    with pytest.raises(Exception, match="403"):
        connect(url, origin="http://evil.example", proxy=None, open_timeout=5)
    service = PolicyService(tiny_policy(steps=1))
    server = PolicyServer(service, allow_origins=["https://lab.example"])
    url2 = server.start_in_thread()
    try:
        with connect(url2, origin="https://lab.example", proxy=None, open_timeout=5) as ws:
            hello(ws)
        with pytest.raises(Exception, match="403"):
            connect(url2, origin="http://evil.example", proxy=None, open_timeout=5)
    finally:
        server.stop()
        service.close()


@pytest.mark.slow
def test_serve_on_a_busy_port_says_so_and_exits(served):
    import socket
    import subprocess
    import sys

    _, _, ckpt = served
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        run = subprocess.run([sys.executable, "-m", "mamba_policy.cli", "serve", str(ckpt), "--port", str(port)],
                             capture_output=True, text=True, timeout=120)
    assert run.returncode == 2, (run.returncode, run.stderr[-2000:])
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot listen on 127.0.0.1" in lines[0] and "in use" in lines[0], run.stderr


@pytest.mark.slow
def test_openvino_is_compiled_in_the_warm_up_not_in_the_first_request():
    pytest.importorskip("openvino")
    service = PolicyService(tiny_policy(steps=2), backend="openvino", threads=1)
    try:
        client = InProcessClient(service)
        hello = client.connect()
        times = [client.infer_blocking(observation(), i)["timings"]["infer_ms"] for i in range(4)]
        # without the warm-up the first chunk compiles the model (seconds); now it is like the others
        assert times[0] <= max(3 * float(np.median(times[1:])), 500.0), times
        assert hello["warmup_ms"] > times[0], (hello["warmup_ms"], times)
    finally:
        service.close()
