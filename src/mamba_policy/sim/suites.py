"""The registry of suites: the one place that names each suite and where its simulator lives.

A suite is a family of tasks sharing a simulator, an expert, a camera and a dataset format (MetaWorld,
Adroit, later a real robot). Everything the rest of the library asks of a suite goes through
:func:`get_suite`, so adding a suite is one row in :data:`SUITES` plus the suite's own module.

Importing this module is cheap: it names the suite modules by their dotted path and imports one only
when an env, an expert or a dataset is asked for, so ``info``, ``sweep --dry-run`` and ``--help`` never
load MuJoCo, metaworld or gymnasium-robotics.

The suite module (``Suite.module``) provides:

* ``make_env(task_id, **kw)`` and ``env_factory(task_id, **kw)`` (picklable, for AsyncVectorEnv);
* ``task_name(task_id)``: the bare task name after checking the suite has it;
* ``crop_for(task_id)`` (a :class:`~mamba_policy.geometry.points.CropBox`) and ``CAMERA`` (its name);
* ``EVAL_ENV_KWARGS``: what evaluation adds to ``make_env`` (e.g. end at the first success);
* ``env_kwargs_from_attrs(attrs)``: env keywords reproducing a demo file's observations.

The demonstrations module (``Suite.demos``, the suite module itself unless the expert has its own, which
imports the env and is never imported by it) provides:

* ``DemoRunner(settings)``: owns an env and the suite's expert; ``run(seed)`` gives one
  :class:`~mamba_policy.data.episode.Episode`, ``close()`` frees the env;
* ``keep_rule(settings)``: the keep rule in a few words, for error messages;
* ``demo_attrs(settings, kept)``: the suite's own attributes of a demo file (camera, crop, state, expert,
  keep rule, ...), merged by `collect` between the common ones.
"""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass
from types import ModuleType
from typing import Any, Callable

from ..tasks import TASKS


@dataclass(frozen=True)
class Suite:
    """One suite: its name, the module implementing it and the package its simulator needs."""

    name: str  # the task-id prefix, e.g. "metaworld"
    title: str  # how messages spell it, e.g. "MetaWorld"
    module: str  # dotted path of the suite's module, imported on first use
    requires: str | None  # import name of the simulator package (None: nothing beyond the library)
    missing_reason: str  # why this install cannot simulate the suite, when `requires` is absent
    demos: str | None = None  # dotted path of the module with the expert's DemoRunner (None: `module`)

    # -- availability -----------------------------------------------------------------------------------
    def missing(self) -> str | None:
        """Why this install cannot simulate the suite, or None when it can (imports nothing)."""
        if importlib.util.find_spec(self.module) is None:
            return f"{self.module} is not implemented yet"
        if self.requires is not None and importlib.util.find_spec(self.requires) is None:
            return self.missing_reason
        return None

    def load(self) -> ModuleType:
        """The suite's module (imports its simulator)."""
        return importlib.import_module(self.module)

    def load_demos(self) -> ModuleType:
        """The module of the suite's expert and demo runner (imports the simulator and the expert)."""
        return importlib.import_module(self.demos or self.module)

    # -- tasks ------------------------------------------------------------------------------------------
    @property
    def tasks(self) -> tuple[str, ...]:
        """Every task id of the suite in `mamba_policy.tasks`."""
        return tuple(t for t, spec in TASKS.items() if spec.suite == self.name)

    def task_name(self, task_id: str) -> str:
        """``<suite>/<name>`` (or the bare name) -> ``<name>`` after checking the suite has the task."""
        return self.load().task_name(task_id)

    def task_id(self, task: str) -> str:
        """The canonical ``<suite>/<name>`` of a task id or bare task name."""
        return f"{self.name}/{self.task_name(task)}"

    # -- envs -------------------------------------------------------------------------------------------
    def make_env(self, task_id: str, **kwargs: Any):  # noqa: ANN201 - a gymnasium.Env
        """The env of a task; keyword arguments as for the suite's env class."""
        return self.load().make_env(task_id, **kwargs)

    def env_factory(self, task_id: str, **kwargs: Any) -> Callable[[], Any]:
        """A picklable zero-argument constructor (gymnasium's AsyncVectorEnv)."""
        return self.load().env_factory(task_id, **kwargs)

    def eval_env(self, task_id: str, num_points: int, **kwargs: Any):  # noqa: ANN201 - a gymnasium.Env
        """The env evaluation runs: `make_env` with the suite's evaluation rules."""
        module = self.load()
        return module.make_env(task_id, num_points=num_points, **module.EVAL_ENV_KWARGS, **kwargs)

    def env_kwargs_from_attrs(self, attrs: dict[str, Any]) -> dict[str, Any]:
        """Env keyword arguments that reproduce the observations of one of this suite's demo files."""
        return self.load().env_kwargs_from_attrs(attrs)

    # -- camera and demonstrations ----------------------------------------------------------------------
    @property
    def camera(self) -> str:
        """The name of the camera the suite's clouds come from."""
        return self.load().CAMERA

    def crop_box(self, task_id: str):  # noqa: ANN201 - a CropBox
        """The world-frame box the task's clouds are cropped to."""
        return self.load().crop_for(task_id)

    def demo_runner(self, settings: Any):  # noqa: ANN201 - the suite's DemoRunner
        """An env and the suite's expert, producing one demonstration episode per `run(seed)`."""
        return self.load_demos().DemoRunner(settings)

    def keep_rule(self, settings: Any) -> str:
        """Which episodes collection keeps, in a few words."""
        return self.load_demos().keep_rule(settings)

    def demo_attrs(self, settings: Any, kept: list) -> dict[str, Any]:
        """The suite's own attributes of a demo file."""
        return self.load_demos().demo_attrs(settings, kept)


SUITES: dict[str, Suite] = {
    s.name: s
    for s in (
        Suite("metaworld", "MetaWorld", "mamba_policy.sim.metaworld", "metaworld",
              "the metaworld package is not installed"),
        Suite("adroit", "Adroit", "mamba_policy.sim.adroit", "gymnasium_robotics",
              "gymnasium-robotics is not installed (pip install 'mamba-policy[adroit]')",
              demos="mamba_policy.sim.adroit_expert"),
    )
}


def suite_name(task_or_suite: str) -> str:
    """The suite part of ``<suite>/<task>`` (the whole string when it has no slash)."""
    return task_or_suite.split("/", 1)[0]


def get_suite(task_or_suite: str) -> Suite:
    """The suite of a task id (``metaworld/assembly``) or a suite name (``metaworld``)."""
    name = suite_name(task_or_suite)
    try:
        return SUITES[name]
    except KeyError:
        what = "task" if "/" in task_or_suite else "suite"
        raise ValueError(
            f"no simulator for {what} {task_or_suite!r} yet; supported suites: {', '.join(SUITES)}"
        ) from None


__all__ = ["SUITES", "Suite", "get_suite", "suite_name"]
