"""What the viewer costs: writing one 200-step MetaWorld evaluation episode, and the runner's telemetry per tick
over a 10 s session; the numbers docs/viewer.md quotes. Also writes the recordings its pictures show.

    python benchmarks/viz_cost.py CKPT --out /tmp/viz [--hz 10] [--seconds 10]
    python benchmarks/viz_cost.py --smoke --out /tmp/viz_smoke   # a tiny untrained checkpoint, 1 s: checks the script

1. a Recorder run: MetaWorld drawer-open through its simulated depth camera, the scripted expert acting,
   recorded as real data (``OUT/recorded.zarr``, shown by ``mamba-policy view``);
2. one evaluation episode of 200 steps (a constant action that never succeeds, so the episode runs to its
   end) recorded by ``RolloutRecorder``: the seconds spent writing it (opening the file, its hooks, closing
   it), and apart from them the one-off import of rerun in a fresh process;
3. CKPT served in-process to a ``SimRobot`` at ``--hz`` for ``--seconds`` of wall-clock time through the
   ``Runner`` with ``Telemetry`` (rerun file + JSONL log): the telemetry's own milliseconds per tick.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

TASK = "metaworld/drawer-open"


def record(out: Path, steps: int = 60) -> Path:
    """A real Recorder session over the simulator's depth camera, the expert driving."""
    from mamba_policy.real.recorder import Recorder
    from mamba_policy.real.sources import DepthNoise, SimulatedCamera
    from mamba_policy.sim.metaworld import MetaWorldEnv, ScriptedExpert

    env = MetaWorldEnv(TASK, 512, seed=0)
    try:
        expert = ScriptedExpert(TASK)
        obs, _ = env.reset(seed=1)
        source = SimulatedCamera(env, DepthNoise.clean(0.0001), seed=0)
        with Recorder(out, source.config, {"task_id": TASK, "control_hz": 80.0}, overwrite=True) as rec:
            for _ in range(steps):
                frame = source.read()
                action = np.clip(expert(env.expert_state()), -1, 1).astype(np.float32)
                rec.add(frame.depth, obs["agent_pos"], action, frame.timestamp)
                obs, *_ = env.step(action)
            rec.end_episode()
    finally:
        env.close()
    return out


class _Timed:
    """Wraps a RolloutRecorder and adds up the seconds its hooks take."""

    def __init__(self, inner) -> None:
        self.inner, self.spent = inner, 0.0

    def chunk(self, *a) -> None:
        t = time.perf_counter()
        self.inner.chunk(*a)
        self.spent += time.perf_counter() - t

    def episode_end(self, record) -> None:
        t = time.perf_counter()
        self.inner.episode_end(record)
        self.spent += time.perf_counter() - t


def rollout_cost(out: Path, episode_steps: int | None = None) -> dict:
    from mamba_policy.evaluate import ConstantChunkPolicy, rollout

    t = time.perf_counter()  # paid once per process, by the first recording (rerun, its layouts, colour maps)
    import matplotlib.colors  # noqa: F401
    import rerun.blueprint  # noqa: F401

    from mamba_policy.viz.rollout import RolloutRecorder

    imports = time.perf_counter() - t
    t = time.perf_counter()
    rec = _Timed(RolloutRecorder(out, TASK, n_obs_steps=2))
    opened = time.perf_counter() - t
    result, _ = rollout(ConstantChunkPolicy(np.array([0.0, 0.3, 0.0, -1.0], np.float32)), TASK, 1, progress=False,
                        viewer=rec, env_kwargs={"episode_steps": episode_steps} if episode_steps else None)
    t = time.perf_counter()
    rec.inner.close()
    spent = opened + rec.spent + time.perf_counter() - t
    return {"episode_steps": result.per_episode[0]["steps"], "write_seconds": round(spent, 3),
            "first_import_seconds": round(imports, 3),
            "rollout_seconds": round(result.seconds, 2), "file_mb": round(out.stat().st_size / 2**20, 2)}


def runner_cost(checkpoint: str, out: Path, hz: float, seconds: float) -> dict:
    from mamba_policy.deploy.runner import Runner, RunnerConfig
    from mamba_policy.deploy.server import InProcessClient, PolicyService
    from mamba_policy.deploy.sim_robot import SimRobot
    from mamba_policy.policies import load_policy
    from mamba_policy.viz.telemetry import Telemetry

    policy = load_policy(checkpoint).eval()
    service = PolicyService(policy, checkpoint=checkpoint)
    robot = SimRobot(TASK, control_hz=hz, num_points=policy.config.num_points, render_mode=None,
                     terminate_on_success=False)
    tel = Telemetry(rrd=out, jsonl=out.with_suffix(".jsonl"))
    client = InProcessClient(service)
    try:
        client.connect()
        runner = Runner(client, robot, robot.safety_config(0.5), RunnerConfig(seed=0, telemetry=tel))
        robot.reset(seed=0)
        runner.start()
        robot.resync()
        t = time.monotonic()
        summary = runner.run(max_ticks=int(round(seconds * hz)), start=False)
        wall = time.monotonic() - t
        runner.close()
    finally:
        tel.close()
        robot.close()
        service.close()
    return {"hz": hz, "ticks": tel.ticks, "wall_seconds": round(wall, 2), "telemetry_ms_per_tick": round(tel.ms_per_tick, 4),
            "chunks": summary["runner"].get("chunks"), "success": robot.success,
            "safety": summary["safety"]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("checkpoint", nargs="?", help="a MetaWorld drawer-open checkpoint for the runner session")
    p.add_argument("--out", required=True, help="folder for the recordings")
    p.add_argument("--hz", type=float, default=10.0)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--smoke", action="store_true", help="a tiny untrained checkpoint, a short recording, episode and "
                   "session: checks the script runs (its numbers mean nothing)")
    a = p.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    if a.smoke:
        from smoke import one_thread, tiny_checkpoint  # benchmarks/smoke.py, beside this script

        one_thread()
        a.checkpoint, a.seconds = str(tiny_checkpoint(out / "tiny_ckpt")), 1.0
    elif not a.checkpoint:
        p.error("give a checkpoint or --smoke")
    record(out / "recorded.zarr", steps=8 if a.smoke else 60)
    result = {"rollout": rollout_cost(out / "rollout.rrd", 12 if a.smoke else None),
              "runner": runner_cost(a.checkpoint, out / "runner.rrd", a.hz, a.seconds)}
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
