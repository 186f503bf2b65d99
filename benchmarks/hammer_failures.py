"""Where a hammer episode fails: the grasp, the aim, or the blow.

Hammer succeeds when the nail is driven within 1 cm of its goal. A policy (or an expert variant) can fail
by not lifting the hammer, by bringing the head to the wrong place, or by reaching the nail without driving
it. This rolls episodes out and measures each: the hammer's lift, the head's closest approach to the nail
head, and where the head sat relative to the nail over the last 30 steps (along the nail's axis, negative
= behind its head; and across it). For the scripted expert's variants it also records the first aim phase:
its length and the head's distance from the aim point at each of its steps (the JSON's per-episode rows).

    python benchmarks/hammer_failures.py --checkpoint RUN/checkpoints/last --episodes 5
    python benchmarks/hammer_failures.py --expert script script:strike_gain=0.3,strike_steps=30 \\
        --episodes 30 --noise 0 0.1 --json hammer_variants.json
    python benchmarks/hammer_failures.py --smoke        # 2 short episodes of the script and a constant policy
"""

from __future__ import annotations

import argparse
import json
import time
from collections import deque

import numpy as np

from mamba_policy.evaluate import eval_seed

TAIL = 30  # steps at the episode's end over which the head's place is averaged


class Probe:
    """Measures one hammer episode from the env's simulator state, step by step."""

    def __init__(self, env) -> None:
        m = env.suite.model
        self.env, self.d = env, env.suite.data
        self.hammer = m.body("Object").id
        self.tool, self.nail = m.site("tool").id, m.site("S_target").id
        self.axis_joint = m.joint("nail_dir").id

    def start(self) -> None:
        self.z0, self.lift, self.closest, self.places = float(self.d.xpos[self.hammer][2]), 0.0, np.inf, []

    def step(self) -> None:
        d = self.d
        v = d.site_xpos[self.tool] - d.site_xpos[self.nail]
        axis = d.xaxis[self.axis_joint]
        along = float(v @ axis)
        self.places.append((along, float(np.linalg.norm(v - along * axis))))
        self.lift = max(self.lift, float(d.xpos[self.hammer][2]) - self.z0)
        self.closest = min(self.closest, float(np.linalg.norm(v)))

    def distance_to_aim(self, back: float) -> float:
        """The head's distance from the scripts' aim point, `back` m short of the nail head on its axis."""
        d = self.d
        aim = d.site_xpos[self.nail] - back * d.xaxis[self.axis_joint]
        return float(np.linalg.norm(d.site_xpos[self.tool] - aim))

    def result(self, success: bool) -> dict:
        along, across = np.mean(self.places[-TAIL:], axis=0)
        return {"success": bool(success), "lift_m": self.lift, "closest_m": self.closest,
                "end_along_m": float(along), "end_across_m": float(across)}


def summary(episodes: list[dict]) -> dict:
    n = len(episodes)
    return {"episodes": n, "success": sum(e["success"] for e in episodes),
            "lifted": sum(e["lift_m"] > 0.05 for e in episodes),  # 5 cm: carried, not knocked
            "reached_nail": sum(e["closest_m"] < 0.02 for e in episodes),
            "median_closest_m": float(np.median([e["closest_m"] for e in episodes])),
            "median_end_along_m": float(np.median([e["end_along_m"] for e in episodes])),
            "median_end_across_m": float(np.median([e["end_across_m"] for e in episodes]))}


def run_policy(policy, episodes: int, seed: int, episode_steps: int | None) -> dict:
    """Episodes of a chunk policy (``evaluate.ChunkPolicy``) on the evaluation seeds of `seed`."""
    import torch

    from mamba_policy.sim.adroit import AdroitEnv

    env = AdroitEnv("adroit/hammer", episode_steps=episode_steps)
    probe, out = Probe(env), []
    try:
        for i in range(episodes):
            s = eval_seed(seed, i)
            obs, _ = env.reset(seed=s)
            probe.start()
            history = deque([obs] * policy.n_obs_steps, maxlen=policy.n_obs_steps)
            gen, done, info = torch.Generator().manual_seed(s), False, {}
            while not done:
                seen = {k: np.stack([h[k] for h in history])[None] for k in ("point_cloud", "agent_pos")}
                for action in policy.act(seen, [gen])[0]:
                    obs, _, term, trunc, info = env.step(action)
                    history.append(obs)
                    probe.step()
                    if term or trunc:
                        done = True
                        break
            out.append({"seed": s, **probe.result(info["episode_success"])})
    finally:
        env.close()
    return {"summary": summary(out), "per_episode": out}


def run_expert(spec: str, noise: float, episodes: int, episode_steps: int | None) -> dict:
    """Episodes of a hammer expert (``collect --expert`` syntax), executing its action plus N(0, noise^2)."""
    from mamba_policy.sim.adroit import AdroitEnv
    from mamba_policy.sim.adroit_expert import AdroitExpert, expert_config

    env = AdroitEnv("adroit/hammer", observe_point_cloud=False, render_mode=None, episode_steps=episode_steps)
    expert, probe, out = AdroitExpert(env, expert_config("hammer", spec)), Probe(env), []
    try:
        for i in range(episodes):
            s = 100 + i  # seeds apart from collect's (0, 1, ...) and the evaluation seeds
            env.reset(seed=s)
            expert.reset(s)
            probe.start()
            rng = np.random.default_rng(np.random.SeedSequence([s, 0x4A44]))
            aim_steps, aiming_done, done, info, aim_cm = 0, False, False, {}, []
            while not done:
                action = expert()
                phase = getattr(expert.planner, "phase", "")
                aiming_done |= phase == "strike"
                if phase == "aim" and not aiming_done:
                    aim_steps += 1
                    aim_cm.append(round(100 * probe.distance_to_aim(expert.config.back), 1))
                if noise:
                    action = np.clip(action + noise * rng.standard_normal(action.shape), -1, 1).astype(np.float32)
                _, _, term, trunc, info = env.step(action)
                probe.step()
                done = term or trunc
            out.append({"seed": s, "first_aim_steps": aim_steps, "first_aim_distance_cm": aim_cm,
                        **probe.result(info["episode_success"])})
    finally:
        env.close()
    res = summary(out)
    res["median_first_aim_steps"] = float(np.median([e["first_aim_steps"] for e in out]))
    return {"summary": res, "per_episode": out}


def markdown(rows: list[dict]) -> str:
    lines = ["| what | noise | success | lifted | head within 2 cm of the nail | closest (median) | "
             "last 30 steps: along / across the nail (median) | first aim, steps |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        s = r["summary"]
        aim = f"{s['median_first_aim_steps']:.0f}" if "median_first_aim_steps" in s else "-"
        lines.append(f"| {r['name']} | {r.get('noise', '-')} | {s['success']}/{s['episodes']} | {s['lifted']} | "
                     f"{s['reached_nail']} | {100 * s['median_closest_m']:.1f} cm | "
                     f"{100 * s['median_end_along_m']:+.1f} / {100 * s['median_end_across_m']:.1f} cm | {aim} |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", nargs="*", default=[], help="policy checkpoints to roll out")
    p.add_argument("--expert", nargs="*", default=[], help="hammer experts, as collect --expert takes them")
    p.add_argument("--noise", nargs="+", type=float, default=[0.0], help="experts: executed-action noise stds")
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--seed", type=int, default=0, help="policies: evaluation seed base (as mamba-policy eval)")
    p.add_argument("--json")
    p.add_argument("--smoke", action="store_true", help="2 episodes of 30 steps: the script and a constant policy")
    a = p.parse_args()
    steps = None
    if a.smoke:
        from mamba_policy.evaluate import ConstantChunkPolicy

        steps, a.episodes, a.expert = 30, 2, a.expert or ["script"]
    t0, rows = time.perf_counter(), []
    for spec in a.expert:
        for sigma in a.noise:
            rows.append({"name": spec, "noise": sigma, **run_expert(spec, sigma, a.episodes, steps)})
    for ck in a.checkpoint:
        from mamba_policy.evaluate import LearnedChunkPolicy
        from mamba_policy.policies import load_policy

        rows.append({"name": ck, **run_policy(LearnedChunkPolicy(load_policy(ck)), a.episodes, a.seed, steps)})
    if a.smoke:
        rows.append({"name": "constant zero action", **run_policy(ConstantChunkPolicy(np.zeros(26, np.float32)),
                                                                 a.episodes, a.seed, steps)})
    print(markdown(rows))
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"rows": rows, "seconds": time.perf_counter() - t0}, f, indent=2)


if __name__ == "__main__":
    main()
