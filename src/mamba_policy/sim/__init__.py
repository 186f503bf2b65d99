"""Simulators observed as point clouds: camera geometry (`pointcloud`), one module per suite.

Importing this package is cheap; MuJoCo and the suites load when an env is made. It sets
``MUJOCO_GL=egl`` unless the user chose a backend, so rendering works headless; that only takes effect
if MuJoCo has not been imported yet.
"""

from __future__ import annotations

import os
from typing import Any, Callable

os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


def make_env(task_id: str, **kwargs: Any):  # noqa: ANN201 - a gymnasium.Env of the task's suite
    """Make the environment of a task id such as ``metaworld/assembly``."""
    suite = task_id.split("/", 1)[0]
    if suite == "metaworld":
        from .metaworld import MetaWorldEnv

        return MetaWorldEnv(task_id, **kwargs)
    if suite == "adroit":
        from .adroit import AdroitEnv

        return AdroitEnv(task_id, **kwargs)
    raise ValueError(f"no simulator for task {task_id!r} yet; supported suites: metaworld, adroit")


def env_factory(task_id: str, **kwargs: Any) -> Callable[[], Any]:
    """A picklable zero-argument constructor for gymnasium vector envs (AsyncVectorEnv)."""
    suite = task_id.split("/", 1)[0]
    if suite == "metaworld":
        from .metaworld import env_factory as mw_factory

        return mw_factory(task_id, **kwargs)
    if suite == "adroit":
        from .adroit import env_factory as adroit_factory

        return adroit_factory(task_id, **kwargs)
    raise ValueError(f"no simulator for task {task_id!r} yet; supported suites: metaworld, adroit")
