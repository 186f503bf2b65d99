"""`mamba-policy train`: fit a policy preset on a task's demonstrations.

The loop follows the reference (reference-spec §2.4): AdamW over all parameters, a cosine schedule with
linear warm-up stepped per optimizer step, an EMA copy of the weights that is what gets evaluated and
saved, periodic closed-loop evaluations whose best-K means are the paper's SR_K.

A run directory holds ``run.json`` (the full configuration), ``log.jsonl``, ``tb/`` (TensorBoard) and
``checkpoints/{last,best}``. ``last`` carries ``training_state/`` — online weights, optimizer, scheduler,
EMA, step counters and RNG state, all safetensors + JSON — so ``--resume`` continues bit-for-bit: the data
order of epoch e depends only on (seed, e) and checkpoints are taken at epoch boundaries.
Runs under ``accelerate launch`` for DDP: each process takes its share of every global batch.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch
from omegaconf import OmegaConf

from .config import PRESET_DIR, PolicyConfig, load_policy_config
from .fileio import atomic_write_text, replace_dir, temp_dir_beside

STATE_DIR = "training_state"


@dataclass
class TrainConfig:
    """Optimisation, logging and evaluation settings (defaults: the paper's, reference-spec §2.1)."""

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
    """Policy preset + training preset, then ``policy.x=...`` / ``train.x=...`` overrides."""
    pol_over = [o.split(".", 1)[1] for o in overrides if o.startswith("policy.")]
    train_over = [o.split(".", 1)[1] for o in overrides if o.startswith("train.")]
    bad = [o for o in overrides if not o.startswith(("policy.", "train."))]
    if bad:
        raise ValueError(f"overrides must start with policy. or train., e.g. train.lr=3e-4; got {bad}")
    policy = load_policy_config(preset, pol_over, task=task)
    path = PRESET_DIR / "train" / f"{train_preset}.yaml"
    if not path.is_file():
        names = sorted(p.name[:-5] for p in (PRESET_DIR / "train").iterdir() if p.name.endswith(".yaml"))
        raise ValueError(f"unknown train preset {train_preset!r}; available: {', '.join(names)}")
    try:
        node = OmegaConf.merge(OmegaConf.structured(TrainConfig), OmegaConf.create(path.read_text()),
                               OmegaConf.from_dotlist(train_over))
    except Exception as err:
        raise ValueError(f"invalid training configuration: {err}") from None
    train: TrainConfig = OmegaConf.to_object(node)
    return RunConfig(task=task, preset=preset, data=data, out=out, policy=policy, train=train)


def run_config_from_dict(d: dict) -> RunConfig:
    return RunConfig(task=d["task"], preset=d["preset"], data=d.get("data"), out=d.get("out"),
                     policy=PolicyConfig.from_dict(d["policy"]),
                     train=OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(TrainConfig), d["train"])))


# ------------------------------------------------------------------------------------------------ state io


def _flatten_optimizer(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    sd = opt.state_dict()
    tensors, meta_state = {}, {}
    for idx, st in sd["state"].items():
        meta_state[str(idx)] = {}
        for k, v in st.items():
            if torch.is_tensor(v):
                tensors[f"{idx}.{k}"] = v.detach().contiguous().cpu()
            else:
                meta_state[str(idx)][k] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": meta_state}


def _unflatten_optimizer(tensors: dict[str, torch.Tensor], meta: dict) -> dict:
    state: dict[int, dict] = {int(i): dict(s) for i, s in meta["scalars"].items()}
    for name, v in tensors.items():
        idx, k = name.split(".", 1)
        state.setdefault(int(idx), {})[k] = v
    return {"state": state, "param_groups": meta["param_groups"]}


@dataclass
class Progress:
    epoch: int = 0  # next epoch to run
    step: int = 0  # optimizer steps done
    eval_history: list[dict] = field(default_factory=list)
    best_success: float = -1.0
    train_seconds: float = 0.0


def save_checkpoint(target: Path, policy, ema_policy, optimizer, scheduler, ema, progress: Progress,
                    with_state: bool) -> None:
    from safetensors.torch import save_file

    tmp = temp_dir_beside(target)
    try:
        saved = (ema_policy or policy).save_pretrained(tmp / "policy")
        for f in saved.iterdir():
            os.replace(f, tmp / f.name)
        saved.rmdir()
        if with_state:
            sd = tmp / STATE_DIR
            sd.mkdir()
            save_file({k: v.detach().contiguous().cpu() for k, v in policy.state_dict().items()
                       if not k.startswith("normalizer.")}, str(sd / "online_model.safetensors"))
            opt_t, opt_meta = _flatten_optimizer(optimizer)
            save_file(opt_t, str(sd / "optimizer.safetensors"))
            rng = {"torch": torch.get_rng_state()}
            if torch.cuda.is_available():
                rng.update({f"cuda.{i}": st for i, st in enumerate(torch.cuda.get_rng_state_all())})
            if ema is not None:
                rng.update({f"ema.{i}": p.detach().contiguous().cpu() for i, p in enumerate(ema.shadow_params)})
            save_file(rng, str(sd / "rng_and_ema.safetensors"))
            meta = {"progress": dataclasses.asdict(progress), "optimizer": opt_meta,
                    "scheduler": scheduler.state_dict(),
                    "ema_optimization_step": None if ema is None else int(ema.optimization_step)}
            (sd / "state.json").write_text(json.dumps(meta, indent=1, default=float))
        replace_dir(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def load_training_state(ckpt: Path, policy, optimizer, scheduler, ema) -> Progress:
    from safetensors.torch import load_file

    sd = ckpt / STATE_DIR
    if not (sd / "state.json").is_file():
        raise FileNotFoundError(f"{ckpt} has no {STATE_DIR}/ to resume from")
    meta = json.loads((sd / "state.json").read_text())
    result = policy.load_state_dict(load_file(str(sd / "online_model.safetensors")), strict=False)
    missing = [k for k in result.missing_keys if not k.startswith("normalizer.")]
    if missing or result.unexpected_keys:
        raise ValueError(f"{sd / 'online_model.safetensors'} does not match the run's policy: missing {missing[:5]}, "
                         f"unexpected {result.unexpected_keys[:5]}")
    optimizer.load_state_dict(_unflatten_optimizer(load_file(str(sd / "optimizer.safetensors")), meta["optimizer"]))
    scheduler.load_state_dict(meta["scheduler"])
    rng = load_file(str(sd / "rng_and_ema.safetensors"))
    torch.set_rng_state(rng["torch"])
    cuda_states = [rng[k] for k in sorted((k for k in rng if k.startswith("cuda.")), key=lambda k: int(k[5:]))]
    if cuda_states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(cuda_states)
    if ema is not None:
        with torch.no_grad():
            for i, p in enumerate(ema.shadow_params):
                p.copy_(rng[f"ema.{i}"])
        ema.optimization_step = meta["ema_optimization_step"]
    return Progress(**meta["progress"])


# ------------------------------------------------------------------------------------------------ helpers


def sr_k(history: list[dict], k: int) -> float:
    """Mean of the K best evaluation success rates so far (fewer than K: all of them) — the paper's SR_K."""
    rates = sorted((h["success_rate"] for h in history), reverse=True)[:k]
    return float(np.mean(rates)) if rates else 0.0


def make_optimizer(params, **kwargs) -> torch.optim.AdamW:
    """AdamW, fused where this torch build has a fused kernel for the device (3× faster on CPU than foreach)."""
    params = list(params)
    try:
        return torch.optim.AdamW(params, fused=True, **kwargs)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.AdamW(params, **kwargs)


def make_ema(parameters, **kwargs):
    """diffusers' EMAModel (its decay schedule and state dict), updating the shadow weights with one fused
    lerp, s ← s + (1 − decay)(p − s): one pass over the weights instead of the three of its foreach update."""
    from diffusers.training_utils import EMAModel

    class LerpEMA(EMAModel):
        @torch.no_grad()
        def step(self, parameters) -> None:
            parameters = list(parameters)
            self.optimization_step += 1
            decay = self.get_decay(self.optimization_step)
            self.cur_decay_value = decay
            pairs = [(s, p) for s, p in zip(self.shadow_params, parameters)]
            moving = [(s, p) for s, p in pairs if p.requires_grad]
            if moving:
                torch._foreach_lerp_([s for s, _ in moving], [p for _, p in moving], 1 - decay)
            for s, p in pairs:
                if not p.requires_grad:
                    s.copy_(p)

    return LerpEMA(parameters, **kwargs)


def ensure_demos(run: RunConfig, log=print) -> Path:
    path = Path(run.data) if run.data else default_data_path(run.task, run.policy.num_points)
    if path.exists():
        return path
    if not run.task.startswith(("metaworld/", "adroit/")):
        raise FileNotFoundError(f"no demonstrations at {path}; collect them first with "
                                f"`mamba-policy collect {run.task} --episodes 10 --out {path}`")
    from .collect import collect_demos

    log(f"no demonstrations at {path}: collecting {run.train.demos} expert episodes of {run.task}")
    collect_demos(run.task, run.train.demos, path, points=run.policy.num_points, seed=run.train.seed,
                  workers=run.train.collect_workers, progress=run.train.progress)
    return path


class _Logger:
    def __init__(self, run_dir: Path, enabled: bool) -> None:
        self.enabled = enabled
        self.tb = None
        if enabled:
            self.jsonl = open(run_dir / "log.jsonl", "a")
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(run_dir / "tb"))
            except Exception:  # tensorboard missing: JSONL still records everything
                self.tb = None

    def log(self, step: int, **values: Any) -> None:
        if not self.enabled:
            return
        self.jsonl.write(json.dumps({"step": step, "time": time.time(), **values}) + "\n")
        self.jsonl.flush()
        if self.tb is not None:
            for k, v in values.items():
                if isinstance(v, (int, float)) and not isinstance(v, bool):
                    self.tb.add_scalar(k, v, step)

    def close(self) -> None:
        if self.enabled:
            self.jsonl.close()
            if self.tb is not None:
                self.tb.close()


# ------------------------------------------------------------------------------------------------ the loop


def train(run: RunConfig, run_dir: str | os.PathLike, resume: bool = False, stop_after_epochs: int | None = None
          ) -> dict:
    """Train (or resume) a run; returns a summary. ``stop_after_epochs`` ends early (tests, budgets)."""
    from accelerate import Accelerator, DistributedDataParallelKwargs
    from diffusers.optimization import get_scheduler
    from tqdm.auto import tqdm

    from .allocator import keep_freed_memory
    from .data.dataset import WindowSpec, make_datasets
    from .policy import DiffusionPolicy

    t_start = time.perf_counter()
    cfg = run.train
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    keep_freed_memory()  # no page faults on every step's activations (allocator.py)
    # At sequence length 1 a scan never uses its decay A (the state starts at zero), so the mid blocks'
    # A_log get no gradient; DDP must be told that some parameters may be unused.
    acc = Accelerator(cpu=not torch.cuda.is_available(),
                      kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=True)])
    main = acc.is_main_process
    run_dir = Path(run_dir)
    if main:
        run_dir.mkdir(parents=True, exist_ok=True)
    say = (lambda *a: print(*a, flush=True)) if main else (lambda *a: None)

    data_path = ensure_demos(run, say) if main else None
    acc.wait_for_everyone()
    data_path = data_path or (Path(run.data) if run.data else default_data_path(run.task, run.policy.num_points))
    pc = run.policy
    train_set, _ = make_datasets(data_path, WindowSpec(pc.horizon, pc.n_obs_steps, pc.n_action_steps),
                                 cfg.val_ratio, cfg.max_train_episodes, pc.use_pc_color)
    shapes = train_set.shapes
    if shapes["agent_pos"] != (pc.state_dim,) or shapes["action"] != (pc.action_dim,):
        raise ValueError(f"{data_path}: state/action sizes {shapes['agent_pos']}/{shapes['action']} do not match "
                         f"task {run.task} ({pc.state_dim}/{pc.action_dim})")
    if main and not resume:
        atomic_write_text(run_dir / "run.json", json.dumps(dataclasses.asdict(run), indent=2))

    torch.manual_seed(cfg.seed)
    policy = DiffusionPolicy(pc)
    policy.normalizer.fit(train_set.normalizer_data())
    policy.to(acc.device)
    ema_policy = DiffusionPolicy(pc, policy.normalizer) if cfg.use_ema else None
    if ema_policy is not None:
        ema_policy.to(acc.device)
        ema_policy.load_state_dict(policy.state_dict())
        ema_policy.eval()
    optimizer = make_optimizer(policy.parameters(), lr=cfg.lr, betas=tuple(cfg.betas), eps=cfg.eps,
                               weight_decay=cfg.weight_decay)
    n_windows = len(train_set)
    per_epoch = math.ceil(n_windows / cfg.batch_size)
    steps_per_epoch = math.ceil(per_epoch / cfg.grad_accum)
    total_steps = steps_per_epoch * cfg.epochs
    if cfg.max_steps is not None:
        total_steps = min(total_steps, cfg.max_steps)
    scheduler = get_scheduler(cfg.lr_scheduler, optimizer, num_warmup_steps=cfg.warmup_steps,
                              num_training_steps=total_steps)
    if cfg.lr_min_ratio > 0:
        floor = cfg.lr_min_ratio
        base = scheduler.lr_lambdas[0]
        scheduler.lr_lambdas[0] = lambda s: max(base(s), floor) if s >= cfg.warmup_steps else base(s)
    ema = (make_ema(policy.parameters(), decay=cfg.ema_max, min_decay=0.0, update_after_step=0,
                    use_ema_warmup=True, inv_gamma=cfg.ema_inv_gamma, power=cfg.ema_power)
           if cfg.use_ema else None)

    progress = Progress()
    last_dir, best_dir = run_dir / "checkpoints" / "last", run_dir / "checkpoints" / "best"
    if resume:
        progress = load_training_state(last_dir, policy, optimizer, scheduler, ema)
        say(f"resumed {run_dir} at epoch {progress.epoch}, step {progress.step}")
    model = acc.prepare_model(policy) if acc.num_processes > 1 else policy
    logger = _Logger(run_dir, main)

    def sync_ema() -> None:
        if ema is not None:
            ema.copy_to(ema_policy.parameters())

    def checkpoint(with_best: bool) -> None:
        if not main:
            return
        sync_ema()
        save_checkpoint(last_dir, policy, ema_policy, optimizer, scheduler, ema, progress, with_state=True)
        if with_best:
            save_checkpoint(best_dir, policy, ema_policy, optimizer, scheduler, ema, progress, with_state=False)

    def evaluate_now(epoch: int) -> bool:
        from .evaluate import DiffusionChunkPolicy, rollout

        sync_ema()
        res, _ = rollout(DiffusionChunkPolicy(ema_policy or policy), run.task, cfg.eval_episodes,
                         envs=cfg.eval_envs, seed=cfg.eval_seed, num_points=pc.num_points, progress=False)
        entry = {"epoch": epoch, "step": progress.step, "success_rate": res.success_rate,
                 "episodes": len(res.per_episode), "eval_seconds": res.seconds}
        progress.eval_history.append(entry)
        sr = {f"SR_{k}": sr_k(progress.eval_history, k) for k in (1, 3, 5)}
        logger.log(progress.step, epoch=epoch, eval_success=res.success_rate, **sr)
        say(f"epoch {epoch} step {progress.step}: success {res.success_rate:.0%} "
            f"(SR_1 {sr['SR_1']:.0%}, SR_3 {sr['SR_3']:.0%}, SR_5 {sr['SR_5']:.0%})")
        better = res.success_rate > progress.best_success
        progress.best_success = max(progress.best_success, res.success_rate)
        return better

    rank, world = acc.process_index, acc.num_processes
    bar = tqdm(total=total_steps, initial=progress.step, desc=f"train {run.preset} on {run.task}",
               disable=not (main and cfg.progress), dynamic_ncols=True)
    first_epoch = progress.epoch
    steps_at_start, seconds_at_start = progress.step, progress.train_seconds
    done = progress.step >= total_steps
    epoch = progress.epoch
    while not done and epoch < cfg.epochs:
        t_epoch = time.perf_counter()
        policy.train()
        order = np.random.default_rng([cfg.seed, epoch]).permutation(n_windows)
        batches = [order[i:i + cfg.batch_size] for i in range(0, n_windows, cfg.batch_size)]
        for start in range(0, len(batches), cfg.grad_accum):
            group = batches[start:start + cfg.grad_accum]
            for j, idx in enumerate(group):
                mine = idx[rank::world]
                batch = train_set.get_batch(mine)
                if acc.device.type != "cpu":
                    batch = {k: v.to(acc.device, non_blocking=True) for k, v in batch.items()}
                # DDP averages gradients over processes; weigh each shard so the result is the mean
                # over the whole global batch, and divide by the accumulation count.
                weight = len(mine) / len(idx) * world / len(group)
                ctx = acc.no_sync(model) if (world > 1 and j < len(group) - 1) else contextlib.nullcontext()
                with ctx:
                    loss = model(batch)
                    (loss * weight).backward()
            optimizer.step()
            scheduler.step()
            optimizer.zero_grad(set_to_none=True)
            if ema is not None:
                ema.step(policy.parameters())
            progress.step += 1
            bar.update(1)
            if progress.step % cfg.log_every == 0 or progress.step == total_steps:
                elapsed = progress.train_seconds - seconds_at_start + time.perf_counter() - t_epoch
                rate = (progress.step - steps_at_start) / max(1e-9, elapsed)
                lr = scheduler.get_last_lr()[0]
                loss_value = float(loss.detach())
                bar.set_postfix(loss=f"{loss_value:.4f}", lr=f"{lr:.2e}", steps_s=f"{rate:.2f}")
                logger.log(progress.step, loss=loss_value, lr=lr, epoch=epoch, steps_per_s=rate)
            if progress.step >= total_steps:
                done = True
                break
        progress.train_seconds += time.perf_counter() - t_epoch
        epoch += 1
        progress.epoch = epoch
        stopping = stop_after_epochs is not None and epoch - first_epoch >= stop_after_epochs
        final = done or epoch >= cfg.epochs or stopping
        improved = False
        if main and cfg.eval_every and (epoch % cfg.eval_every == 0 or (final and cfg.eval_at_end)):
            improved = evaluate_now(epoch)
        if main and ((cfg.checkpoint_every and epoch % cfg.checkpoint_every == 0) or final or improved):
            checkpoint(with_best=improved or not cfg.eval_every)
        acc.wait_for_everyone()
        if stopping:
            break
    bar.close()
    logger.close()
    # One number per process: equal values show the replicas trained in step.
    checksum = torch.stack([p.detach().double().sum() for p in policy.parameters()]).sum().reshape(1)
    per_rank = acc.gather(checksum.to(acc.device)).cpu().tolist() if world > 1 else checksum.tolist()
    summary = {"run_dir": str(run_dir), "steps": progress.step, "epochs": progress.epoch,
               "eval_history": progress.eval_history,
               **{f"SR_{k}": sr_k(progress.eval_history, k) for k in (1, 3, 5)},
               "train_seconds": progress.train_seconds, "wall_seconds": time.perf_counter() - t_start,
               "world_size": world, "param_checksum_per_rank": per_rank,
               "checkpoint": str(last_dir)}
    if main:
        atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=2))
    return summary


# ------------------------------------------------------------------------------------------------ CLI


def _run(args: argparse.Namespace) -> int:
    if args.resume:
        run_dir = Path(args.resume)
        if not (run_dir / "run.json").is_file():
            raise FileNotFoundError(f"{run_dir} is not a run directory (no run.json)")
        run = run_config_from_dict(json.loads((run_dir / "run.json").read_text()))
        if not (run_dir / "checkpoints" / "last" / STATE_DIR).is_dir():
            print(f"{run_dir} has no checkpoint yet: starting it from the beginning", file=sys.stderr)
            summary = train(run, run_dir, resume=False)
        else:
            summary = train(run, run_dir, resume=True)
    else:
        if not args.task:
            raise ValueError("--task is required (or --resume RUN_DIR)")
        run = load_run_config(args.task, args.policy, args.train_preset, args.overrides, args.data, args.out)
        run_dir = Path(args.out) if args.out else Path("runs") / f"{run.task.replace('/', '_')}_{run.preset}_seed{run.train.seed}"
        if (run_dir / "run.json").exists():
            raise ValueError(f"{run_dir} already holds a run; use --resume {run_dir} or another --out")
        summary = train(run, run_dir)
    print(json.dumps({k: v for k, v in summary.items() if k != "eval_history"}, indent=2))
    return 0


def add_cli(sub) -> None:
    from .config import list_presets

    p = sub.add_parser(
        "train", help="train a policy on a task's demonstrations",
        description="Train a policy preset on a task. Missing MetaWorld and Adroit demonstrations are collected first. "
        "Overrides address the policy (policy.down_dims=[64,128,256]) or the training loop (train.lr=3e-4, "
        "train.epochs=100, train.max_steps=2000, train.batch_size=64, train.eval_every=50).",
    )
    p.add_argument("--policy", default="mamba_policy", help=f"policy preset: {', '.join(list_presets())}")
    p.add_argument("--task", help="task id, e.g. metaworld/assembly or adroit/door")
    p.add_argument("--train-preset", default="paper", help="training preset: paper (3000 epochs), cpu, quickstart")
    p.add_argument("--data", help="demonstrations (zarr); default data/<suite>_<task>_<P>pts.zarr")
    p.add_argument("--out", help="run directory (default runs/<task>_<policy>_seed<seed>)")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue a killed run from its last checkpoint")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="policy.* / train.* overrides")
    p.set_defaults(func=_run)
