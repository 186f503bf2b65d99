"""SimRobot keeps wall-clock time (missed periods are stepped as holds) and runs a policy end to end."""

import time

import numpy as np
import pytest
from test_server import tiny_policy

from mamba_policy.deploy.runner import Runner, RunnerConfig
from mamba_policy.deploy.server import InProcessClient, PolicyService
from mamba_policy.deploy.sim_robot import SimRobot

pytestmark = pytest.mark.timeout(180)


class Clock:
    t = 0.0

    def __call__(self):
        return self.t


def test_the_world_moves_on_while_the_caller_is_late():
    clock = Clock()
    robot = SimRobot("metaworld/reach", control_hz=10, num_points=64, clock=clock, render_mode=None)
    try:
        robot.reset(seed=3)
        tcp0 = robot.get_observation().data["agent_pos"][:3].copy()
        for _ in range(3):
            clock.t += 0.1
            robot.send_action(np.array([0.0, 0.0, 0.0, 1.0], np.float32))
        assert (robot.steps, robot.missed_steps) == (3, 0)
        np.testing.assert_allclose(robot.get_observation().data["agent_pos"][:3], tcp0, atol=5e-3)  # zero delta
        clock.t += 0.3  # two periods passed without a command
        robot.send_action(np.array([1.0, 0.0, 0.0, 1.0], np.float32))
        assert (robot.steps, robot.missed_steps) == (6, 2)
        frame = robot.get_observation().frame_id
        clock.t += 0.1
        robot.hold()
        later = robot.get_observation()  # a new frame, stamped when it was read
        assert later.frame_id > frame and later.timestamp == clock.t and robot.holds == 1
    finally:
        robot.close()


def test_a_policy_drives_the_sim_robot_through_the_runner():
    service = PolicyService(tiny_policy(steps=2))
    robot = SimRobot("metaworld/assembly", control_hz=20, render_mode=None)
    try:
        robot.reset(seed=0)
        runner = Runner(InProcessClient(service), robot, robot.safety_config(),
                        RunnerConfig(warmup_requests=1, probe_requests=1))
        out = runner.run(max_ticks=20)
    finally:
        robot.close()
        service.close()
    assert out["runner"]["chunks"] >= 2 and robot.steps >= 20
    assert out["safety"].get("stop", 0) == 0


class SilentAfterStart:
    """A server that sends the first chunks, then never answers again."""

    def __init__(self, action_dim, chunk=8):
        self.hello = {"n_obs_steps": 2, "n_action_steps": 4, "chunk_length": chunk, "action_dim": action_dim,
                      "action_bounds": None}
        self.connected, self.chunk, self.dim, self.n = True, chunk, action_dim, 0

    def reset(self, seed=None):
        return 0

    def infer(self, obs, step, noise=None, prefix=None):
        self.n += 1
        return self.n

    def infer_blocking(self, obs, step, noise=None, timeout=10.0, prefix=None):
        return {"type": "result", "request_id": self.infer(obs, step), "start_step": step, "rtt_s": 0.001,
                "actions": np.zeros((self.chunk, self.dim), np.float32)}

    def poll(self, timeout=0.0):
        return []

    def close(self):
        self.connected = False


def test_a_safety_stop_ends_the_episode_as_a_failure_and_nothing_waits_for_it():
    robot = SimRobot("metaworld/reach", control_hz=20, num_points=64, render_mode=None)
    try:
        robot.reset(seed=1)
        runner = Runner(SilentAfterStart(robot.action_dim), robot,
                        robot.safety_config(hold_after=0.1, stop_after=0.3), RunnerConfig(warmup_requests=0))
        t0 = time.monotonic()
        out = runner.run(until=lambda: robot.done)  # no max_ticks: only the stop can end it
        took = time.monotonic() - t0
        runner.close()
    finally:
        robot.close()
    assert robot.done and robot.safety_stopped and not robot.success
    assert out["safety"]["stop"] == 1 and took < 5.0
    assert robot.commands_outside == 0
