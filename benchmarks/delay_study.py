"""How a chunk join copes with delay, without a wall clock: a chunk requested at tick t (from the
observation of tick t) becomes usable at tick t + d.

The loop mirrors the runner's schedule: ask when ``d + 1`` ticks of the chunk's execution horizon remain,
drop the ticks that passed in flight, then join the new chunk into the queue by replacement, temporal
ensembling (the runner's default), or hard inpainting of the committed actions (the server's sampler) and
replacement. Policy time does not count, so this isolates what the delay does to the policy's closed loop
from what the machine does to the runner; `robot_eval.py --mode simrobot` measures both together.

    python benchmarks/delay_study.py CKPT --delays 1 2 4 --joins replace ensemble inpaint --episodes 15
    python benchmarks/delay_study.py --smoke    # a tiny untrained policy, one 12-step episode per cell
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from mamba_policy.deploy.runner import age_weights


def episode(env, sampler, c, seed: int, d: int, join: str, ensemble_chunks: int = 3, decay: float = 0.5):
    """One seeded episode; (success, steps)."""
    obs, _ = env.reset(seed=seed)
    gen = torch.Generator().manual_seed(seed)
    history, queue, predictions = [obs, obs], {}, {}
    pending, chunk_start, tick, success, done = None, None, 0, False, False
    while not done:
        if pending is not None and tick >= pending[0]:
            _, start, actions = pending
            pending, chunk_start = None, start
            new = {start + i: a for i, a in enumerate(actions) if start + i >= tick}
            if join == "ensemble":
                for t, a in new.items():
                    predictions.setdefault(t, []).append(a)
                queue = {t: age_weights(len(p[-ensemble_chunks:]), decay) @ np.stack(p[-ensemble_chunks:])
                         for t, p in predictions.items() if t in new}
                predictions = {t: p for t, p in predictions.items() if t in new}
            else:
                queue = new
        remaining = sum(1 for t in queue if chunk_start is not None and tick <= t < chunk_start + c.n_action_steps)
        if pending is None and (chunk_start is None or remaining <= d + 1):
            batch = {k: torch.from_numpy(np.stack([h[k] for h in history[-c.n_obs_steps:]]).astype(np.float32))[None]
                     for k in ("point_cloud", "agent_pos")}
            known = mask = None
            if join == "inpaint" and chunk_start is not None:  # the ticks the old chunk runs while this one computes
                known = torch.zeros(1, c.horizon, c.action_dim)
                mask = torch.zeros(1, c.horizon, dtype=torch.bool)
                for j in range(c.horizon):
                    t = tick - c.n_obs_steps + 1 + j
                    if tick <= t < tick + d and t in queue:
                        known[0, j], mask[0, j] = torch.from_numpy(np.asarray(queue[t], np.float32)), True
            noise = torch.randn((1, c.horizon, c.action_dim), generator=gen)
            traj = sampler.predict_trajectory(batch, noise=noise, known=known, mask=mask)[0, c.n_obs_steps - 1:]
            pending = (tick + d, tick, traj.numpy())
            if chunk_start is None:  # the first chunk is fetched with the robot still, as the runner does
                queue, chunk_start, pending = {tick + i: a for i, a in enumerate(traj.numpy())}, tick, None
                predictions = {t: [a] for t, a in queue.items()}
        action = queue.pop(tick, np.zeros(c.action_dim, np.float32))
        obs, _, terminated, truncated, info = env.step(action)
        success = success or bool(info.get("success"))
        done = terminated or truncated
        history.append(obs)
        tick += 1
    return success, tick


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint", nargs="?")
    p.add_argument("--delays", type=int, nargs="+", default=[1, 2, 4], help="ticks from request to use")
    p.add_argument("--joins", nargs="+", default=["replace", "ensemble", "inpaint"],
                   choices=("replace", "ensemble", "inpaint"))
    p.add_argument("--episodes", type=int, default=15)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--inference", default="openvino", help="torch, onnx or openvino (default openvino)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--smoke", action="store_true",
                   help="no checkpoint: a tiny untrained policy, torch inference, 1 episode of 12 steps per cell")
    args = p.parse_args()
    if not (args.smoke or args.checkpoint):
        p.error("give a checkpoint or --smoke")
    from mamba_policy.deploy.fast import make_sampler
    from mamba_policy.evaluate import eval_seed, wilson_interval
    from mamba_policy.policies import load_policy
    from mamba_policy.sim import make_env

    env_kwargs = {}
    if args.smoke:
        from smoke import EPISODE_STEPS, tiny_policy

        policy, args.inference, args.threads, args.episodes = tiny_policy(), "torch", 1, 1
        env_kwargs["episode_steps"] = EPISODE_STEPS
    else:
        policy = load_policy(args.checkpoint).eval()
    torch.set_num_threads(args.threads)
    c = policy.config
    sampler = make_sampler(policy, args.inference, threads=args.threads)
    env = make_env(c.task, num_points=c.num_points, terminate_on_success=True, **env_kwargs)
    rows = []
    try:
        for d in args.delays:
            for join in args.joins:
                runs = [episode(env, sampler, c, eval_seed(args.seed, e), d, join) for e in range(args.episodes)]
                ok = sum(r[0] for r in runs)
                rows.append({"delay_ticks": d, "join": join, "success": ok / len(runs),
                             "ci95": list(wilson_interval(ok, len(runs))),
                             "steps_mean": float(np.mean([r[1] for r in runs])), "episodes": len(runs)})
                print(json.dumps(rows[-1]), flush=True)
    finally:
        env.close()
    print("| delay (ticks) | join | success | 95 % interval | mean episode steps |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['delay_ticks']} | {r['join']} | {r['success']:.0%} | {r['ci95'][0]:.0%}-{r['ci95'][1]:.0%} | "
              f"{r['steps_mean']:.0f} |")


if __name__ == "__main__":
    main()
