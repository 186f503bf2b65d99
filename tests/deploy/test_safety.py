"""Properties of the safety layer on a fake clock: limits, change per tick (the first command after arming
included), watchdog timings on the loop's clock and on its own thread, clock faults, frames."""

import math
import threading
import time

import numpy as np
import pytest

from mamba_policy.deploy.runner import Observation
from mamba_policy.deploy.safety import SafetyConfig, SafetyError, SafetyLayer

pytestmark = pytest.mark.timeout(60)


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


class Recorder:
    control_period = 0.1

    def __init__(self, clock, pose=(0.0, 0.0, 0.5, 0.0)):
        self.clock, self.log, self.frame = clock, [], 0
        self.pose = np.array(pose)

    def send_action(self, a):
        self.log.append(("send", self.clock(), np.array(a)))
        self.pose = np.array(a, np.float64)

    def hold(self):
        self.log.append(("hold", self.clock(), None))

    def stop(self):
        self.log.append(("stop", self.clock(), None))

    def current_action(self):
        return self.pose.copy()

    def get_observation(self):
        return self.obs


LOW, HIGH = [-1.0, -0.5, 0.0, -2.0], [1.0, 0.5, 1.0, 2.0]


def layer(mode="absolute", max_delta=10.0, arm=True, watchdog=False, **kw):
    clock = Clock()
    robot = Recorder(clock)
    safety = SafetyLayer(robot, SafetyConfig(LOW, HIGH, max_delta, mode, watchdog=watchdog, **kw), clock)
    if arm:
        safety.arm()
    return safety, robot, clock


def sent(robot):
    return np.array([a for kind, _, a in robot.log if kind == "send"])


@pytest.mark.parametrize("seed", range(5))
def test_every_sent_action_is_inside_the_limits_and_the_rate_limit_from_where_the_robot_was(seed):
    rng = np.random.default_rng(seed)
    md = np.array([0.1, 0.05, 0.2, 1.0])
    config = SafetyConfig(LOW, HIGH, md, "absolute").narrowed([-0.8, -1.0, 0.2, -2.0], [0.6, 0.4, 1.0, 5.0])
    clock = Clock()
    robot = Recorder(clock)
    start = robot.pose.copy()
    safety = SafetyLayer(robot, config, clock)
    safety.arm()
    for _ in range(300):
        clock.t += 0.1
        safety.command(rng.normal(scale=3.0, size=4))
    safety.close()
    a = sent(robot)
    assert len(a) == 300
    low, high = np.maximum(LOW, [-0.8, -1.0, 0.2, -2.0]), np.minimum(HIGH, [0.6, 0.4, 1.0, 5.0])  # only narrower
    assert (a >= low - 1e-7).all() and (a <= high + 1e-7).all()
    steps = np.abs(np.diff(np.vstack([start, a]), axis=0))  # the first command too, from the robot's pose
    assert (steps <= md + 1e-6).all()
    assert safety.counts["clipped"] > 0 and safety.counts["rate_limited"] > 0


def test_the_first_command_after_each_arm_is_limited_from_the_robots_current_action():
    safety, robot, clock = layer(max_delta=0.1)
    robot.pose = np.array([0.9, 0.4, 0.9, 1.9])  # the arm is far from where the policy wants it
    safety.arm()
    clock.t += 0.1
    safety.command([-1.0, -0.5, 0.0, -2.0])
    np.testing.assert_allclose(sent(robot)[-1], [0.8, 0.3, 0.8, 1.8], atol=1e-6)
    safety.stop("test")
    robot.pose = np.array([-0.9, -0.4, 0.1, -1.9])  # moved by hand while stopped
    safety.arm()
    clock.t += 0.1
    safety.command([1.0, 0.5, 1.0, 2.0])
    np.testing.assert_allclose(sent(robot)[-1], [-0.8, -0.3, 0.2, -1.8], atol=1e-6)


def test_a_robot_outside_the_limits_is_brought_in_at_the_rate_limit_never_in_a_jump():
    safety, robot, clock = layer(max_delta=0.25)
    robot.pose = np.array([1.6, 0.0, 0.5, 0.0])  # moved by hand past the high limit of 1.0 in dimension 0
    safety.arm()
    for _ in range(4):
        clock.t += 0.1
        safety.command([1.0, 0.0, 0.5, 0.0])
    np.testing.assert_allclose(sent(robot)[:, 0], [1.35, 1.1, 1.0, 1.0], atol=1e-6)


def test_a_valid_action_inside_the_limits_passes_unchanged():
    safety, robot, clock = layer(max_delta=2.0)
    a = np.array([0.3, -0.2, 0.5, 1.0], np.float32)
    assert safety.command(a) == "sent"
    np.testing.assert_array_equal(robot.log[-1][2], a)
    assert set(safety.counts) == {"armed"}


def test_it_starts_disarmed_and_refuses_a_robot_without_a_current_action():
    safety, robot, clock = layer(arm=False)
    assert safety.command([0.1, 0.1, 0.1, 0.1]) == "stopped" and robot.log == []

    class NoPose(Recorder):
        def current_action(self):
            return [np.nan, 0, 0, 0]

    bad = SafetyLayer(NoPose(clock), SafetyConfig(LOW, HIGH, 1.0, "absolute", watchdog=False), clock)
    with pytest.raises(SafetyError, match="current_action"):
        bad.arm()
    with pytest.raises(TypeError, match="current_action"):
        SafetyLayer(object(), SafetyConfig(LOW, HIGH, 1.0, "absolute"), clock)


@pytest.mark.parametrize("bad", [[np.nan, 0, 0, 0], [0, np.inf, 0, 0], [0.1, 0.2, 0.3], [[0.1] * 4], ["a"] * 4])
def test_nan_or_a_wrong_shape_never_reaches_the_robot(bad):
    safety, robot, clock = layer()
    safety.command([0.1, 0.1, 0.1, 0.1])
    clock.t += 0.1
    assert safety.command(np.array(bad, dtype=object)) in ("repeated", "held")
    assert all(np.isfinite(a).all() and a.shape == (4,) for kind, _, a in robot.log if kind == "send")
    assert safety.counts["invalid_nan"] + safety.counts["invalid_shape"] == 1


def test_watchdog_repeats_then_holds_then_stops_and_needs_a_rearm():
    safety, robot, clock = layer(hold_after=0.2, stop_after=1.0)
    t0 = clock.t
    safety.command([0.5, 0.0, 0.5, 0.0])
    outcomes = {}
    for dt in np.arange(0.05, 1.3, 0.05):
        clock.t = t0 + dt
        outcomes[round(float(dt), 2)] = safety.idle()
    assert all(outcomes[dt] == "repeated" for dt in outcomes if dt < 0.2)
    assert all(outcomes[dt] == "held" for dt in outcomes if 0.2 <= dt < 1.0)
    assert all(outcomes[dt] == "stopped" for dt in outcomes if dt >= 1.0)
    stops = [t for kind, t, _ in robot.log if kind == "stop"]
    assert stops and stops[0] - t0 == pytest.approx(1.0)
    assert safety.counts["stop"] == 1 and safety.counts["hold"] == 1 and not safety.armed
    n = len(robot.log)
    assert safety.command([0.1, 0.1, 0.1, 0.1]) == "stopped" and len(robot.log) == n  # refused while disarmed
    safety.arm()
    assert safety.command([0.1, 0.1, 0.1, 0.1]) == "sent"


def test_delta_actions_hold_at_once_instead_of_repeating_a_motion():
    safety, robot, clock = layer(mode="delta")
    safety.command([0.5, 0.2, 0.5, 1.0])
    clock.t += 0.05
    assert safety.idle() == "held"  # repeating a delta would keep the arm moving
    assert [k for k, _, _ in robot.log] == ["send", "hold"]


def test_a_valid_command_resets_the_watchdog():
    safety, robot, clock = layer(hold_after=0.2, stop_after=1.0)
    for _ in range(50):  # valid commands every 0.15 s: never a hold, never a stop
        clock.t += 0.15
        assert safety.command([0.0, 0.0, 0.5, 0.0]) == "sent"
    assert set(safety.counts) == {"armed"}


@pytest.mark.parametrize("reading", [99.0, math.nan, "soon"])
def test_a_clock_that_steps_backwards_or_reads_nonsense_stops_the_robot(reading):
    safety, robot, clock = layer()
    clock.t += 0.1
    safety.command([0.1, 0.1, 0.5, 0.1])
    clock.t = reading
    assert safety.command([0.1, 0.1, 0.5, 0.1]) == "stopped"
    assert safety.counts["clock_fault"] == 1 and safety.counts["stop"] == 1 and not safety.armed
    assert [k for k, _, _ in robot.log][-1] == "stop"


def test_the_watchdog_thread_stops_a_robot_whose_loop_has_hung():
    safety, robot, clock = layer(watchdog=True, hold_after=0.05, stop_after=0.15)
    safety.command([0.1, 0.1, 0.5, 0.1])
    t0 = time.monotonic()
    deadline = t0 + 5
    while safety.armed and time.monotonic() < deadline:  # nobody calls the layer: the loop is gone
        time.sleep(0.01)
    took = time.monotonic() - t0
    safety.close()
    assert not safety.armed and robot.log[-1][0] == "stop"
    assert 0.14 <= took < 1.0  # stop_after, plus the watchdog's polling and a loaded machine's slack
    assert "watchdog" in safety.events[-1][2]


def test_the_watchdog_thread_stops_even_while_the_loop_is_stuck_in_the_driver():
    clock = Clock()
    release = threading.Event()

    class Stuck(Recorder):
        def send_action(self, a):
            super().send_action(a)
            if len(self.log) == 2:
                release.wait(5)  # the driver call never returns (until the test ends)

    robot = Stuck(clock)
    safety = SafetyLayer(robot, SafetyConfig(LOW, HIGH, 10.0, "absolute", hold_after=0.05, stop_after=0.1), clock)
    safety.arm()
    safety.command([0.1, 0.1, 0.5, 0.1])
    th = threading.Thread(target=safety.command, args=([0.2, 0.1, 0.5, 0.1],), daemon=True)
    th.start()
    deadline = time.monotonic() + 5
    while not any(k == "stop" for k, _, _ in robot.log) and time.monotonic() < deadline:
        time.sleep(0.01)
    release.set()
    th.join(5)
    safety.close()
    assert any(k == "stop" for k, _, _ in robot.log) and not safety.armed


def test_stale_future_repeated_or_broken_frames_are_not_used_for_inference():
    safety, robot, clock = layer(max_frame_age=0.3)
    data = {"point_cloud": np.zeros((8, 3), np.float32), "agent_pos": np.zeros(9, np.float32)}
    robot.obs = Observation(data, clock.t, frame_id=1)
    assert safety.observe()[1] is True
    assert safety.observe()[1] is False  # the same frame again
    robot.obs = Observation(data, clock.t - 0.5, frame_id=2)
    assert safety.observe()[1] is False  # half a second old
    bad = {**data, "agent_pos": np.full(9, np.nan, np.float32)}
    robot.obs = Observation(bad, clock.t, frame_id=3)
    assert safety.observe()[1] is False
    robot.obs = Observation(data, clock.t + 1.7e9, frame_id=4)  # stamped with time.time() on a monotonic loop
    assert safety.observe()[1] is False
    robot.obs = Observation(data, math.nan, frame_id=5)
    assert safety.observe()[1] is False
    robot.obs = Observation(data, clock.t, frame_id=6)
    assert safety.observe()[1] is True
    assert {k: safety.counts[k] for k in ("repeated_frame", "stale_frame", "bad_observation", "future_frame",
                                          "bad_timestamp")} == {
        "repeated_frame": 1, "stale_frame": 1, "bad_observation": 1, "future_frame": 1, "bad_timestamp": 1}


def test_limits_must_be_the_robots_own_and_finite():
    with pytest.raises(ValueError, match="finite"):
        SafetyConfig([-np.inf] * 4, HIGH, 1.0, "absolute")
    with pytest.raises(ValueError, match="finite"):
        SafetyConfig(LOW, HIGH, np.nan, "absolute")
    with pytest.raises(ValueError, match="max_delta"):
        SafetyConfig(LOW, HIGH, [0.1, 0.0, 0.1, 0.1], "absolute")
    with pytest.raises(ValueError, match="action_mode"):
        SafetyConfig(LOW, HIGH, 1.0, "velocity")
    with pytest.raises(ValueError, match="hold_after"):
        SafetyConfig(LOW, HIGH, 1.0, "absolute", hold_after=2.0, stop_after=1.0)
    with pytest.raises(TypeError):
        SafetyConfig(LOW, HIGH)  # no max_delta, no action mode: there is no default for a robot's limits
    own = SafetyConfig(LOW, HIGH, 1.0, "absolute")
    wide = own.narrowed([-1e9] * 4, [1e9] * 4)  # a server's huge range cannot widen the robot's
    assert wide.bounds()[0].tolist() == LOW and wide.bounds()[1].tolist() == HIGH
    for low, high, match in (([-np.inf] * 4, [np.inf] * 4, "finite"), ([-1] * 3, [1] * 3, "dimensions"),
                             ([5] * 4, [6] * 4, "outside")):
        with pytest.raises(ValueError, match=match):
            own.narrowed(low, high)


def test_the_documented_robot_side_example_is_valid():
    """docs/robot.md's runner example compiles, and its SafetyConfig (a Panda's limits) is accepted."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[2] / "docs" / "robot.md").read_text()
    block = text.split("## On the robot computer", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    compile(block, "docs/robot.md", "exec")
    limits = block[block.index("PANDA_LOW ="):block.index("client =")]
    scope = {"SafetyConfig": SafetyConfig}
    exec(limits, scope)
    safety = scope["safety"]
    assert safety.dim == 8 and safety.action_mode == "absolute"
    assert (safety.bounds()[0] < safety.bounds()[1]).all()
