"""The MetaWorld point-cloud env: task list, spaces, seeding, success, rendering, geometry, vectorization."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from mamba_policy.sim.metaworld import (
    DEFAULT_CROP,
    MetaWorldEnv,
    ScriptedExpert,
    crop_for,
    env_factory,
    task_name,
)
from mamba_policy.sim.pointcloud import depth_to_world, pixel_rays
from mamba_policy.tasks import METAWORLD_TASKS, get_task


@pytest.fixture(scope="module")
def env():
    e = MetaWorldEnv("metaworld/assembly", num_points=256, seed=0)
    yield e
    e.close()


def test_task_table_matches_metaworld():
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    assert list(METAWORLD_TASKS) == [name.removesuffix("-v3") for name in ALL_V3_ENVIRONMENTS]
    assert len(METAWORLD_TASKS) == 50
    spec = get_task("metaworld/stick-pull")
    assert (spec.state_dim, spec.action_dim, spec.episode_steps) == (9, 4, 200)


def test_task_names_are_checked():
    assert task_name("metaworld/pick-out-of-hole") == "pick-out-of-hole"
    with pytest.raises(ValueError, match="Did you mean: metaworld/stick-push"):
        task_name("metaworld/stick-pus")
    assert crop_for("metaworld/assembly") == DEFAULT_CROP
    assert crop_for("metaworld/hand-insert").low[2] > 0.05  # that scene's table top is at z = 0.05


def test_observations_match_the_spaces(env):
    obs, info = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    assert obs["point_cloud"].shape == (256, 3) and obs["agent_pos"].shape == (9,)
    assert obs["full_state"].shape == (39,) and env.action_space.shape == (4,)
    assert info["episode_success"] is False
    # agent_pos = tool-centre point, right pad, left pad: the TCP is midway between the pads,
    # and the hand in full_state[0:3] is where the TCP is, to within the finger length.
    tcp, right, left = obs["agent_pos"].reshape(3, 3)
    assert np.allclose(tcp, (right + left) / 2, atol=1e-6)
    assert np.linalg.norm(tcp - obs["full_state"][:3]) < 0.06
    pc = obs["point_cloud"]
    assert np.isfinite(pc).all() and env.crop.contains(pc).all()
    assert env.last_num_cropped > 1000  # arm and objects, well above the 256 sampled


def test_seeded_resets_reproduce_the_variation_and_unseeded_ones_change_it(env):
    first, _ = env.reset(seed=7)
    for _ in range(3):
        env.step(env.action_space.sample())
    env.reset()  # history must not matter
    again, _ = env.reset(seed=7)
    fresh_env = MetaWorldEnv("metaworld/assembly", num_points=256)
    try:
        fresh, _ = fresh_env.reset(seed=7)
    finally:
        fresh_env.close()
    for obs in (again, fresh):
        for key in ("point_cloud", "agent_pos", "full_state"):
            assert np.array_equal(first[key], obs[key]), key
    other, _ = env.reset(seed=8)
    nxt, _ = env.reset()
    # assembly randomises the peg, i.e. the goal (full_state[36:39]); the nut starts in the same place
    goals = [o["full_state"][36:39] for o in (first, other, nxt)]
    assert np.linalg.norm(goals[0] - goals[1]) > 1e-3
    assert np.linalg.norm(goals[1] - goals[2]) > 1e-3


def test_expert_succeeds_and_success_is_sticky(env):
    expert = ScriptedExpert("metaworld/assembly")
    env.reset(seed=3)
    successes, info = 0, {}
    for _ in range(200):
        _, _, terminated, truncated, info = env.step(expert(env.expert_state()))
        successes += info["success"]
        if successes >= 3:
            break
    assert successes >= 3 and info["episode_success"] is True
    assert not terminated and not truncated


def test_truncation_termination_and_bad_actions():
    e = MetaWorldEnv("metaworld/reach", num_points=64, episode_steps=5, seed=0)
    try:
        e.reset(seed=0)
        flags = [e.step(np.zeros(4))[3] for _ in range(5)]
        assert flags == [False] * 4 + [True]
        with pytest.raises(RuntimeError, match="call reset"):
            e.step(np.zeros(4))
        e.reset(seed=0)
        with pytest.raises(ValueError, match="4 values"):
            e.step(np.zeros(3))
        with pytest.raises(ValueError, match="NaN"):
            e.step(np.array([0.0, np.nan, 0.0, 0.0]))
    finally:
        e.close()
    # terminate_on_success ends the episode at the first success
    e = MetaWorldEnv("metaworld/reach", num_points=64, seed=0, terminate_on_success=True)
    expert = ScriptedExpert("metaworld/reach")
    try:
        e.reset(seed=0)
        for _ in range(200):
            _, _, terminated, truncated, info = e.step(expert(e.expert_state()))
            if terminated or truncated:
                break
        assert terminated and info["success"] and e.steps < 200
    finally:
        e.close()


def test_render_gives_an_upright_colour_frame(env):
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (256, 256, 3) and frame.dtype == np.uint8
    assert frame.std() > 20  # not a blank image
    # upright: the grey floor/wall background is at the top, the brown table at the bottom
    top, bottom = frame[:40].astype(float), frame[-40:].astype(float)
    assert bottom[..., 0].mean() - bottom[..., 2].mean() > top[..., 0].mean() - top[..., 2].mean()


def test_rgb_point_clouds_have_six_channels():
    e = MetaWorldEnv("metaworld/reach", num_points=128, use_rgb=True, seed=0)
    try:
        obs, _ = e.reset(seed=0)
    finally:
        e.close()
    assert obs["point_cloud"].shape == (128, 6)
    assert obs["point_cloud"][:, 3:].max() > 50 and obs["point_cloud"][:, 3:].max() <= 255


def test_corner2_points_agree_with_mj_ray(env):
    env.reset(seed=2)
    model, data = env.model, env.data
    cam = env.camera
    depth = cam.render_depth(data)
    cid = cam.cam_id
    pts = depth_to_world(depth, model.cam_fovy[cid], data.cam_xpos[cid], data.cam_xmat[cid])
    rays = pixel_rays(*depth.shape, model.cam_fovy[cid]) @ data.cam_xmat[cid].reshape(3, 3).T
    visible_groups = np.array([1, 1, 1, 0, 0, 0], dtype=np.uint8)  # what the renderer draws
    errors = []
    for i in np.random.default_rng(0).choice(depth.size, size=300, replace=False):
        d = rays[i] / np.linalg.norm(rays[i])
        dist = mujoco.mj_ray(model, data, data.cam_xpos[cid], d, visible_groups, 1, -1, np.zeros(1, np.int32))
        if dist > 0 and dist < 5:
            errors.append(np.linalg.norm(data.cam_xpos[cid] + dist * d - pts[i]))
    assert len(errors) > 100
    assert np.median(errors) < 2e-3


@pytest.mark.slow
def test_env_factory_works_in_gymnasium_async_vector_env():
    import gymnasium as gym

    fns = [env_factory("metaworld/reach", num_points=64) for _ in range(2)]
    vec = gym.vector.AsyncVectorEnv(fns, context="spawn")
    try:
        obs, _ = vec.reset(seed=[11, 12])
        assert obs["point_cloud"].shape == (2, 64, 3) and obs["agent_pos"].shape == (2, 9)
        obs2, reward, terminated, truncated, info = vec.step(np.zeros((2, 4), np.float32))
        assert reward.shape == (2,) and "episode_success" in info
    finally:
        vec.close()
    single = MetaWorldEnv("metaworld/reach", num_points=64)
    try:
        ref, _ = single.reset(seed=12)
    finally:
        single.close()
    assert np.array_equal(obs["point_cloud"][1], ref["point_cloud"])


def test_passes_gymnasium_env_checker():
    from gymnasium.utils.env_checker import check_env

    e = MetaWorldEnv("metaworld/reach", num_points=64)
    try:
        with pytest.warns() as record:
            check_env(e, skip_render_check=False)
    finally:
        e.close()
    # Unbounded Box spaces (as MetaWorld's own) and the lack of a registry spec are all it may remark on.
    others = [str(w.message) for w in record]
    others = [m for m in others if "infinity" not in m and "spec" not in m]
    assert others == []
