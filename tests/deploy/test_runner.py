"""The runner against a real server through the fault proxy: no starvation under latency, stale replies
never executed, a chunk too short for the delay reported at start, and a SIGKILLed server survived."""

import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from test_server import tiny_policy

from mamba_policy.deploy.client import PolicyClient
from mamba_policy.deploy.fault_proxy import FaultProxy, Faults
from mamba_policy.deploy.runner import Observation, Runner, RunnerConfig
from mamba_policy.deploy.safety import SafetyConfig
from mamba_policy.deploy.server import PolicyServer, PolicyService

pytestmark = pytest.mark.timeout(180)


def limits(**kw):
    """Wide limits for the tiny policy's 4-D actions (the tests here are about timing, not clipping)."""
    return SafetyConfig([-5] * 4, [5] * 4, **{"max_delta": 10.0, "action_mode": "absolute", **kw})


class FakeRobot:
    """A fresh frame at every read; records what the safety layer let through."""

    def __init__(self, period):
        self.control_period, self.frame = period, 0
        self.sent, self.holds, self.stops = [], 0, 0
        self.events = []  # (kind, action or None) in the order the robot got them
        rng = np.random.default_rng(0)
        self.cloud = rng.normal(size=(512, 3)).astype(np.float32)

    def get_observation(self):
        self.frame += 1
        # a state that changes every frame and stays inside the tiny policy's training range
        data = {"point_cloud": self.cloud, "agent_pos": np.full(9, 0.01 * (self.frame % 100), np.float32)}
        return Observation(data, time.monotonic(), self.frame)

    def send_action(self, a):
        self.sent.append(np.array(a))
        self.events.append(("send", np.array(a)))

    def hold(self):
        self.holds += 1
        self.events.append(("hold", None))

    def stop(self):
        self.stops += 1
        self.events.append(("stop", None))

    def current_action(self):
        return self.sent[-1] if self.sent else np.zeros(4, np.float32)


@pytest.fixture(scope="module")
def server():
    service = PolicyService(tiny_policy(steps=2))
    srv = PolicyServer(service)
    url = srv.start_in_thread()
    yield url
    srv.stop()
    service.close()


def through_proxy(url, **faults):
    proxy = FaultProxy(url, Faults(**faults))
    return proxy, proxy.start()


@pytest.mark.parametrize("rtt", [0.0, 0.15])
def test_no_starvation_under_injected_latency(server, rtt):
    proxy, url = through_proxy(server, rtt_s=rtt, jitter_s=0.02)
    try:
        robot = FakeRobot(period=0.1)
        runner = Runner(PolicyClient(url), robot, limits(), RunnerConfig(seed=0))
        out = runner.run(max_ticks=40)
    finally:
        proxy.stop()
    assert out["covers_delay"] and out["delay_ticks"] >= (2 if rtt else 1)
    stats = out["runner"]
    assert stats.get("empty_queue_ticks", 0) == 0, out
    # the robot held only while the first chunk was on its way, and at the end, before the run's stop
    assert stats["chunks"] >= 4 and len(robot.sent) >= 30 and robot.stops == 1
    assert [k for k, _ in robot.events[-2:]] == ["hold", "stop"] and "stop" not in out["safety"]
    assert robot.holds - 1 <= stats.get("waiting_ticks", 0) <= 10
    if rtt:
        assert stats["dropped_steps"] > 0  # the ticks that passed in flight were not executed late


def test_a_chunk_too_short_for_the_delay_is_reported_at_start(server, caplog):
    proxy, url = through_proxy(server, rtt_s=0.4)
    try:
        runner = Runner(PolicyClient(url), FakeRobot(period=0.02), limits(),
                        RunnerConfig(warmup_requests=1, probe_requests=1))
        with caplog.at_level(logging.WARNING, logger="mamba_policy.runner"):
            info = runner.start()
    finally:
        proxy.stop()
    assert not info["covers_delay"] and info["delay_ticks"] >= 20 and info["needed_ticks"] > info["chunk_length"]
    assert "queue will run dry" in caplog.text


def test_replies_to_abandoned_requests_are_never_executed(server):
    proxy, url = through_proxy(server, rtt_s=0.3)
    try:
        robot = FakeRobot(period=0.02)
        runner = Runner(PolicyClient(url), robot, limits(hold_after=0.1, stop_after=5.0),
                        RunnerConfig(request_timeout=0.1))
        for tick in range(40):  # every request is given up before its reply can arrive
            runner.step(tick)
            time.sleep(0.02)
    finally:
        proxy.stop()
    assert runner.stats["stale_replies"] >= 3 and runner.stats["timeouts"] >= 3
    assert runner.stats.get("chunks", 0) == 0 and robot.sent == []


def test_duplicated_and_reordered_replies_are_discarded(server):
    proxy, url = through_proxy(server, duplicate=1.0, reorder=0.2, seed=1)
    try:
        robot = FakeRobot(period=0.05)
        runner = Runner(PolicyClient(url), robot, limits(), RunnerConfig(request_timeout=0.5))
        out = runner.run(max_ticks=40)
    finally:
        proxy.stop()
    assert out["runner"]["stale_replies"] >= 3
    assert all(np.isfinite(a).all() for a in robot.sent) and "stop" not in out["safety"]


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _serve(ckpt, port):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "mamba_policy.cli", "serve", str(ckpt), "--port", str(port),
                             "--threads", "1"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    deadline = time.monotonic() + 90
    for line in proc.stdout:
        if line.startswith("serving"):
            threading.Thread(target=proc.stdout.read, daemon=True).start()  # keep the pipe drained
            return proc
        if time.monotonic() > deadline:
            break
    proc.kill()
    raise RuntimeError("the server subprocess did not start")


def test_sigkill_of_the_server_then_hold_stop_reconnect_and_reset(tmp_path):
    ckpt = tiny_policy(steps=2).save_pretrained(tmp_path / "ckpt")
    port = _free_port()
    procs = [_serve(ckpt, port)]
    try:
        robot = FakeRobot(period=0.02)
        runner = Runner(PolicyClient(f"ws://127.0.0.1:{port}"), robot,
                        limits(hold_after=0.1, stop_after=0.4),
                        RunnerConfig(auto_rearm=True, reconnect_interval=0.2, seed=0))
        runner.start()
        killed_at = {}

        def step(tick):
            runner.step(tick)
            if tick == 30:
                os.kill(procs[0].pid, signal.SIGKILL)
                procs[0].wait()
                killed_at["sent"] = len(robot.sent)
                threading.Thread(target=lambda: procs.append(_serve(ckpt, port)), daemon=True).start()

        tick, deadline = 0, time.monotonic() + 120
        while time.monotonic() < deadline:
            step(tick)
            tick += 1
            time.sleep(0.02)
            if runner.stats["reconnects"] and len(robot.sent) > killed_at["sent"] + 20:
                break
    finally:
        for p in procs:
            p.kill()
            p.wait()
    assert killed_at and runner.stats["link_lost"] >= 1 and runner.stats["reconnects"] >= 1
    assert robot.holds >= 1 and robot.stops >= 1  # held once the queue ran dry, stopped at the watchdog
    assert runner.safety.counts["stop"] == 1 and runner.safety.counts["armed"] >= 2 and runner.safety.armed
    assert len(robot.sent) > killed_at["sent"] + 20  # commands again after the server came back


def test_ensembling_averages_the_newest_chunks_predictions_for_each_tick(server):
    robot = FakeRobot(period=0.05)
    runner = Runner(PolicyClient(server), robot, limits(), RunnerConfig(ensemble_chunks=2, ensemble_decay=1.0))
    try:
        a, b, c = (np.full((15, 4), v, np.float32) for v in (1.0, 2.0, 4.0))
        runner._merge(a, 0, 0)
        np.testing.assert_allclose(runner.queue[0], 1.0)
        runner._merge(b, 3, 3)  # ticks 3..14 were also planned by the first chunk
        w = np.exp([-1.0, 0.0]) / np.exp([-1.0, 0.0]).sum()
        np.testing.assert_allclose(runner.queue[5], w @ [1.0, 2.0], rtol=1e-6)
        np.testing.assert_allclose(runner.queue[16], 2.0)  # only the second chunk reaches tick 16
        assert min(runner.queue) == 3
        runner._merge(c, 5, 5)  # the oldest of three drops out
        np.testing.assert_allclose(runner.queue[6], w @ [2.0, 4.0], rtol=1e-6)
        assert max(runner.queue) == 19 and min(runner.queue) == 5
        with pytest.raises(ValueError, match="join"):
            RunnerConfig(join="average")
    finally:
        runner.client.close()
