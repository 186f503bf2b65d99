"""MetaWorld drawer-open episodes seen through the simulated depth camera (clean: quantisation only), with
the simulator's own clouds of the same frames, shared by the importer tests."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

TASK = "metaworld/drawer-open"
POINTS = 64
UNIT = 0.0001  # 0.1 mm depth unit: MetaWorld's corner2 sees the table at about 1 m


@dataclass
class SimEpisodes:
    camera: object  # the source's CameraConfig
    episodes: list  # dicts: depth (L, H, W) uint16, state, action, timestamp, sim_depth (float m), sim_cloud


@pytest.fixture(scope="session")
def sim_episodes() -> SimEpisodes:
    from mamba_policy.real.sources import DepthNoise, SimulatedCamera
    from mamba_policy.sim.metaworld import MetaWorldEnv, ScriptedExpert

    env = MetaWorldEnv(TASK, POINTS, seed=0)
    try:
        expert = ScriptedExpert(TASK)
        source = SimulatedCamera(env, DepthNoise.clean(UNIT), seed=0)
        episodes = []
        for seed, steps in ((1, 5), (2, 4)):
            obs, _ = env.reset(seed=seed)
            ep = {k: [] for k in ("depth", "state", "action", "timestamp", "sim_depth", "sim_cloud")}
            for t in range(steps):
                frame = source.read()
                action = np.clip(expert(env.expert_state()), -1, 1).astype(np.float32)
                ep["depth"].append(frame.depth)
                ep["sim_depth"].append(env.camera.render_depth(env.data))
                ep["sim_cloud"].append(obs["point_cloud"])
                ep["state"].append(obs["agent_pos"])
                ep["action"].append(action)
                ep["timestamp"].append(0.1 * (t + 1))
                obs, *_ = env.step(action)
            episodes.append({k: np.stack(v) for k, v in ep.items()})
        return SimEpisodes(source.config, episodes)
    finally:
        env.close()
