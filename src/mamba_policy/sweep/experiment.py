"""An experiment: tasks × methods × seeds with a training preset and a final evaluation, and its budgets.

An experiment file (``presets/experiments/*.yaml`` or any YAML path, loaded like every preset by
:func:`mamba_policy.config.load_preset`, so it may name a ``base`` experiment) has the full budget (the
paper's) at its top level; ``budgets`` holds named reductions selected with ``--budget``.
"""

from __future__ import annotations

import dataclasses
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from omegaconf import OmegaConf

from ..config import apply_overrides, list_presets, load_preset

METRICS = ("SR_1", "SR_3", "SR_5")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")


@dataclass
class Method:
    """One row of a table: a policy preset and the overrides that make it this method."""

    name: str = ""  # unique in the experiment; part of the run directory's name
    preset: Optional[str] = None  # policy preset (default: the name)
    overrides: list[str] = field(default_factory=list)  # policy.* / train.*, after the experiment's
    label: Optional[str] = None  # shown in tables (default: the name)


@dataclass
class View:
    """A table of the report over some of the methods, e.g. equal compute and equal steps of one study."""

    title: str = ""
    methods: list[str] = field(default_factory=list)  # names of the experiment's methods, in table order
    note: str = ""  # one sentence under the title: what the view compares


@dataclass
class Budget:
    """A named reduction of the full budget; unset fields keep the experiment's values."""

    description: str = ""
    train_preset: Optional[str] = None
    overrides: list[str] = field(default_factory=list)  # appended after the experiment's overrides
    seeds: Optional[list[int]] = None
    final_eval_episodes: Optional[int] = None
    final_eval_envs: Optional[int] = None
    tasks: Optional[list[str]] = None  # the budget's tasks instead of the experiment's (e.g. one a CPU can learn)
    methods: Optional[list[str]] = None  # names of the experiment's methods to keep
    method_overrides: list[str] = field(default_factory=list)  # after each method's own (e.g. a smaller step count)


@dataclass
class SlurmConfig:
    """An experiment's changes to the cluster profile's resources (``--cluster-profile``); unset fields keep the
    profile's, so experiments stay cluster-neutral."""

    partition: Optional[str] = None
    timeout_min: Optional[int] = None
    cpus_per_task: Optional[int] = None
    gpus_per_node: Optional[int] = None
    mem_gb: Optional[float] = None
    account: Optional[str] = None
    qos: Optional[str] = None
    additional: dict[str, Any] = field(default_factory=dict)  # extra sbatch options, merged over the profile's


@dataclass
class Experiment:
    """Tasks × methods × seeds, each cell trained and then evaluated on ``final_eval_episodes`` episodes."""

    name: str = ""
    description: str = ""
    paper: str = ""  # which table of the paper this reproduces (docs/reference.md §9.x)
    metric: str = "SR_5"  # the paper's headline metric for this table: SR_1, SR_3 or SR_5
    tasks: list[str] = field(default_factory=list)
    methods: list[Method] = field(default_factory=list)
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    train_preset: str = "paper"
    overrides: list[str] = field(default_factory=list)  # applied to every cell
    final_eval_episodes: int = 100  # 0 skips the final evaluation (no simulator needed then)
    final_eval_envs: int = 1
    final_eval_seed: int = 1000  # a stream of episodes apart from training's evaluations (train.eval_seed)
    data: dict[str, str] = field(default_factory=dict)  # task id -> demonstrations (default: train's path)
    budget: Optional[str] = None  # the selected budget (--budget wins)
    budgets: dict[str, Budget] = field(default_factory=dict)
    views: list[View] = field(default_factory=list)  # extra report tables over subsets of the methods
    slurm: SlurmConfig = field(default_factory=SlurmConfig)

    @staticmethod
    def prepare_preset(node):
        """A method may be written as a bare preset name."""
        if "methods" in node and OmegaConf.is_list(node.methods):
            node.methods = [OmegaConf.create({"name": m}) if isinstance(m, str) else m for m in node.methods]
        return node


def list_experiments() -> list[str]:
    return list_presets("experiment")


def load_experiment(source: str | os.PathLike, budget: str | None = None, sets: list[str] | tuple = ()
                    ) -> Experiment:
    """An experiment preset name or YAML path, then the budget, then ``key=value`` overrides (``--set``)."""
    exp: Experiment = load_preset("experiment", source)
    chosen = budget or exp.budget
    if chosen is not None:
        if chosen not in exp.budgets:
            names = ", ".join(exp.budgets) or "none"
            raise ValueError(f"experiment {exp.name or source} has no budget {chosen!r}; budgets: {names}")
        b = exp.budgets[chosen]
        reduced = {key: getattr(b, key) for key in ("train_preset", "seeds", "final_eval_episodes",
                                                    "final_eval_envs", "tasks") if getattr(b, key) is not None}
        if b.methods is not None:
            unknown = sorted(set(b.methods) - {m.name for m in exp.methods})
            if unknown:
                raise ValueError(f"budget {chosen} of {exp.name or source} keeps methods the experiment does not "
                                 f"have: {', '.join(unknown)}")
            reduced["methods"] = [m for m in exp.methods if m.name in b.methods]
            reduced["views"] = [dataclasses.replace(v, methods=[n for n in v.methods if n in b.methods])
                                for v in exp.views]
        if b.method_overrides:
            reduced["methods"] = [dataclasses.replace(m, overrides=[*m.overrides, *b.method_overrides])
                                  for m in reduced.get("methods", exp.methods)]
        exp = dataclasses.replace(exp, **reduced, overrides=list(exp.overrides) + list(b.overrides), budget=chosen)
    exp = apply_overrides(exp, list(sets), "experiment", str(source))
    if not exp.name:
        exp.name = Path(str(source)).stem
    validate_experiment(exp)
    return exp


def validate_experiment(exp: Experiment) -> None:
    """Reject what would fail (or silently mislead) only after hours of training."""
    from ..tasks import get_task

    if not _NAME.match(exp.name):
        raise ValueError(f"experiment name {exp.name!r} must be letters, digits, '_', '-', '.' or '+'")
    if exp.metric not in METRICS:
        raise ValueError(f"metric must be one of {', '.join(METRICS)}, got {exp.metric!r}")
    if not exp.tasks:
        raise ValueError(f"experiment {exp.name} lists no tasks")
    if len(set(exp.tasks)) != len(exp.tasks):
        raise ValueError(f"experiment {exp.name} lists a task twice: {exp.tasks}")
    for t in exp.tasks:
        get_task(t)
    if not exp.methods:
        raise ValueError(f"experiment {exp.name} lists no methods")
    names = [m.name for m in exp.methods]
    for m in exp.methods:
        if not m.name or not _NAME.match(m.name):
            raise ValueError(f"method name {m.name!r} must be letters, digits, '_', '-', '.' or '+'")
        m.preset = m.preset or m.name
    if len(set(names)) != len(names):
        raise ValueError(f"method names must be unique, got {names}")
    if not exp.seeds or len(set(exp.seeds)) != len(exp.seeds):
        raise ValueError(f"seeds must be a non-empty list without repeats, got {exp.seeds}")
    every = list(exp.overrides) + [o for m in exp.methods for o in m.overrides]
    if any(o.split("=", 1)[0].strip() == "train.seed" for o in every):
        raise ValueError("train.seed comes from the experiment's seeds; remove the train.seed override")
    if exp.final_eval_episodes < 0 or exp.final_eval_envs < 1:
        raise ValueError(f"final_eval_episodes must be ≥ 0 and final_eval_envs ≥ 1, got "
                         f"{exp.final_eval_episodes} and {exp.final_eval_envs}")
    for v in exp.views:
        unknown = [n for n in v.methods if n not in names]
        if not v.title or unknown:
            raise ValueError(f"view {v.title!r} must have a title and name only the experiment's methods "
                             f"({', '.join(names)}); unknown: {', '.join(unknown) or 'none'}")
    stray = sorted(set(exp.data) - set(exp.tasks))
    if stray:
        raise ValueError(f"data names tasks that are not in the experiment: {stray}")

