"""Properties of the safety layer on a fake clock: bounds, change per tick, watchdog timings, frames."""

import numpy as np
import pytest

from mamba_policy.deploy.runner import Observation
from mamba_policy.deploy.safety import SafetyConfig, SafetyLayer

pytestmark = pytest.mark.timeout(60)


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


class Recorder:
    control_period = 0.1

    def __init__(self, clock):
        self.clock, self.log, self.frame = clock, [], 0

    def send_action(self, a):
        self.log.append(("send", self.clock(), np.array(a)))

    def hold(self):
        self.log.append(("hold", self.clock(), None))

    def stop(self):
        self.log.append(("stop", self.clock(), None))

    def get_observation(self):
        return self.obs


LOW, HIGH = [-1.0, -0.5, 0.0, -2.0], [1.0, 0.5, 1.0, 2.0]


def layer(**kw):
    clock = Clock()
    robot = Recorder(clock)
    return SafetyLayer(robot, SafetyConfig(LOW, HIGH, **kw), clock), robot, clock


@pytest.mark.parametrize("seed", range(5))
def test_every_sent_action_is_inside_the_bounds_and_the_rate_limit(seed):
    rng = np.random.default_rng(seed)
    user_low, user_high = [-0.8, -1.0, 0.2, -2.0], [0.6, 0.4, 1.0, 5.0]
    safety, robot, clock = layer(user_low=user_low, user_high=user_high, max_delta=[0.1, 0.05, 0.2, 1.0])
    for _ in range(300):
        clock.t += 0.1
        safety.command(rng.normal(scale=3.0, size=4))
    sent = np.array([a for kind, _, a in robot.log if kind == "send"])
    assert len(sent) == 300
    low, high = np.maximum(LOW, user_low), np.minimum(HIGH, user_high)  # user limits only tighten
    assert (sent >= low - 1e-7).all() and (sent <= high + 1e-7).all()
    assert (np.abs(np.diff(sent, axis=0)) <= np.array([0.1, 0.05, 0.2, 1.0]) + 1e-6).all()
    assert safety.counts["clipped"] > 0 and safety.counts["rate_limited"] > 0


def test_a_valid_action_inside_the_limits_passes_unchanged():
    safety, robot, clock = layer(max_delta=0.5)
    a = np.array([0.3, -0.2, 0.5, 1.0], np.float32)
    assert safety.command(a) == "sent"
    np.testing.assert_array_equal(robot.log[-1][2], a)
    assert not safety.counts


@pytest.mark.parametrize("bad", [[np.nan, 0, 0, 0], [0, np.inf, 0, 0], [0.1, 0.2, 0.3], [[0.1] * 4]])
def test_nan_or_a_wrong_shape_never_reaches_the_robot(bad):
    safety, robot, clock = layer()
    safety.command([0.1, 0.1, 0.1, 0.1])
    clock.t += 0.1
    assert safety.command(np.array(bad, dtype=np.float64)) in ("repeated", "held")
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


def test_a_valid_command_resets_the_watchdog():
    safety, robot, clock = layer(hold_after=0.2, stop_after=1.0)
    for _ in range(50):  # valid commands every 0.15 s: never a hold, never a stop
        clock.t += 0.15
        assert safety.command([0.0, 0.0, 0.5, 0.0]) == "sent"
    assert not safety.counts


def test_stale_repeated_or_broken_frames_are_not_used_for_inference():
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
    robot.obs = Observation(data, clock.t, frame_id=4)
    assert safety.observe()[1] is True
    assert {k: safety.counts[k] for k in ("repeated_frame", "stale_frame", "bad_observation")} == {
        "repeated_frame": 1, "stale_frame": 1, "bad_observation": 1}


def test_limits_that_leave_no_room_are_refused():
    with pytest.raises(ValueError, match="no room"):
        SafetyConfig(LOW, HIGH, user_low=[2, 2, 2, 2]).bounds()
    with pytest.raises(ValueError, match="hold_after"):
        SafetyConfig(LOW, HIGH, hold_after=2.0, stop_after=1.0).bounds()
