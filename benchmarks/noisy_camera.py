"""Train on demos recorded through the NOISY simulated depth camera and evaluate with the same noisy camera.

The scripted expert runs drawer-open; every step's depth comes from `SimulatedCamera` (DepthNoise below:
noise growing with depth squared, holes at depth edges, random dropout, 1 mm uint16 quantisation) and goes
into the `Recorder`, which makes the clouds with the shared depth -> cloud function and stores raw depth,
intrinsics and extrinsics beside them. Training uses the quickstart settings; the 50 evaluation episodes
run `MetaWorldEnv(camera_noise=...)`, whose camera applies the same noise model.

    MUJOCO_GL=egl python benchmarks/noisy_camera.py --out outputs/noisy_camera
    MUJOCO_GL=egl python benchmarks/noisy_camera.py --out /tmp/noisy_smoke --smoke   # 2 demos, a tiny policy
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from mamba_policy.real.recorder import Recorder
from mamba_policy.real.sources import DepthNoise, SimulatedCamera

TASK = "metaworld/drawer-open"
NOISE = DepthNoise(sigma_1m=0.002, edge_jump=0.02, edge_hole_prob=0.5, dropout=0.005, unit=0.001)
# --smoke: two demos, a tiny policy trained for two steps, one evaluation episode of 12 steps
SMOKE = ["train.demos=2", "train.max_steps=2", "train.batch_size=4", "train.threads=1", "train.progress=false",
         "policy.num_points=64", "policy.down_dims=[16,32,64]", "policy.diffusion_step_embed_dim=32",
         "policy.encoder_output_dim=16", "policy.state_mlp=[16,16]"]


def record(out: Path, demos: int, points: int, seed: int) -> tuple[Path, int]:
    from mamba_policy.collect import episode_seed
    from mamba_policy.sim.metaworld import MetaWorldEnv, ScriptedExpert

    env = MetaWorldEnv(TASK, points, camera_noise=NOISE, observe_point_cloud=False)
    expert = ScriptedExpert(TASK)
    source = SimulatedCamera(env, NOISE, seed=seed)
    rec = Recorder(out, source.config, {"task_id": TASK, "suite": "metaworld", "camera_noise": NOISE.to_dict(),
                                        "state": "tcp_center, rightEndEffector, leftEndEffector (xyz each)"},
                   overwrite=True)
    attempts = 0
    try:
        while rec.n_episodes < demos:
            obs, _ = env.reset(seed=episode_seed(seed, attempts))
            attempts += 1
            successes = 0
            while True:
                action = np.clip(expert(env.expert_state()), -1, 1)
                rec.add(source.read().depth, obs["agent_pos"], action, timestamp=env.steps * 0.0125 + 1e-3)
                obs, _, term, trunc, info = env.step(action)
                successes += int(info["success"])
                if term or trunc or successes >= 5:
                    break
            if successes >= 5:  # DP3's keep rule, as `collect`
                rec.end_episode()
            else:
                rec.discard_episode()
    finally:
        rec.close()
        env.close()
    return out, attempts


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="outputs/noisy_camera")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--smoke", action="store_true", help="2 demos, a tiny policy, 1 short episode: checks it runs")
    args = p.parse_args()
    from mamba_policy.evaluate import DiffusionChunkPolicy, rollout
    from mamba_policy.policies import load_policy
    from mamba_policy.train import load_run_config, train

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data = out / "demos_noisy.zarr"
    run = load_run_config(TASK, "mamba_policy_small", "quickstart", [f"train.seed={args.seed}", "train.eval_every=0", *(SMOKE if args.smoke else [])],
                          data=str(data))
    t0 = time.perf_counter()
    _, attempts = record(data, run.train.demos, run.policy.num_points, args.seed)
    t_rec = time.perf_counter() - t0
    summary = train(run, out / "run")
    policy = load_policy(Path(summary["checkpoint"]))
    env_kwargs = {"camera_noise": NOISE.to_dict()}
    if args.smoke:
        args.episodes, env_kwargs["episode_steps"] = 1, 12
    result, _ = rollout(DiffusionChunkPolicy(policy), TASK, args.episodes, envs=min(2, args.episodes),
                        seed=args.seed + 1000, num_points=run.policy.num_points, env_kwargs=env_kwargs,
                        progress=not args.smoke)
    agg = result.aggregated()
    report = {"task": TASK, "noise": NOISE.to_dict(), "demos": run.train.demos, "attempts": attempts,
              "record_seconds": t_rec, "train_seconds": summary["train_seconds"], "steps": summary["steps"],
              "success_rate": agg["success_rate"], "ci95": agg["ci95"], "episodes": agg["episodes"],
              "eval_seconds": result.seconds}
    (out / "report.json").write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
