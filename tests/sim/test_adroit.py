"""The Adroit point-cloud envs (shapes, seeding, success rule) and the experts (MPPI, shooting) at a tiny size."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mamba_policy.sim import adroit, make_env
from mamba_policy.sim.adroit import AdroitEnv, env_factory, task_name
from mamba_policy.sim.adroit_expert import CONFIGS, AdroitExpert, MPPIConfig, ShootingConfig
from mamba_policy.tasks import get_task

TINY = MPPIConfig(samples=8, horizon=4, eval_points=2)


@pytest.fixture(scope="module")
def envs():
    made = {t: AdroitEnv(f"adroit/{t}", num_points=128) for t in adroit.TASKS}
    yield made
    for e in made.values():
        e.close()


def test_task_names_and_the_task_table_agree():
    assert task_name("adroit/pen") == "pen"
    with pytest.raises(ValueError, match="unknown Adroit task"):
        task_name("adroit/relocate")
    for name, t in adroit.TASKS.items():
        spec = get_task(f"adroit/{name}")
        assert (spec.state_dim, spec.action_dim, spec.episode_steps) == (adroit.STATE_DIM, t.action_dim,
                                                                         t.episode_steps)


@pytest.mark.parametrize("name,action_dim,full_dim", [("door", 28, 39), ("hammer", 26, 46), ("pen", 24, 45)])
def test_observations_match_the_spaces(envs, name, action_dim, full_dim):
    env = envs[name]
    obs, info = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    assert obs["point_cloud"].shape == (128, 3) and obs["agent_pos"].shape == (24,)
    assert obs["full_state"].shape == (full_dim,) and env.action_space.shape == (action_dim,)
    assert info["episode_success"] is False
    # agent_pos is the 24 hand joints: WRJ1 first, THJ0 last
    m = env.model
    for i, joint in ((0, "WRJ1"), (23, "THJ0")):
        assert obs["agent_pos"][i] == np.float32(env.data.qpos[m.jnt_qposadr[m.joint(joint).id]])
    pc = obs["point_cloud"]
    assert np.isfinite(pc).all() and env.crop.contains(pc).all()
    assert env.last_num_cropped > 500  # hand and objects, above the 128 sampled
    with pytest.raises(ValueError, match=f"{action_dim} values"):
        env.step(np.zeros(action_dim + 1))


def test_seeded_resets_reproduce_the_variation(envs):
    env = envs["door"]
    first, _ = env.reset(seed=7)
    env.step(env.action_space.sample())
    again, _ = env.reset(seed=7)
    other, _ = env.reset(seed=8)
    for key in ("point_cloud", "agent_pos", "full_state"):
        assert np.array_equal(first[key], again[key]), key
    # door's handle position (full_state[32:35]) is the variation
    assert np.linalg.norm(first["full_state"][32:35] - other["full_state"][32:35]) > 1e-3


def test_success_is_judged_on_the_last_two_steps():
    env = AdroitEnv("adroit/door", num_points=64, episode_steps=3, observe_point_cloud=False)
    try:
        env.reset(seed=0)
        hold = np.zeros(28)
        _, _, _, _, info = env.step(hold)
        assert info["success"] is False and info["episode_success"] is False
        hinge = env.suite.door_hinge_addrs
        env.data.qpos[hinge] = 1.5  # open the door by hand
        _, _, _, _, info = env.step(hold)
        assert info["success"] is True and info["episode_success"] is False  # not the last step yet
        _, _, terminated, truncated, info = env.step(hold)
        assert truncated and not terminated
        assert info["score"] == 1.0 and info["episode_success"] is True
        with pytest.raises(RuntimeError, match="episode is over"):
            env.step(hold)
    finally:
        env.close()


def test_a_dropped_pen_ends_the_episode_as_a_failure():
    env = AdroitEnv("adroit/pen", num_points=64, observe_point_cloud=False)
    try:
        env.reset(seed=0)
        m = env.model
        # the pen's slide joints live in a rotated frame: OBJTx moves it along world -z
        env.data.qpos[m.jnt_qposadr[m.joint("OBJTx").id]] = 0.2  # to z = 0.05, below the drop height
        _, _, terminated, truncated, info = env.step(np.zeros(24))
        assert terminated and not truncated and info["dropped"] and info["episode_success"] is False
    finally:
        env.close()


def test_factories_and_dispatch():
    env = env_factory("adroit/pen", num_points=32, observe_point_cloud=False)()
    try:
        assert env.reset(seed=0)[0]["agent_pos"].shape == (24,)
    finally:
        env.close()
    with pytest.raises(ValueError, match="unknown Adroit task"):
        env_factory("adroit/relocate")
    with pytest.raises(ValueError, match="no simulator"):
        make_env("dexart/laptop")


def test_mppi_expert_is_deterministic_and_reaches_for_the_handle():
    env = AdroitEnv("adroit/door", num_points=64, observe_point_cloud=False)
    try:
        runs = []
        for _ in range(2):
            expert = AdroitExpert(env, TINY)
            env.reset(seed=3)
            expert.reset(3)
            s = env.suite
            start = np.linalg.norm(env.data.site_xpos[s.grasp_site_id] - env.data.site_xpos[s.handle_site_id])
            actions = []
            for _ in range(12):
                a = expert()
                assert a.shape == (28,) and np.all(np.abs(a) <= 1.0)
                actions.append(a)
                env.step(a)
            end = np.linalg.norm(env.data.site_xpos[s.grasp_site_id] - env.data.site_xpos[s.handle_site_id])
            runs.append(np.stack(actions))
        assert np.array_equal(runs[0], runs[1])  # same seed, same plan
        assert end < start - 0.02  # the cost pulls the palm towards the handle
    finally:
        env.close()


def test_shooting_expert_knows_the_outcome_of_its_plan():
    """The pen plan is made on rollouts of the episode's own state: playing it back lands where it predicted."""
    import mujoco

    tiny = ShootingConfig(samples=6, knots=3, min_iterations=2, max_iterations=2)
    env = AdroitEnv("adroit/pen", num_points=64, observe_point_cloud=False, episode_steps=6)
    try:
        plans = []
        for _ in range(2):
            env.reset(seed=4)
            expert = AdroitExpert(env, tiny)
            expert.reset(4)
            planner = expert.planner
            assert planner.iterations == 2  # no success in 6 steps, so it runs to max_iterations
            actions = [expert() for _ in range(6)]
            for a in actions:
                *_, info = env.step(a)
            plans.append(np.stack(actions))
            state = np.empty(planner.nstate)
            mujoco.mj_getState(env.model, env.data, state, planner.spec)
            assert np.array_equal(state, planner.predicted_final_state)  # bit for bit, float32 actions included
            assert adroit.pen_orientation_similarity(env.suite) == pytest.approx(planner.predicted_cosine, abs=1e-12)
            assert info["episode_success"] == planner.predicted_success
        assert np.array_equal(plans[0], plans[1])  # same seed, same plan
        # piecewise linear between 3 knots: constant increments on each half of the episode
        step = np.diff(plans[0], axis=0)
        assert np.allclose(step[0], step[1], atol=1e-6) and np.allclose(step[3], step[4], atol=1e-6)
    finally:
        env.close()
    with pytest.raises(ValueError, match="pen only"):
        door = AdroitEnv("adroit/door", num_points=64, observe_point_cloud=False)
        try:
            AdroitExpert(door, tiny)
        finally:
            door.close()


def test_shooting_noise_seed_makes_the_search_independent_of_the_episode_seed():
    """noise_seed >= 0: every episode draws the same search noise, so the plan depends on the state only."""
    env = AdroitEnv("adroit/pen", num_points=64, observe_point_cloud=False, episode_steps=6)
    try:
        def plan(config, seed):
            env.reset(seed=4)  # the same state (and goal) every time; only the planner's seed changes
            expert = AdroitExpert(env, config)
            expert.reset(seed)
            return expert.planner.plan.copy()

        tiny = ShootingConfig(samples=6, knots=3, min_iterations=2, max_iterations=2)
        fixed = dataclasses.replace(tiny, noise_seed=0)
        assert not np.array_equal(plan(tiny, 4), plan(tiny, 5))  # the default: noise from the episode's seed
        assert np.array_equal(plan(fixed, 4), plan(fixed, 5))
        assert np.array_equal(plan(fixed, 4), plan(dataclasses.replace(tiny, noise_seed=0), 0))
        assert not np.array_equal(plan(fixed, 4), plan(dataclasses.replace(tiny, noise_seed=1), 4))
    finally:
        env.close()
    with pytest.raises(ValueError, match="noise_seed"):
        ShootingConfig(noise_seed=-2)


def test_replanning_shooting_keeps_its_past_and_still_knows_the_outcome():
    """replan_every > 0: the rest of the plan is searched again from the episode's state. The actions already
    taken stay, and the prediction made at the last replan is the episode's end, bit for bit."""
    import mujoco

    tiny = ShootingConfig(samples=6, knots=4, min_iterations=2, max_iterations=2, replan_every=3,
                          replan_iterations=2)
    env = AdroitEnv("adroit/pen", num_points=64, observe_point_cloud=False, episode_steps=8)
    try:
        env.reset(seed=4)
        expert = AdroitExpert(env, tiny)
        expert.reset(4)
        planner, first_plan, taken = expert.planner, expert.planner.plan.copy(), []
        for t in range(8):
            taken.append(expert())
            assert np.array_equal(planner.plan[: t + 1], np.stack(taken))  # the past is never rewritten
            *_, info = env.step(taken[-1])
        assert np.array_equal(np.stack(taken)[:3], first_plan[:3].astype(np.float32))  # before the first replan
        state = np.empty(planner.nstate)
        mujoco.mj_getState(env.model, env.data, state, planner.spec)
        assert np.array_equal(state, planner.predicted_final_state)
        assert info["episode_success"] == planner.predicted_success
    finally:
        env.close()
    with pytest.raises(ValueError, match="replan_every"):
        ShootingConfig(replan_every=-1)


def test_mppi_settings_are_checked():
    with pytest.raises(ValueError, match="eval_points"):
        MPPIConfig(horizon=2, eval_points=3)
    with pytest.raises(ValueError, match="bad MPPI"):
        MPPIConfig(samples=1)
    with pytest.raises(ValueError, match="max_iterations"):
        ShootingConfig(min_iterations=5, max_iterations=4)
    assert set(CONFIGS) == set(adroit.TASKS)


def test_collect_and_expert_report_run_a_tiny_adroit_episode(tmp_path, monkeypatch):
    from mamba_policy import collect
    from mamba_policy.expert import expert_report
    from mamba_policy.sim import adroit_expert

    monkeypatch.setitem(adroit.TASKS, "door", dataclasses.replace(adroit.TASKS["door"], episode_steps=3))
    monkeypatch.setitem(adroit_expert.CONFIGS, "door", TINY)
    report = expert_report("adroit/door", episodes=1, progress=False)
    assert report["episodes"] == 1 and report["successes"] == 0  # 3 steps cannot open the door
    assert report["per_episode"][0]["steps"] == 3
    with pytest.raises(collect.CollectError, match="success at the end"):
        collect.collect_demos("adroit/door", 1, tmp_path / "d.zarr", max_attempts=1, progress=False)
    # the attributes an Adroit file would get
    runner = collect.EpisodeRunner(collect.CollectSettings("adroit/door", points=64))
    try:
        ep = runner.run(5)
    finally:
        runner.close()
    assert ep.point_cloud.shape == (3, 64, 3) and ep.state.shape == (3, 24) and ep.action.shape == (3, 28)
    attrs = collect.dataset_attrs(runner.settings, [ep], 2, 0)
    assert attrs["suite"] == "adroit" and attrs["expert_success_rate"] == 0.5
    assert adroit.env_kwargs_from_attrs(attrs)["crop"] == adroit.DEFAULT_CROP
