"""Inpainting the committed prefix: the sampler fixes the masked steps and changes the rest; the server
takes a checked prefix on the trajectory's ticks; the runner sends what it has executed and queued."""

import numpy as np
import pytest
import torch
from test_runner import FakeRobot, limits
from test_server import hello, infer_msg, observation, raw, roundtrip, tiny_policy

from mamba_policy.deploy import protocol as P
from mamba_policy.deploy.fast import make_sampler
from mamba_policy.deploy.runner import Runner, RunnerConfig
from mamba_policy.deploy.server import InProcessClient, PolicyServer, PolicyService

pytestmark = pytest.mark.timeout(120)


def _batch(seed=0):
    return {k: torch.from_numpy(v)[None] for k, v in observation(seed=seed).items()}


@pytest.mark.parametrize("spacing", ["leading", "trailing"])
def test_the_sampler_keeps_the_known_steps_and_denoises_the_rest_around_them(spacing):
    policy = tiny_policy(steps=4)
    policy.set_sampling(steps=4, spacing=spacing)
    sampler = make_sampler(policy)
    obs, noise = _batch(), torch.randn(1, 16, 4, generator=torch.Generator().manual_seed(1))
    plain = sampler.predict_trajectory(obs, noise=noise)
    known = torch.full((1, 16, 4), 0.5)
    mask = torch.zeros(1, 16, dtype=torch.bool)
    mask[0, 1:5] = True
    painted = sampler.predict_trajectory(obs, noise=noise, known=known, mask=mask)
    torch.testing.assert_close(painted[0, 1:5], known[0, 1:5], atol=1e-5, rtol=0)
    assert (painted[0, 5:] - plain[0, 5:]).abs().max() > 1e-3  # the free steps saw the prefix
    nothing = sampler.predict_trajectory(obs, noise=noise, known=known, mask=torch.zeros_like(mask))
    torch.testing.assert_close(nothing, plain, atol=0, rtol=0)


@pytest.fixture(scope="module")
def service():
    svc = PolicyService(tiny_policy(steps=2))
    yield svc
    svc.close()


def test_a_prefix_lands_on_its_ticks_and_the_hello_says_the_server_inpaints(service):
    client = InProcessClient(service)
    assert client.connect()["inpainting"] is True
    client.wait_for(client.reset(seed=3))
    prefix = np.linspace(-0.5, 0.5, 12, dtype=np.float32).reshape(3, 4)
    # obs tick 10, To = 2: the trajectory covers ticks 9..24; the reply starts at tick 10
    reply = client.infer_blocking(observation(), 10, prefix=(9, prefix))
    np.testing.assert_allclose(reply["actions"][:2], prefix[1:], atol=1e-5)
    reply = client.infer_blocking(observation(), 11, prefix=(40, prefix))  # past the horizon: ignored
    assert reply["type"] == "result" and service.counts["inpainted"] == 1


@pytest.mark.parametrize("prefix, code", [
    ({"start_step": 0}, "bad_request"),
    ({"start_step": 1.5, "actions": {"dtype": "float32", "shape": [1, 4], "data": bytes(16)}}, "bad_request"),
    ({"start_step": 0, "actions": {"dtype": "float32", "shape": [2, 3], "data": bytes(24)}}, "bad_shape"),
    ({"start_step": 0, "actions": {"dtype": "float64", "shape": [1, 4], "data": bytes(32)}}, "bad_shape"),
    ({"start_step": 0, "actions": P.encode_array(np.full((1, 4), np.nan, np.float32))}, "not_finite"),
])
def test_a_bad_prefix_gets_a_named_error(service, prefix, code):
    server = PolicyServer(service)
    url = server.start_in_thread()
    try:
        with raw(url) as ws:
            sid = hello(ws)
            reply = roundtrip(ws, P.pack(infer_msg(observation(), sid=sid, prefix=prefix)))
            assert reply["type"] == "error" and reply["code"] == code, reply
            assert roundtrip(ws, P.pack(infer_msg(observation(), sid=sid, rid=3)))["type"] == "result"
    finally:
        server.stop()


def test_the_runner_sends_what_it_executed_and_what_it_has_queued(service):
    robot = FakeRobot(period=0.05)
    runner = Runner(InProcessClient(service), robot, limits(), RunnerConfig(seed=0, inpaint=True))
    sent = []
    infer = runner.client.infer
    runner.client.infer = lambda obs, step, noise=None, prefix=None: (sent.append((step, prefix)),
                                                                     infer(obs, step, noise, prefix))[1]
    runner.run(max_ticks=30)
    assert runner.stats["inpainted_requests"] >= 2
    prefixed = [s for s in sent if s[1] is not None]
    for step, (first, actions) in prefixed:
        # within the observations sent (To = 2): the step executed before the newest one, else (nothing
        # executed yet, as at tick 0 when the measured delay asks at once) the queued ones from it on
        assert step - 1 <= first <= step and len(actions) >= 1
        assert any(np.allclose(actions[0], a, atol=1e-6) for a in robot.sent)  # it reached (or reaches) the robot
    if runner.stats["overrun_ticks"] == 0:  # on time, every tick before a request ran: one was executed
        assert any(first == step - 1 and len(actions) >= 2 for step, (first, actions) in prefixed)
    off = RunnerConfig(seed=0)  # off by default
    quiet = Runner(InProcessClient(service), FakeRobot(period=0.05), limits(), off)
    quiet.run(max_ticks=10)
    assert quiet.stats.get("inpainted_requests", 0) == 0
