"""The suite registry: every task has a suite, lookups and their errors, availability, and laziness."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import pytest

from mamba_policy.sim.suites import SUITES, Suite, get_suite
from mamba_policy.tasks import TASKS


def test_every_task_resolves_to_its_suite():
    assert {spec.suite for spec in TASKS.values()} == set(SUITES)
    for task_id, spec in TASKS.items():
        suite = get_suite(task_id)
        assert suite.name == spec.suite and suite is get_suite(spec.suite)
        assert task_id in suite.tasks
    assert sum(len(s.tasks) for s in SUITES.values()) == len(TASKS)


def test_unknown_suites_name_the_supported_ones():
    with pytest.raises(ValueError, match="no simulator for task 'dexart/laptop' yet; supported suites: metaworld, adroit"):
        get_suite("dexart/laptop")
    with pytest.raises(ValueError, match="no simulator for suite 'dexart' yet"):
        get_suite("dexart")


def test_missing_gives_the_reason_an_install_cannot_simulate():
    assert SUITES["metaworld"].missing_reason == "the metaworld package is not installed"
    assert SUITES["adroit"].missing_reason == "gymnasium-robotics is not installed (pip install 'mamba-policy[adroit]')"
    installed = dataclasses.replace(SUITES["metaworld"], requires="json")
    assert installed.missing() is None
    absent = dataclasses.replace(SUITES["metaworld"], requires="no_such_simulator_package")
    assert absent.missing() == "the metaworld package is not installed"
    unwritten = Suite("dexart", "DexArt", "mamba_policy.sim.dexart", None, "unused")
    assert unwritten.missing() == "mamba_policy.sim.dexart is not implemented yet"
    bare = Suite("json", "JSON", "json", None, "unused")  # needs nothing beyond its module
    assert bare.missing() is None


def test_importing_the_registry_loads_no_simulator():
    code = (
        "import sys, json\n"
        "from mamba_policy.sim.suites import SUITES, get_suite\n"
        "for s in SUITES.values(): s.missing(); s.tasks\n"
        "get_suite('metaworld/assembly')\n"
        "print(json.dumps([m for m in ('mujoco', 'metaworld', 'gymnasium', 'gymnasium_robotics', 'torch')"
        " if m in sys.modules]))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert json.loads(out) == []


def test_collect_names_the_registered_suites():
    from mamba_policy.collect import collect_demos

    with pytest.raises(ValueError, match=r"collect supports metaworld/<task> and adroit/<door\|hammer\|pen>, got"):
        collect_demos("dexart/laptop", 1, "unused.zarr", progress=False)


@pytest.mark.skipif(SUITES["metaworld"].missing() is not None, reason="metaworld is not installed")
def test_metaworld_suite_camera_crop_and_eval_env():
    from mamba_policy.sim import metaworld

    suite = get_suite("metaworld")
    assert suite.camera == "corner2" and suite.task_id("assembly") == "metaworld/assembly"
    assert suite.crop_box("metaworld/hand-insert") == metaworld.TASK_CROPS["hand-insert"]
    assert suite.crop_box("metaworld/assembly") == metaworld.DEFAULT_CROP
    with pytest.raises(ValueError, match="unknown MetaWorld task"):
        suite.task_name("metaworld/nope")
    env = suite.eval_env("metaworld/reach", 32, observe_point_cloud=False)
    try:
        assert env.terminate_on_success and env.observation_space["point_cloud"].shape == (32, 3)
    finally:
        env.close()


@pytest.mark.skipif(SUITES["adroit"].missing() is not None, reason="gymnasium-robotics is not installed")
def test_adroit_suite_camera_crop_and_eval_env():
    from mamba_policy.sim import adroit

    suite = get_suite("adroit/door")
    assert suite.camera == "fixed" and suite.crop_box("adroit/pen") == adroit.DEFAULT_CROP
    with pytest.raises(ValueError, match="unknown Adroit task"):
        suite.crop_box("adroit/relocate")
    env = suite.eval_env("adroit/pen", 32, observe_point_cloud=False)
    try:
        assert env.episode_steps == 50 and env.observation_space["agent_pos"].shape == (24,)
    finally:
        env.close()
