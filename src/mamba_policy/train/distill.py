"""`mamba-policy distill`: consistency distillation of a trained policy into a few-step student (ManiCM's recipe).

A DDIM teacher needs ten denoiser calls per action chunk; a consistency model maps any point of the
teacher's probability-flow trajectory straight to its end, so one call suffices. The recipe
(docs/few-step.md): the teacher and its observation encoder are frozen; the student (trained) and the
target (an EMA of the student, decay 0.95 every step) start as copies of the teacher. Each sample draws a
start time on the teacher's 10-step grid (t = 10·i + 9), noises the demonstration's actions to it, and
the teacher takes one DDIM step to the previous grid point with the update it is evaluated with
(:meth:`DiffusionPolicy.ddim_update`). The student's consistency output f = c_skip(t)·x_t + c_out(t)·x̂0
at the start is pulled (MSE) towards the target's at the end, where c_skip(0) = 1 makes f the identity.

:class:`Distiller` is training's :class:`~.loop.Trainer` with the loss and the policies replaced: the run
directory, log, resume and checkpoints are those of ``train``; the result, ``checkpoints/last``, is an
ordinary checkpoint (the target's weights) whose config samples with ``sampler="lcm"`` at ``--steps`` steps.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import torch
import torch.nn.functional as F
from omegaconf import OmegaConf

from ..config import PolicyConfig
from ..layout import RunLayout
from ..policies import load_policy, make_policy
from ..sampling import consistency_scalings
from .cli import add_run_options, print_summary, resume_run, settings_after_options, start_run
from .config import LR_SCHEDULERS, default_data_path
from .loop import OneProcess, Trainer, make_ema, sr_k
from .rundir import guarded_run


@dataclass
class DistillConfig:
    """Optimisation settings of a distillation (defaults: ManiCM's, docs/few-step.md)."""

    seed: int = 0
    epochs: int = 3000
    max_steps: Optional[int] = None  # stop after this many optimizer steps (the schedule spans them)
    batch_size: int = 128
    lr: float = 5.0e-5
    betas: list[float] = field(default_factory=lambda: [0.95, 0.999])
    eps: float = 1.0e-8
    weight_decay: float = 1.0e-6
    lr_scheduler: str = "cosine"
    warmup_steps: int = 500
    grad_clip: float = 1.0
    ema_decay: float = 0.95  # the target network, every step
    grid_steps: int = 10  # the teacher's DDIM grid the start times lie on
    eval_every: int = 0  # epochs; 0 = no evaluation while distilling
    eval_episodes: int = 20
    eval_envs: int = 1
    eval_seed: int = 0
    eval_at_end: bool = False
    checkpoint_every: int = 200  # epochs
    log_every: int = 10  # optimizer steps
    val_ratio: float = 0.02
    max_train_episodes: Optional[int] = 90
    threads: Optional[int] = None
    progress: bool = True


@dataclass
class DistillRun:
    """What a distillation run is, stored as its run.json."""

    teacher: str
    teacher_sha256: str
    task: str
    data: str
    student: PolicyConfig
    distill: DistillConfig = field(default_factory=DistillConfig)


def check_distill_config(cfg: DistillConfig) -> None:
    """Every setting in range before any work: a zero count or a non-finite rate would otherwise run an
    empty distillation or train to NaN weights."""
    def number(name: str, low: float, integer: bool = True, strict: bool = False, none: bool = False,
               high: float | None = None) -> None:
        value = getattr(cfg, name)
        if value is None and none:
            return
        kind = int if integer else (int, float)
        ok = (isinstance(value, kind) and not isinstance(value, bool) and math.isfinite(value)
              and (value > low if strict else value >= low) and (high is None or value <= high))
        if not ok:
            bound = f"> {low}" if strict else f"≥ {low}"
            bound += "" if high is None else f" and ≤ {high}"
            raise ValueError(f"distill setting {name} must be {'an integer' if integer else 'a number'} {bound}"
                             f"{' (or null)' if none else ''}, got {value!r}")

    for name in ("epochs", "batch_size", "log_every", "grid_steps", "eval_episodes", "eval_envs"):
        number(name, 1)
    for name in ("max_steps", "max_train_episodes", "threads"):
        number(name, 1, none=True)
    for name in ("seed", "warmup_steps", "eval_every", "checkpoint_every", "eval_seed"):
        number(name, 0)
    number("lr", 0, integer=False, strict=True)
    number("grad_clip", 0, integer=False, strict=True)
    for name in ("eps", "weight_decay"):
        number(name, 0, integer=False)
    number("ema_decay", 0, integer=False, high=1)
    if not (isinstance(cfg.val_ratio, (int, float)) and 0 <= cfg.val_ratio < 1):
        raise ValueError(f"distill setting val_ratio must be in [0, 1), got {cfg.val_ratio!r}")
    if len(cfg.betas) != 2 or not all(isinstance(b, (int, float)) and 0 <= b < 1 for b in cfg.betas):
        raise ValueError(f"distill setting betas must be two numbers in [0, 1), got {list(cfg.betas)}")
    if cfg.lr_scheduler not in LR_SCHEDULERS:
        raise ValueError(f"distill setting lr_scheduler must be one of {', '.join(LR_SCHEDULERS)}, "
                         f"got {cfg.lr_scheduler!r}")


def check_teacher_data(teacher_ckpt, task: str, num_points: int, path: Path) -> None:
    """The demonstrations must exist and be of the teacher's task and point count (when the file says)."""
    from ..data.replay_buffer import dataset_attrs

    if not path.exists():
        raise FileNotFoundError(f"no demonstrations at {path} for the teacher {teacher_ckpt} ({task}); "
                                f"pass --data DEMOS.zarr")
    stored = dataset_attrs(path).get("task_id")
    if stored is not None and stored != task:
        raise ValueError(f"the teacher {teacher_ckpt} was trained on {task} but {path} holds demonstrations of "
                         f"{stored}; distil it on {task}'s demonstrations")


def student_config(teacher: PolicyConfig, steps: int, grid_steps: int = 10) -> PolicyConfig:
    """The teacher's config, sampling as a consistency model with ``steps`` steps on the distillation grid."""
    if teacher.sampler != "ddim":
        raise ValueError(f"the teacher must sample with DDIM, not {teacher.sampler!r} (it is distilled already)")
    if teacher.num_train_timesteps % grid_steps:
        raise ValueError(f"grid_steps {grid_steps} must divide num_train_timesteps {teacher.num_train_timesteps}")
    config = dataclasses.replace(teacher, sampler="lcm", num_inference_steps=steps, lcm_grid_steps=grid_steps)
    from ..sampling import make_scheduler

    make_scheduler(config)  # refuses a step count the grid does not hold
    return config


def consistency_output(policy, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
    """f(x_t, t) = c_skip(t)·x_t + c_out(t)·x̂0(x_t, t), unclipped (the sampler clips x̂0)."""
    a_t = policy.noise_scheduler.alphas_cumprod.to(x.device)[t].view(-1, 1, 1)
    c_skip, c_out = consistency_scalings(t.to(x.dtype).view(-1, 1, 1))
    return c_skip * x + c_out * policy.predicted_x0(policy.model(x, t, cond), x, a_t)


def consistency_loss(student, target, teacher, batch: dict, grid_steps: int = 10) -> torch.Tensor:
    """The distillation loss on a batch of windows; draws grid indices and noise from torch's global RNG."""
    obs = teacher.check_obs(batch, exact=False)
    x0 = teacher.normalizer.normalize("action", batch["action"].to(teacher.device, torch.float32))
    B, k = x0.shape[0], teacher.config.num_train_timesteps // grid_steps
    t = torch.randint(0, grid_steps, (B,)).to(x0.device) * k + (k - 1)
    t_end = (t - k).clamp(min=0)
    x_t = teacher.noise_scheduler.add_noise(x0, torch.randn_like(x0), t)
    acp = teacher.noise_scheduler.alphas_cumprod.to(x0.device)
    with torch.no_grad():
        cond = teacher.encode_obs(obs)
        # one teacher DDIM step from t to the previous grid point, per sample, with its own update
        alphas = [(acp[t].view(-1, 1, 1), acp[t_end].view(-1, 1, 1))]
        x_end = teacher.ddim_update(teacher.model(x_t, t, cond), 0, x_t, alphas)
        goal = consistency_output(target, x_end, t_end, cond)
    return F.mse_loss(consistency_output(student, x_t, t, cond), goal)


@torch.no_grad()
def teacher_data(teacher_ckpt: Path, task: str, num_points: int) -> Path:
    """The demonstrations the teacher was trained on: its run's run.json, else the task's default path."""
    spec = RunLayout(Path(teacher_ckpt).parent.parent).run_spec
    if spec.is_file():
        data = json.loads(spec.read_text()).get("data")
        if data:
            return Path(data)
    return default_data_path(task, num_points)


def make_run(teacher_ckpt: str | os.PathLike, steps: int = 1, overrides: list[str] = (),
             data: str | None = None) -> DistillRun:
    from ..deploy.server import checkpoint_sha256

    bad = [o for o in overrides if "=" not in o]
    if bad:
        raise ValueError(f"overrides must look like key=value (e.g. lr=1e-4, max_steps=2000), got {bad}")
    try:
        cfg = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(DistillConfig),
                                                  OmegaConf.from_dotlist(list(overrides))))
    except Exception as err:  # omegaconf's own error types
        raise ValueError(f"invalid distillation setting: {' '.join(str(err).split())}") from None
    check_distill_config(cfg)
    teacher = load_policy(teacher_ckpt)
    c = teacher.config
    if c.task is None:
        raise ValueError(f"{teacher_ckpt} does not say which task it was trained on")
    path = Path(data) if data else teacher_data(Path(teacher_ckpt), c.task, c.num_points)
    check_teacher_data(teacher_ckpt, c.task, c.num_points, path)
    return DistillRun(str(teacher_ckpt), checkpoint_sha256(teacher_ckpt), c.task, str(path),
                      student_config(c, steps, cfg.grid_steps), cfg)


def run_from_dict(d: dict) -> DistillRun:
    run = DistillRun(d["teacher"], d["teacher_sha256"], d["task"], d["data"], PolicyConfig.from_dict(d["student"]),
                     OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(DistillConfig), d["distill"])))
    check_distill_config(run.distill)
    return run


def distill(run: DistillRun, run_dir: str | os.PathLike, resume: bool = False,
            stop_after_epochs: int | None = None) -> dict:
    """Distil (or resume) a run; returns a summary. ``stop_after_epochs`` ends early (tests, budgets).

    Locked and failing like ``train``: one job per run directory; a refused write keeps the last checkpoint."""
    check_distill_config(run.distill)
    distiller = Distiller(run, Path(run_dir), resume, stop_after_epochs)
    return guarded_run(Path(run_dir), resume, distiller.fit, distiller.command)


class Distiller(Trainer):
    """Consistency distillation as a :class:`~.loop.Trainer`: the run directory, epochs, schedule,
    checkpoints, evaluations and resume are training's. What differs: the data is checked against the
    teacher, the trained policy (the student) and the saved one (the target, the student's EMA) start as
    copies of the teacher, the loss is :func:`consistency_loss`, each step clips the gradients and moves the
    target, and the summary names the teacher."""

    command, verb, log_digits = "distill", "distil", 5

    def __init__(self, run: DistillRun, run_dir: Path, resume: bool = False,
                 stop_after_epochs: int | None = None) -> None:
        super().__init__(run, run.distill, run.student, run_dir, resume, stop_after_epochs)

    def processes(self) -> OneProcess:
        """One process, on the GPU when there is one (distillation does not run under accelerate)."""
        return OneProcess(torch.device("cuda" if torch.cuda.is_available() else "cpu"))

    def load_data(self) -> None:
        """The teacher (frozen; refused when its checkpoint changed since the run started) and its
        demonstrations, which must have the teacher's sizes."""
        from ..deploy.server import checkpoint_sha256

        run, sc = self.run, self.policy_config
        if checkpoint_sha256(run.teacher) != run.teacher_sha256:
            raise ValueError(f"the teacher {run.teacher} changed since this run started (its sha256 differs)")
        self.teacher = load_policy(run.teacher, map_location=self.acc.device).eval().requires_grad_(False)
        self.data_path = Path(run.data)
        self.train_set, _ = self.open_datasets(run.data)
        shapes = self.train_set.shapes
        if shapes["agent_pos"] != (sc.state_dim,) or shapes["action"] != (sc.action_dim,):
            raise ValueError(f"{run.data}: state/action sizes {shapes['agent_pos']}/{shapes['action']} do not "
                             f"match the teacher's ({sc.state_dim}/{sc.action_dim})")
        points = shapes["point_cloud"][0]
        if points != sc.num_points:
            raise ValueError(f"{run.data}: clouds have {points} points but the teacher {run.teacher} takes "
                             f"{sc.num_points}")

    def build_policies(self) -> None:
        """The student (trained, its encoder frozen: the condition is the teacher's) and the target, both
        copies of the teacher."""
        device, sc, teacher = self.acc.device, self.policy_config, self.teacher
        self.policy = make_policy(sc, teacher.normalizer).to(device)
        self.policy.load_state_dict(teacher.state_dict())
        self.policy.encoder.requires_grad_(False)
        self.ema_policy = make_policy(sc, teacher.normalizer).to(device).eval().requires_grad_(False)
        self.ema_policy.load_state_dict(teacher.state_dict())

    def trained_parameters(self) -> list:
        return [p for p in self.policy.parameters() if p.requires_grad]

    def new_ema(self):
        """A constant decay from the first step (update_after_step=-1 skips EMAModel's copy-at-step-1 rule)."""
        decay = self.cfg.ema_decay
        return make_ema(self.policy.parameters(), decay=decay, min_decay=decay, update_after_step=-1,
                        use_ema_warmup=False)

    def describe(self) -> str:
        return f"distill {self.policy_config.name} on {self.run.task}"

    def loss(self, batch: dict) -> torch.Tensor:
        return consistency_loss(self.policy, self.ema_policy, self.teacher, batch, self.cfg.grid_steps)

    def optimizer_step(self) -> dict:
        """Clip the gradients, step, and move the target to the EMA; the log adds the gradient norm."""
        grad_norm = torch.nn.utils.clip_grad_norm_(self.trained, self.cfg.grad_clip)
        super().optimizer_step()
        self.ema.copy_to(self.ema_policy.parameters())
        return {"grad_norm": grad_norm}

    def summary(self) -> dict:
        p = self.progress
        return {"run_dir": str(self.run_dir), "teacher": self.run.teacher, "steps": p.step, "epochs": p.epoch,
                "sampling_steps": self.policy_config.num_inference_steps, "eval_history": p.eval_history,
                **{f"SR_{k}": sr_k(p.eval_history, k) for k in (1, 3, 5)},
                "train_seconds": p.train_seconds, "wall_seconds": time.perf_counter() - self.t_start,
                "checkpoint": str(self.layout.last) if self.layout.last.is_dir() else None}


# ------------------------------------------------------------------------------------------------ the command


def _run(args: argparse.Namespace) -> int:
    if args.resume:
        summary = resume_run(Path(args.resume), run_from_dict, distill)
    else:
        if not args.teacher:
            raise ValueError("give the teacher checkpoint (or --resume RUN_DIR)")
        run = make_run(args.teacher, args.steps, args.overrides, args.data)
        run_dir = Path(args.out) if args.out else (
            Path("runs") / f"{run.task.replace('/', '_')}_{run.student.name}_lcm{args.steps}_seed{run.distill.seed}")
        summary = start_run(run_dir, run, distill)
    return print_summary(summary)


def add_cli(sub) -> None:
    p = sub.add_parser(
        "distill", help="distil a trained policy into a few-step consistency policy",
        description="Consistency distillation (ManiCM's recipe) of a trained checkpoint: frozen teacher and "
        "encoder, one teacher DDIM step between points of its 10-step grid, an EMA target, AdamW lr 5e-5 with "
        "warm-up and cosine decay. Writes a run directory like `train` (checkpoints/last is the student, an "
        "ordinary checkpoint that samples in --steps steps). Overrides: lr=1e-4, max_steps=2000, epochs=300, "
        "batch_size=64, warmup_steps=100, ema_decay=0.95, checkpoint_every=50, eval_every=50.",
    )
    p.add_argument("teacher", nargs="?", help="the teacher's checkpoint directory, e.g. runs/<run>/checkpoints/last")
    p.add_argument("--steps", type=int, default=1, help="sampling steps of the student, 1 to 10 (default 1)")
    add_run_options(p, data="demonstrations (zarr); default: the teacher run's",
                    out="run directory (default runs/<task>_<policy>_lcm<steps>_seed<seed>)",
                    settings="distillation settings")
    p.set_defaults(func=_run)
    settings_after_options(p)
