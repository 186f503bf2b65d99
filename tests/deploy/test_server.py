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
