"""The scripted door expert: it opens the door, deterministically and smoothly; collect records which expert made
a file, the MPPI planner stays selectable by name, and bad names and settings fail before any episode runs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

pytest.importorskip("gymnasium_robotics")

from mamba_policy.collect import CollectSettings, collect_demos  # noqa: E402
from mamba_policy.data import ReplayBuffer  # noqa: E402
from mamba_policy.sim.adroit import AdroitEnv  # noqa: E402
from mamba_policy.sim.adroit_expert import (  # noqa: E402
    CONFIGS, EXPERTS, AdroitExpert, MPPIConfig, demo_attrs, expert_config, expert_name,
)
from mamba_policy.sim.adroit_scripted import DoorScript, DoorScriptConfig  # noqa: E402


@pytest.fixture(scope="module")
def door():
    env = AdroitEnv("adroit/door", num_points=64, observe_point_cloud=False, render_mode=None)
    yield env
    env.close()


def episode(env, expert, seed):
    env.reset(seed=seed)
    expert.reset(seed)
    actions, hinge = [], []
    while True:
        actions.append(expert())
        _, _, term, trunc, info = env.step(actions[-1])
        hinge.append(float(env.data.qpos[env.model.jnt_qposadr[expert.planner._hinge]]))
        if term or trunc:
            return np.stack(actions), np.array(hinge), bool(info["episode_success"])


def test_the_script_opens_the_door_the_same_way_twice_and_smoothly(door):
    expert = AdroitExpert(door, EXPERTS["door"]["script"])
    assert isinstance(expert.planner, DoorScript)
    results = [episode(door, expert, seed) for seed in (11, 12, 13)]
    assert sum(ok for _, _, ok in results) >= 2  # about 29 of 30 seeds open (docs/adroit.md)
    for actions, hinge, ok in results:
        assert actions.shape == (100, 28) and np.abs(actions).max() <= 1.0
        if ok:
            assert hinge[-1] >= 1.35 and hinge[:20].max() < 0.2  # opened by the hand, not at reset
        # smooth: the step-to-step change is a few per cent of the range, not the planner's ~10 %
        assert np.abs(np.diff(actions, axis=0)).mean() / 2 < 0.03
    again, _, _ = episode(door, expert, 11)
    assert np.array_equal(again, results[0][0])  # a function of the state: the same seed, the same actions


def test_the_script_follows_the_handle_through_its_phases(door):
    expert = AdroitExpert(door, EXPERTS["door"]["script"])
    door.reset(seed=5)
    expert.reset(5)
    seen = []
    for _ in range(100):
        door.step(expert())
        if not seen or seen[-1] != expert.planner.phase:
            seen.append(expert.planner.phase)
    assert seen[0] in ("pre", "reach") and seen[-1] == "release"
    assert [p for p in ("grasp", "turn", "pull") if p in seen] == ["grasp", "turn", "pull"]


def test_experts_by_name_and_what_a_file_records(hammer):
    assert isinstance(CONFIGS["door"], DoorScriptConfig)  # door's default
    assert isinstance(expert_config("adroit/door", "mppi"), MPPIConfig)
    assert expert_config("door", "") is CONFIGS["door"]
    with pytest.raises(ValueError, match="no expert 'rrt'.*mppi, script"):
        expert_config("adroit/door", "rrt")
    assert expert_name("door", EXPERTS["door"]["mppi"]) == "mppi"
    assert expert_name("door", dataclasses.replace(EXPERTS["door"]["mppi"], samples=8)) == "mppi:samples=8"
    noisy = expert_config("adroit/hammer", "script:execute_noise=0.1,strike_steps=7")
    assert (noisy.execute_noise, noisy.strike_steps) == (0.1, 7) and isinstance(noisy.strike_steps, int)
    assert expert_name("hammer", noisy) == "script:strike_steps=7,execute_noise=0.1"
    for bad, msg in [("script:gain", "not KEY=VALUE"), ("script:speed=2", "not KEY=VALUE"),
                     ("script:strike_steps=2.5", "must be an integer"), ("mppi:spread=range", "not a number"),
                     ("script:execute_noise=-1", "execute_noise must be a finite std")]:
        with pytest.raises(ValueError, match=msg):
            expert_config("adroit/hammer", bad)
    kept = [type("Kept", (), {"seconds": 0.5})()]
    script = demo_attrs(CollectSettings("adroit/door", points=32), kept)
    mppi = demo_attrs(CollectSettings("adroit/door", points=32, expert="mppi"), kept)
    assert script["expert_name"] == "script" and "scripted door controller" in script["expert"]
    assert script["expert_config"]["release_at"] == DoorScriptConfig().release_at
    assert mppi["expert_name"] == "mppi" and mppi["expert"].startswith("MPPI") and mppi["expert_config"]["samples"] == 32
    with pytest.raises(ValueError, match="scripted door expert cannot act in adroit/hammer"):
        AdroitExpert(hammer, DoorScriptConfig())


@pytest.mark.parametrize("bad", [{"gain": 0.0}, {"flex": 1.5}, {"latch_goal": 2.0}, {"release_at": 1.6},
                                 {"max_joint_step": -1.0}, {"hold_steps": -1}, {"max_joint_step": float("inf")},
                                 {"pre_offset": (0.0, float("nan"), 0.0)}])
def test_script_settings_are_checked(bad):
    with pytest.raises(ValueError):
        DoorScriptConfig(**bad)


def test_collect_writes_scripted_door_demos_and_refuses_unknown_experts(tmp_path):
    out = tmp_path / "door.zarr"
    summary = collect_demos("adroit/door", 2, out, points=64, seed=0, progress=False)
    buf = ReplayBuffer.load(out)
    assert summary.episodes == buf.n_episodes == 2 and buf.data["action"].shape == (200, 28)
    assert buf.attrs["expert_name"] == "script" and "release_at" in buf.attrs["expert_config"]
    with pytest.raises(ValueError, match="no expert 'mpc'"):
        collect_demos("adroit/door", 1, tmp_path / "x.zarr", points=64, expert="mpc", progress=False)
    with pytest.raises(ValueError, match="--expert chooses among the Adroit experts"):
        collect_demos("metaworld/reach", 1, tmp_path / "y.zarr", points=64, expert="script", progress=False)
    assert not (tmp_path / "x.zarr").exists() and not (tmp_path / "y.zarr").exists()


def test_the_expert_report_measures_the_named_expert():
    from mamba_policy.expert import expert_report

    report = expert_report("adroit/door", 3, seed=0, progress=False, expert="script")
    assert report["expert"] == "script" and report["episodes"] == 3 and 0 <= report["successes"] <= 3
    assert report["mean_abs_action_change"] < 0.06  # the planner's demos change by ~0.17 a step (docs/adroit.md)
    with pytest.raises(ValueError, match="no expert 'mpc'"):
        expert_report("adroit/door", 1, progress=False, expert="mpc")
    with pytest.raises(ValueError, match="--expert chooses among the Adroit experts"):
        expert_report("metaworld/reach", 1, progress=False, expert="script")


@pytest.fixture(scope="module")
def hammer():
    env = AdroitEnv("adroit/hammer", num_points=64, observe_point_cloud=False, render_mode=None)
    yield env
    env.close()


def test_the_hammer_script_lifts_the_hammer_and_drives_the_nail(hammer, door):
    from mamba_policy.sim.adroit_scripted import HammerScript, HammerScriptConfig

    assert isinstance(CONFIGS["hammer"], HammerScriptConfig)  # hammer's default
    expert = AdroitExpert(hammer, EXPERTS["hammer"]["script"])
    assert isinstance(expert.planner, HammerScript)
    nail = hammer.model.jnt_qposadr[expert.planner._nail_joint]
    oks = []
    for seed in (101, 102):
        hammer.reset(seed=seed)
        expert.reset(seed)
        z0, phases, actions = float(hammer.data.xpos[expert.planner._hammer][2]), set(), []
        lifted = False
        while True:
            actions.append(expert())
            _, _, term, trunc, info = hammer.step(actions[-1])
            phases.add(expert.planner.phase)
            lifted |= float(hammer.data.xpos[expert.planner._hammer][2]) > z0 + 0.1  # off the table, in the hand
            if term or trunc:
                break
        oks.append(info["episode_success"])
        assert lifted and {"grasp", "aim", "strike"} <= phases
        assert hammer.data.qpos[nail] > 0.05 or not info["episode_success"]  # the nail went in
        assert np.abs(np.diff(np.stack(actions), axis=0)).mean() / 2 < 0.03
    assert sum(oks) >= 1  # 89 of 100 collect seeds (docs/adroit.md)
    with pytest.raises(ValueError, match="scripted hammer expert cannot act in adroit/door"):
        AdroitExpert(door, HammerScriptConfig())
    with pytest.raises(ValueError):
        HammerScriptConfig(thumb=(0.5, 0.5, 0.5, 0.5, 1.5))


def test_the_direct_hammer_strike_has_no_aim_phase_and_drives_the_nail(hammer):
    from mamba_policy.sim.adroit_expert import describe

    assert CONFIGS["hammer"] is EXPERTS["hammer"]["direct"]  # hammer's default
    assert expert_name("hammer", CONFIGS["hammer"]) == "direct"
    assert "straight to 0.02 m past the nail head" in describe("hammer", CONFIGS["hammer"])
    assert "aim the head" in describe("hammer", EXPERTS["hammer"]["script"])
    expert = AdroitExpert(hammer, CONFIGS["hammer"])
    hammer.reset(seed=101)
    expert.reset(101)
    phases = []
    for _ in range(hammer.episode_steps):
        *_, info = hammer.step(expert())
        if not phases or phases[-1] != expert.planner.phase:
            phases.append(expert.planner.phase)
    assert phases == ["descend", "grasp", "strike"]  # one strike from the grasp to the end, no aiming
    assert info["episode_success"]  # 30 of 30 of seeds 100-129 (docs/adroit.md)


def test_dart_noise_with_a_script_stores_the_scripts_actions():
    from mamba_policy.sim.adroit_expert import DemoRunner

    settings = CollectSettings("adroit/door", points=32, observe_point_cloud=False, expert="script:execute_noise=0.1")
    runner, plain = DemoRunner(settings), DemoRunner(CollectSettings("adroit/door", points=32, observe_point_cloud=False))
    try:
        episode, clean = runner.run(7), plain.run(7)
        noisy = runner.executed
    finally:
        runner.close()
        plain.close()
    assert np.abs(noisy - episode.action).max() > 0.05  # executed = stored + noise (clipped)
    assert not np.allclose(episode.action, clean.action)  # the states differ, so do the script's answers
    attrs = demo_attrs(settings, [episode])
    assert attrs["expert_name"] == "script:execute_noise=0.1" and "noisy execution" in attrs["keep_rule"]
    assert "DART" in attrs["expert"] and attrs["expert_config"]["execute_noise"] == 0.1
