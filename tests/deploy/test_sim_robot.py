"""SimRobot keeps wall-clock time (missed periods are stepped as holds) and runs a policy end to end."""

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
