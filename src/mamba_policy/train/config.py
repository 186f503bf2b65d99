"""What a training run is: a policy preset and a training preset with their overrides, stored as run.json."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from omegaconf import OmegaConf

from ..config import PolicyConfig, load_policy_config, load_preset
from ..policies import check_policy_config
from ..precision import check_precision
from .budget import BUDGET_CLOCKS


@dataclass
class TrainConfig:
    """Optimisation, logging and evaluation settings (defaults: the paper's, docs/reference.md §2.1)."""

    seed: int = 0
    epochs: int = 3000
    max_steps: Optional[int] = None  # stop after this many optimizer steps (the schedule spans them)
    max_minutes: Optional[float] = None  # stop after this much training time; the schedule spans it (train/budget.py)
    budget_clock: str = "wall"  # what max_minutes and eval_every_minutes count: wall or cpu (process CPU time)
    batch_size: int = 128
    grad_accum: int = 1
    lr: float = 1.0e-4
    betas: list[float] = field(default_factory=lambda: [0.95, 0.999])
    eps: float = 1.0e-8
    weight_decay: float = 1.0e-6
    lr_scheduler: str = "cosine"
    warmup_steps: int = 500
    lr_min_ratio: float = 0.0  # floor of the cosine schedule, as a fraction of lr
    use_ema: bool = True
    ema_power: float = 0.75
    ema_max: float = 0.9999
    ema_inv_gamma: float = 1.0
    eval_every: int = 200  # epochs; 0 = no evaluation during training
    eval_every_minutes: Optional[float] = None  # also evaluate after each this-many minutes of training time
    eval_every_steps: Optional[int] = None  # also evaluate after the epoch that crosses each multiple of this many steps
    eval_episodes: int = 20
    eval_envs: int = 1
    eval_seed: int = 0
    eval_at_end: bool = True  # also evaluate after the last step (off when a larger evaluation follows)
    checkpoint_every: int = 200  # epochs
    log_every: int = 10  # optimizer steps
    val_ratio: float = 0.02
    max_train_episodes: Optional[int] = 90
    demos: int = 10  # episodes to collect when the task's demonstrations are missing
    collect_workers: int = 1
    threads: Optional[int] = None
    precision: str = "fp32"  # bf16: matmuls and convs under autocast; weights, optimizer, EMA, loss fp32 (precision.py)
    progress: bool = True


@dataclass
class RunConfig:
    task: Optional[str] = "metaworld/assembly"  # None: recorded data, no simulator (train/recorded.py)
    preset: str = "mamba_policy"
    data: Optional[str] = None
    out: Optional[str] = None
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    # recorded data: what the dataset said about the robot (RecordedSpec) and the episode split
    recorded: Optional[dict] = None


LR_SCHEDULERS = ("linear", "cosine", "cosine_with_restarts", "polynomial", "constant", "constant_with_warmup")
# set from the task (and its demonstrations), so an override of them would be silently replaced
TASK_SET = ("task", "state_dim", "action_dim")


def check_train_config(cfg: TrainConfig) -> None:
    """Raise ValueError naming the override when ``cfg`` would train nothing or break later; called
    before any work (collecting demos, loading data)."""
    def number(name: str, low: float, allow_none: bool = False, integer: bool = True, strict: bool = False) -> None:
        value = getattr(cfg, name)
        if value is None and allow_none:
            return
        kind = int if integer else (int, float)
        ok = (isinstance(value, kind) and not isinstance(value, bool) and value == value and abs(value) != float("inf")
              and (value > low if strict else value >= low))
        if not ok:
            bound = f"> {low}" if strict else f"≥ {low}"
            raise ValueError(f"train.{name} must be {'an integer' if integer else 'a number'} {bound}, got {value!r}")

    for name in ("epochs", "batch_size", "grad_accum", "log_every", "eval_episodes", "eval_envs", "demos",
                 "collect_workers"):
        number(name, 1)
    number("max_steps", 1, allow_none=True)
    number("eval_every_steps", 1, allow_none=True)
    for name in ("max_minutes", "eval_every_minutes"):
        value = getattr(cfg, name)
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float)) or value <= 0):
            raise ValueError(f"train.{name} must be a number of minutes > 0 (or null), got {value!r}")
    if cfg.budget_clock not in BUDGET_CLOCKS:
        raise ValueError(f"train.budget_clock must be one of {', '.join(BUDGET_CLOCKS)}, got {cfg.budget_clock!r}")
    number("max_train_episodes", 1, allow_none=True)
    number("threads", 1, allow_none=True)
    for name in ("eval_every", "checkpoint_every", "warmup_steps", "seed"):
        number(name, 0)
    number("lr", 0, integer=False, strict=True)
    for name in ("eps", "weight_decay", "lr_min_ratio", "ema_inv_gamma", "ema_power"):
        number(name, 0, integer=False)
    if not 0 <= cfg.val_ratio < 1:
        raise ValueError(f"train.val_ratio must be in [0, 1), got {cfg.val_ratio!r}")
    if not 0 <= cfg.ema_max <= 1:
        raise ValueError(f"train.ema_max must be in [0, 1], got {cfg.ema_max!r}")
    if len(cfg.betas) != 2 or not all(0 <= b < 1 for b in cfg.betas):
        raise ValueError(f"train.betas must be two numbers in [0, 1), got {list(cfg.betas)}")
    check_precision(cfg.precision, what="train.precision")
    if cfg.lr_scheduler not in LR_SCHEDULERS:
        raise ValueError(f"train.lr_scheduler must be one of {', '.join(LR_SCHEDULERS)}, got {cfg.lr_scheduler!r}")


def check_run_config(run: "RunConfig") -> None:
    """Both halves of a run, checked before it does anything."""
    check_train_config(run.train)
    check_policy_config(run.policy)


def default_data_path(task: str, num_points: int) -> Path:
    suite, name = task.split("/", 1)
    return Path(os.environ.get("MAMBA_POLICY_DATA", "data")) / f"{suite}_{name}_{num_points}pts.zarr"


def _split_overrides(overrides, fixed: tuple[str, ...], source: str) -> tuple[list[str], list[str]]:
    """``policy.*`` and ``train.*`` overrides, without their prefixes; the ``fixed`` policy keys are refused."""
    pol_over = [o.split(".", 1)[1] for o in overrides if o.startswith("policy.")]
    train_over = [o.split(".", 1)[1] for o in overrides if o.startswith("train.")]
    bad = [o for o in overrides if not o.startswith(("policy.", "train."))]
    if bad:
        raise ValueError(f"overrides must start with policy. or train., e.g. train.lr=3e-4; got {bad}")
    ignored = [o for o in pol_over if o.split("=", 1)[0].strip() in fixed]
    if ignored:
        raise ValueError(f"policy.{ignored[0]} cannot be overridden: {', '.join(fixed)} come from {source}")
    return pol_over, train_over


def load_run_config(task: str, preset: str, train_preset: str = "paper", overrides: list[str] = (),
                    data: str | None = None, out: str | None = None) -> RunConfig:
    """Policy preset + training preset (names or YAML paths), then ``policy.x=...`` / ``train.x=...`` overrides."""
    pol_over, train_over = _split_overrides(overrides, TASK_SET, "--task")
    policy = load_policy_config(preset, pol_over, task=task)
    train: TrainConfig = load_preset("train", train_preset, train_over)
    return RunConfig(task=task, preset=preset, data=data, out=out, policy=policy, train=train)


# set from a recorded dataset when there is no --task
DATA_SET = ("task", "state_dim", "action_dim", "num_points")


def load_recorded_run_config(data: str, preset: str, train_preset: str = "paper", overrides: list[str] = (),
                             out: str | None = None, control_hz: float | None = None) -> RunConfig:
    """A run on a recorded dataset, no simulator: the presets and overrides as with a task, the sizes, the
    cloud size, the control rate, the action range and the camera from the dataset (train/recorded.py)."""
    from .recorded import read_recorded_spec

    pol_over, train_over = _split_overrides(overrides, DATA_SET, f"the dataset {data}")
    spec = read_recorded_spec(data, control_hz)
    policy = load_policy_config(preset, pol_over)
    policy.task, policy.state_dim, policy.action_dim = None, spec.state_dim, spec.action_dim
    policy.num_points = spec.num_points
    if policy.use_pc_color and spec.point_cloud_channels != 6:
        raise ValueError(f"{data}: policy.use_pc_color needs coloured clouds, but data/point_cloud holds xyz only")
    train: TrainConfig = load_preset("train", train_preset, train_over)
    return RunConfig(task=None, preset=preset, data=str(data), out=out, policy=policy, train=train,
                     recorded={"spec": spec.to_dict()})


def run_config_from_dict(d: dict) -> RunConfig:
    return RunConfig(task=d["task"], preset=d["preset"], data=d.get("data"), out=d.get("out"),
                     policy=PolicyConfig.from_dict(d["policy"]),
                     train=OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(TrainConfig), d["train"])),
                     recorded=d.get("recorded"))
