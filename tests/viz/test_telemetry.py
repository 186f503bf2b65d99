"""The runner's telemetry: what it logs is what happened (every command that reached the robot, each chunk's
round trip and join, the safety layer's clips, rate limits, holds and stops) in the JSONL log and in the
rerun recording alike; the robot gets the same commands with it as without; it costs little per tick."""

import math

import numpy as np
import pytest

from mamba_policy.deploy.runner import Observation, Runner, RunnerConfig
from mamba_policy.deploy.safety import SafetyConfig
from mamba_policy.viz.read import read_recording
from mamba_policy.viz.telemetry import Telemetry, read_log

PERIOD, CHUNK, DIM, RTT = 0.02, 8, 2, 0.03


class Clock:
    """The loop's clock: time passes only when the loop sleeps (deterministic, no real waiting)."""

    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t

    def sleep(self, dt):
        self.t += max(dt, 1e-4)


class Client:
    """Answers each request two polls later with a chunk that leaves the limits in dimension 1 (clipped)
    and jumps in dimension 0 (rate-limited)."""

    def __init__(self):
        self.hello = {"n_obs_steps": 2, "n_action_steps": 4, "chunk_length": CHUNK, "action_dim": DIM}
        self.connected, self.next_id, self.pending = True, 0, []

    def connect(self, timeout=10.0):
        return self.hello

    def reset(self, seed=None):
        return 0

    def close(self):
        self.connected = False

    def _reply(self, rid, step):
        k = np.arange(CHUNK)
        actions = np.stack([0.8 * np.sin(0.7 * (step + k)), np.full(CHUNK, 1.5)], axis=1).astype(np.float32)
        return {"type": "result", "request_id": rid, "start_step": step, "actions": actions, "rtt_s": RTT}

    def infer(self, obs, step, noise=None, prefix=None):
        self.next_id += 1
        self.pending.append([self.next_id, step, 2])
        return self.next_id

    def poll(self, timeout=0.0):
        out = []
        for p in list(self.pending):
            p[2] -= 1
            if p[2] <= 0:
                self.pending.remove(p)
                out.append(self._reply(p[0], p[1]))
        return out

    def infer_blocking(self, obs, step, noise=None, timeout=10.0, prefix=None):
        self.next_id += 1
        return self._reply(self.next_id, step)


class Robot:
    control_period = PERIOD

    def __init__(self, clock):
        self.clock, self.frame, self.sent, self.holds, self.stops = clock, 0, [], 0, 0

    def get_observation(self):
        self.frame += 1
        return Observation({"agent_pos": np.full(3, 0.01 * self.frame, np.float32)}, self.clock(), self.frame)

    def send_action(self, a):
        self.sent.append(np.array(a, np.float64))

    def hold(self):
        self.holds += 1

    def stop(self):
        self.stops += 1

    def current_action(self):
        return self.sent[-1] if self.sent else np.zeros(DIM)


def run(ticks, telemetry=None):
    clock = Clock()
    robot = Robot(clock)
    limits = SafetyConfig([-1.0, -1.0], [1.0, 1.0], max_delta=0.3, action_mode="absolute", watchdog=False)
    runner = Runner(Client(), robot, limits, RunnerConfig(telemetry=telemetry, warmup_requests=0, probe_requests=1),
                    clock=clock, sleep=clock.sleep)
    out = runner.run(max_ticks=ticks)
    runner.close()
    return robot, runner, out


def test_the_log_and_the_recording_tell_what_the_robot_got(tmp_path):
    tel = Telemetry(rrd=tmp_path / "run.rrd", jsonl=tmp_path / "run.jsonl", flush_every=16)
    robot, runner, out = run(120, tel)
    tel.close()
    records = read_log(tmp_path / "run.jsonl")
    assert records[0]["event"] == "start" and records[-1]["event"] == "end"
    assert records[0]["join"] == "ensemble" and records[0]["period_s"] == PERIOD
    ticks = [r for r in records if r["event"] == "tick"]
    assert [r["tick"] for r in ticks] == list(range(120))
    commands = [r["command"] for r in ticks if "command" in r]
    assert len(commands) == len(robot.sent) > 100
    assert np.allclose(commands, robot.sent)  # exactly what reached the robot, after clipping and rate limit
    assert max(abs(c[1]) for c in commands) <= 1.0
    chunks = [r for r in records if r["event"] == "chunk"]
    assert len(chunks) == out["runner"]["chunks"] - 1 > 10  # every chunk after the start's first one
    assert all(r["rtt_ms"] == pytest.approx(RTT * 1e3) and r["late_ticks"] == 2 for r in chunks)
    assert all(r["overlap_ticks"] > 0 for r in chunks[1:])  # each joins the plan still queued
    kinds = [e[0] for r in records for e in r.get("events", [])]
    assert kinds.count("clipped") == out["safety"]["clipped"] > 0
    assert kinds.count("rate_limited") == out["safety"]["rate_limited"] > 0
    assert records[-1]["events"][-2:] == [["hold", "the run finished"], ["run_end", "the run finished"]]
    assert 0 < max(r["queue"] for r in ticks) < CHUNK  # a chunk arrives late_ticks into itself

    r = read_recording(tmp_path / "run.rrd")
    rows = r["/robot/command"].rows
    assert np.allclose([row["Scalars:scalars"] for row in rows], robot.sent)
    assert [row["Scalars:scalars"][0] for row in r["/runner/queue_depth"].rows] == [t["queue"] for t in ticks]
    assert len(r["/runner/chunks/rtt_ms"].rows) == len(chunks)
    texts = [row["TextLog:text"][0] for row in r["/safety/events"].rows]
    assert sum(t.startswith("clipped") for t in texts) == out["safety"]["clipped"]
    assert texts[-1] == "run_end: the run finished"
    assert r["/runner/queue_depth"].rows[-1]["time"] == pytest.approx(ticks[-1]["t"])


def test_the_robot_gets_the_same_commands_with_telemetry_as_without(tmp_path):
    plain, _, a = run(80)
    tel = Telemetry(jsonl=tmp_path / "t.jsonl")  # the log alone needs no rerun
    logged, _, b = run(80, tel)
    tel.close()
    assert len(plain.sent) == len(logged.sent) and np.array_equal(np.stack(plain.sent), np.stack(logged.sent))
    assert a["runner"] == b["runner"] and a["safety"] == b["safety"]


def test_a_second_run_continues_the_timeline_and_the_cost_is_small(tmp_path):
    tel = Telemetry(rrd=tmp_path / "two.rrd", jsonl=tmp_path / "two.jsonl")
    clock = Clock()
    robot = Robot(clock)
    limits = SafetyConfig([-1.0, -1.0], [1.0, 1.0], max_delta=0.3, action_mode="absolute", watchdog=False)
    runner = Runner(Client(), robot, limits, RunnerConfig(telemetry=tel), clock=clock, sleep=clock.sleep)
    for _ in range(2):
        runner.run(max_ticks=250)  # 2 x 5 s at 50 Hz
    runner.close()
    tel.close()
    records = read_log(tmp_path / "two.jsonl")
    starts = [r for r in records if r["event"] == "start"]
    assert [s["run"] for s in starts] == [0, 1] and starts[1]["tick"] == 250
    ticks = [r["tick"] for r in records if r["event"] == "tick"]
    assert ticks == list(range(500))
    assert all(math.isfinite(r["t"]) for r in records if "t" in r)
    # a guard against a gross regression on a shared machine (the loop's budget at 50 Hz is 20 ms); the
    # number in docs/viewer.md is measured by benchmarks/viz_cost.py on a real session
    assert tel.ticks == 500 and 0 < tel.ms_per_tick < 2.0


def test_nowhere_to_write_is_refused():
    with pytest.raises(ValueError, match="somewhere to write"):
        Telemetry()
