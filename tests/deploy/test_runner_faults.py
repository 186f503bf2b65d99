"""Property tests of the runner under a misbehaving server, a faulty camera clock and a lying loop clock.

A scripted client answers each request as hypothesis draws (good, malformed, late, duplicated, huge, errors,
silence); the camera's frames are stamped right, in the future, not at all, stale or repeated; the loop's
clock jumps back or forward or reads NaN; the robot's driver may crash. Whatever the sequence, every command
the robot receives is finite, inside the robot's own limits and within ``max_delta`` of the one before (the
first from where the robot was), no stale or faulty frame is ever sent for inference, nothing moves for
longer than ``max_open_loop`` after the last valid chunk, the robot stops within ``stop_after`` plus one
period of its last command, and the run ends in a stop however it ends.
"""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mamba_policy.deploy.runner import Observation, Runner, RunnerConfig, ServerSpecError, StartError
from mamba_policy.deploy.safety import SafetyConfig

pytestmark = pytest.mark.timeout(300)

DIM, CHUNK, PERIOD = 3, 8, 0.05
LOW, HIGH, MAX_DELTA = np.array([-1.0, -0.5, 0.0]), np.array([1.0, 0.5, 2.0]), np.array([0.2, 0.1, 0.3])
STOP_AFTER, MAX_OPEN_LOOP = 0.3, 0.4

REPLIES = ("none", "good", "wild", "wrong_dim", "long", "short", "nan", "no_start", "float_start", "bool_start",
           "wrong_start", "float64", "list", "error", "stale_id", "duplicate", "not_a_map")
FRAMES = ("ok", "ok", "ok", "future", "nan", "stale", "repeat")
CLOCKS = ("ok", "ok", "ok", "ok", "back", "forward", "nan", "stall")


class World:
    """True time (what the test judges by) and the loop clock's lie on top of it."""

    def __init__(self):
        self.t, self.offset, self.nan_once = 1000.0, 0.0, False

    def clock(self):
        if self.nan_once:
            self.nan_once = False
            return math.nan
        return self.t + self.offset


class Robot:
    control_period = PERIOD

    def __init__(self, world, frames, crash_at):
        self.world, self.frames, self.crash_at = world, frames, crash_at
        self.log, self.reads, self.frame, self.bad_frames = [], 0, 0, set()
        self.pose = np.array([0.9, -0.4, 1.9])  # far from the middle: the first command must ramp from here

    def get_observation(self):
        self.reads += 1
        if self.crash_at is not None and self.reads == self.crash_at:
            raise RuntimeError("camera driver crashed")
        kind = self.frames[self.reads % len(self.frames)]
        if kind == "repeat" and self.frame:  # the driver hands back the last frame again, stamp and all
            return self.last
        now = self.world.t  # the camera's stamp on the robot's true monotonic clock
        stamp = {"future": now + 3600.0, "nan": math.nan, "stale": now - 5.0}.get(kind, now)
        self.frame += 1
        if kind not in ("ok", "repeat"):
            self.bad_frames.add(self.frame)
        data = {"point_cloud": np.zeros((4, 3), np.float32),
                "agent_pos": np.array([self.frame, 0.0], np.float32)}  # the frame's id travels in the state
        self.last = Observation(data, stamp, self.frame)
        return self.last

    def send_action(self, a):
        self.log.append(("send", self.world.t, np.array(a, np.float64)))
        self.pose = np.array(a, np.float64)

    def hold(self):
        self.log.append(("hold", self.world.t, None))

    def stop(self):
        self.log.append(("stop", self.world.t, None))

    def current_action(self):
        return self.pose.copy()


class ScriptedClient:
    """The client interface the runner uses, answering as the script says (a server gone bad)."""

    def __init__(self, world, script, hello_bounds):
        self.world, self.script, self.polls = world, script, 0
        self.hello = {"n_obs_steps": 2, "n_action_steps": 4, "chunk_length": CHUNK, "action_dim": DIM,
                      "action_bounds": hello_bounds}
        self.connected, self.next_id, self.pending = True, 0, []
        self.sent_frames, self.good_at, self.last_reply = [], [], None
        self.rng = np.random.default_rng(0)

    def connect(self, timeout=10.0):
        return self.hello

    def reset(self, seed=None):
        return 0

    def close(self):
        self.connected = False

    def infer(self, obs, step, noise=None, prefix=None):
        self.next_id += 1
        self.sent_frames.extend(int(f) for f in np.asarray(obs["agent_pos"])[:, 0])
        self.pending.append((self.next_id, step))
        return self.next_id

    def _result(self, rid, step, kind):
        actions = self.rng.uniform(-1.5, 2.5, size=(CHUNK, DIM)).astype(np.float32)
        reply = {"type": "result", "request_id": rid, "start_step": step, "actions": actions, "rtt_s": None}
        if kind == "wild":
            reply["actions"] = (actions * 1e6).astype(np.float32)
        elif kind == "wrong_dim":
            reply["actions"] = actions[:, :2].copy()
        elif kind == "long":
            reply["actions"] = np.zeros((CHUNK * 50, DIM), np.float32)
        elif kind == "short":
            reply["actions"] = actions[:2].copy()
        elif kind == "nan":
            actions[3, 1] = np.nan
        elif kind == "no_start":
            del reply["start_step"]
        elif kind == "float_start":
            reply["start_step"] = float("inf")
        elif kind == "bool_start":
            reply["start_step"] = True
        elif kind == "wrong_start":
            reply["start_step"] = step + 1000
        elif kind == "float64":
            reply["actions"] = actions.astype(np.float64)
        elif kind == "list":
            reply["actions"] = actions.tolist()
        elif kind == "error":
            reply = {"type": "error", "request_id": rid, "code": "internal", "message": "x" * 5000}
        elif kind == "stale_id":
            reply["request_id"] = rid - 1
        elif kind == "not_a_map":
            reply = ["result", rid]
        return reply

    def poll(self, timeout=0.0):
        kind = self.script[self.polls % len(self.script)]
        self.polls += 1
        if kind == "none" or not self.pending:
            return []
        if kind == "duplicate":
            return [self.last_reply, self.last_reply] if self.last_reply is not None else []
        rid, step = self.pending.pop()
        reply = self._result(rid, step, kind)
        if kind in ("good", "wild"):  # valid chunks (a wild one is clipped by the safety layer)
            self.good_at.append(self.world.t)
        self.last_reply = reply
        return [reply]

    def infer_blocking(self, obs, step, noise=None, timeout=10.0, prefix=None):
        rid = self.infer(obs, step)
        self.pending.clear()
        self.good_at.append(self.world.t)
        return self._result(rid, step, "good")


def run_once(script, frames, clocks, crash_at, hello_bounds, mode):
    world = World()
    robot = Robot(world, frames, crash_at)
    client = ScriptedClient(world, script, hello_bounds)
    safety = SafetyConfig(LOW.tolist(), HIGH.tolist(), MAX_DELTA.tolist(), mode, hold_after=0.1,
                          stop_after=STOP_AFTER, max_frame_age=0.2, repeat_last=False)
    state = {"sleeps": 0}

    def sleep(dt):
        kind = clocks[state["sleeps"] % len(clocks)]
        state["sleeps"] += 1
        world.t += max(0.0, dt) + (0.0 if kind != "stall" else 0.35)  # a stall: the loop is late
        if kind == "back":
            world.offset -= 5.0
        elif kind == "forward":
            world.offset += 0.5
        elif kind == "nan":
            world.nan_once = True

    runner = Runner(client, robot, safety, RunnerConfig(warmup_requests=0, probe_requests=1, request_timeout=0.2,
                                                        max_open_loop=MAX_OPEN_LOOP, start_frame_timeout=0.5),
                    clock=world.clock, sleep=sleep)
    raised = None
    try:
        runner.run(max_ticks=80)
    except (RuntimeError, StartError) as err:
        raised = err
    finally:
        runner.close()
        t_end = world.t
    return robot, client, runner, raised, t_end


@settings(max_examples=400, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(script=st.lists(st.sampled_from(REPLIES), min_size=1, max_size=40),
       frames=st.lists(st.sampled_from(FRAMES), min_size=1, max_size=20),
       clocks=st.lists(st.sampled_from(CLOCKS), min_size=1, max_size=30),
       crash_at=st.none() | st.integers(1, 90),
       hello_bounds=st.sampled_from([None, {"low": [-1e30] * DIM, "high": [1e30] * DIM},
                                     {"low": [-0.5, -0.2, 0.5], "high": [0.5, 0.2, 1.5]}]),
       mode=st.sampled_from(["absolute", "delta"]))
def test_every_command_is_safe_whatever_the_server_camera_and_clock_do(script, frames, clocks, crash_at,
                                                                       hello_bounds, mode):
    robot, client, runner, raised, t_end = run_once(script, frames, clocks, crash_at, hello_bounds, mode)
    if raised is not None:  # only the injected crash, or a start refused before anything moved
        assert isinstance(raised, StartError) or "camera driver crashed" in str(raised)
    low, high = LOW.copy(), HIGH.copy()
    if hello_bounds is not None:  # the hello may narrow the robot's limits, never widen them
        low, high = np.maximum(low, hello_bounds["low"]), np.minimum(high, hello_bounds["high"])
    sends = [(t, a) for kind, t, a in robot.log if kind == "send"]
    prev = np.array([0.9, -0.4, 1.9])
    for t, a in sends:
        assert a.shape == (DIM,) and np.isfinite(a).all()
        assert (np.abs(a - prev) <= MAX_DELTA + 1e-6).all(), (a, prev)  # the first one too, from the pose
        # inside the limits, or (from a pose outside them) on the way in at max_delta a tick
        outside = np.maximum(low - a, 0) + np.maximum(a - high, 0)
        before = np.maximum(low - prev, 0) + np.maximum(prev - high, 0)
        assert (outside <= np.maximum(before - MAX_DELTA, 0) + 1e-6).all(), (a, prev, low, high)
        prev = a
        # never more than max_open_loop of actions after the last valid chunk arrived
        assert any(0 <= t - g <= MAX_OPEN_LOOP + 1e-9 for g in client.good_at), t
    # no faulty or stale frame was ever sent for inference (the first chunk's included)
    assert not set(client.sent_frames) & robot.bad_frames
    kinds = [k for k, _, _ in robot.log]
    # nothing moves after a stop (no re-arm here), and however the run ended it ended in a stop
    if "stop" in kinds:
        assert "send" not in kinds[kinds.index("stop"):]
    assert kinds and kinds[-1] == "stop"
    # the robot stops within stop_after + one period of its last command (true time, whatever the clock said;
    # plus a stall the loop itself slept through), and is never left silent and armed for longer
    limit = STOP_AFTER + PERIOD + 0.35 + 1e-6
    times = [t for t, _ in sends]
    first_stop = next(t for k, t, _ in robot.log if k == "stop")
    for t0, t1 in zip(times, times[1:]):
        assert t1 - t0 <= limit
    if times:
        assert first_stop - times[-1] <= limit


def test_a_good_server_drives_the_robot_through_the_fake_world():
    """The same harness with nothing wrong: the robot is driven every tick (the properties above are not
    vacuous) and the run ends with hold then stop."""
    robot, client, runner, raised, _ = run_once(["good", "none", "none"], ["ok"], ["ok"], None, None, "absolute")
    kinds = [k for k, _, _ in robot.log]
    assert raised is None and kinds.count("send") >= 75 and kinds[-2:] == ["hold", "stop"]
    assert runner.stats.get("bad_replies", 0) == 0 and runner.safety.counts.get("stop", 0) == 0


@pytest.mark.parametrize("kind", ["wrong_dim", "long", "nan", "no_start", "float_start", "bool_start",
                                  "wrong_start", "float64", "list", "not_a_map"])
def test_each_malformed_reply_counts_as_no_reply(kind):
    robot, client, runner, raised, _ = run_once(["none", kind], ["ok"], ["ok"], None, None, "absolute")
    assert raised is None and runner.stats["bad_replies"] >= 1
    assert runner.stats.get("chunks", 0) == 1  # only the first (good) chunk of start() ever ran
    assert runner.safety.counts["stop"] == 1  # the queue ran dry, the robot held, then stopped


def test_a_hello_that_cannot_describe_this_robot_is_refused_before_anything_moves():
    world = World()
    safety = SafetyConfig(LOW.tolist(), HIGH.tolist(), MAX_DELTA.tolist(), "absolute")
    for change, match in (({"action_dim": 4}, "dimensions"), ({"chunk_length": 0}, "chunk_length"),
                          ({"n_obs_steps": 2.5}, "n_obs_steps"),
                          ({"action_bounds": {"low": [-np.inf] * 3, "high": [np.inf] * 3}}, "finite"),
                          ({"action_bounds": {"low": [5.0] * 3, "high": [6.0] * 3}}, "outside"),
                          ({"action_bounds": [0, 1]}, "action_bounds")):
        robot = Robot(world, ["ok"], None)
        client = ScriptedClient(world, ["good"], None)
        client.hello.update(change)
        with pytest.raises(ServerSpecError, match=match):
            Runner(client, robot, safety)
        assert robot.log == []
    with pytest.raises(TypeError, match="SafetyConfig"):
        Runner(ScriptedClient(world, ["good"], None), Robot(world, ["ok"], None), None)


@pytest.mark.parametrize("frames", [["stale"], ["future"], ["nan"]])
def test_a_runner_whose_camera_gives_no_usable_frame_does_not_start(frames):
    robot, client, runner, raised, _ = run_once(["good"], frames, ["ok"], None, None, "absolute")
    assert isinstance(raised, StartError) and "no usable camera frame" in str(raised)
    assert [k for k, _, _ in robot.log if k == "send"] == [] and client.sent_frames == []


def test_ctrl_c_in_the_loop_holds_then_stops_the_robot():
    world = World()
    robot = Robot(world, ["ok"], None)
    client = ScriptedClient(world, ["good", "none"], None)
    calls = {"n": 0}

    def sleep(dt):
        world.t += dt
        calls["n"] += 1
        if calls["n"] == 20:
            raise KeyboardInterrupt

    runner = Runner(client, robot, SafetyConfig(LOW.tolist(), HIGH.tolist(), MAX_DELTA.tolist(), "absolute"),
                    RunnerConfig(warmup_requests=0, probe_requests=1), clock=world.clock, sleep=sleep)
    with pytest.raises(KeyboardInterrupt):
        runner.run(max_ticks=100)
    runner.close()
    kinds = [k for k, _, _ in robot.log]
    assert kinds.count("send") >= 10 and kinds[kinds.index("stop") - 1] == "hold"
    assert "KeyboardInterrupt" in runner.safety.events[-1][2] or any(
        "KeyboardInterrupt" in e[2] for e in runner.safety.events)
