"""What a training run is: a policy preset and a training preset with their overrides, stored as run.json."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from omegaconf import OmegaConf

from ..config import PolicyConfig, load_policy_config, load_preset


@dataclass
class TrainConfig:
    """Optimisation, logging and evaluation settings (defaults: the paper's, docs/reference.md §2.1)."""

    seed: int = 0
    epochs: int = 3000
    max_steps: Optional[int] = None  # stop after this many optimizer steps (the schedule spans them)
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
    progress: bool = True


@dataclass
class RunConfig:
    task: str = "metaworld/assembly"
    preset: str = "mamba_policy"
    data: Optional[str] = None
    out: Optional[str] = None
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


def default_data_path(task: str, num_points: int) -> Path:
    suite, name = task.split("/", 1)
    return Path(os.environ.get("MAMBA_POLICY_DATA", "data")) / f"{suite}_{name}_{num_points}pts.zarr"


def load_run_config(task: str, preset: str, train_preset: str = "paper", overrides: list[str] = (),
                    data: str | None = None, out: str | None = None) -> RunConfig:
    """Policy preset + training preset (names or YAML paths), then ``policy.x=...`` / ``train.x=...`` overrides."""
    pol_over = [o.split(".", 1)[1] for o in overrides if o.startswith("policy.")]
    train_over = [o.split(".", 1)[1] for o in overrides if o.startswith("train.")]
    bad = [o for o in overrides if not o.startswith(("policy.", "train."))]
    if bad:
        raise ValueError(f"overrides must start with policy. or train., e.g. train.lr=3e-4; got {bad}")
    policy = load_policy_config(preset, pol_over, task=task)
    train: TrainConfig = load_preset("train", train_preset, train_over)
    return RunConfig(task=task, preset=preset, data=data, out=out, policy=policy, train=train)


def run_config_from_dict(d: dict) -> RunConfig:
    return RunConfig(task=d["task"], preset=d["preset"], data=d.get("data"), out=d.get("out"),
                     policy=PolicyConfig.from_dict(d["policy"]),
                     train=OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(TrainConfig), d["train"])))
