"""Simulators observed as point clouds: camera geometry (`pointcloud`), one module per suite (`suites`).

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

from .suites import SUITES, Suite, get_suite  # noqa: E402 - after the GL backend is chosen


def make_env(task_id: str, **kwargs: Any):  # noqa: ANN201 - a gymnasium.Env of the task's suite
    """Make the environment of a task id such as ``metaworld/assembly``."""
    return get_suite(task_id).make_env(task_id, **kwargs)


def env_factory(task_id: str, **kwargs: Any) -> Callable[[], Any]:
    """A picklable zero-argument constructor for gymnasium vector envs (AsyncVectorEnv)."""
    return get_suite(task_id).env_factory(task_id, **kwargs)
