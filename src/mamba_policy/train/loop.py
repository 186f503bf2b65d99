"""The training loop (docs/reference.md §2.4): AdamW over all parameters, a cosine schedule with linear
warm-up stepped per optimizer step, an EMA copy of the weights that is what gets evaluated and saved, periodic
closed-loop evaluations whose best-K means are the paper's SR_K.

Resuming is bit-for-bit: the data order of epoch e depends only on (seed, e) and checkpoints are taken at
epoch boundaries. Runs under ``accelerate launch`` for DDP: each process takes its share of every global batch.
:class:`Trainer` is the whole job, in the order :meth:`Trainer.fit` runs it; distillation extends it.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
from pathlib import Path

import numpy as np
import torch

from ..allocator import keep_freed_memory
from ..fileio import atomic_write_text, recover_leftovers
from ..layout import RunLayout
from ..machine import machine_facts
from ..policies import make_policy
from ..precision import autocast, device_has_bf16
from .budget import Budget, TrainClock, minutes_crossed
from .config import RunConfig, check_run_config, default_data_path
from .rundir import RunLog, guarded_run, start_fresh, trim_log, write_run_spec
from .state import Progress, check_resume_precision, load_training_state, save_checkpoint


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

        @torch.no_grad()
        def copy_to(self, parameters) -> None:
            # in place, so each parameter's version moves: diffusers writes through .data, which the fast
            # paths' inference weight cache (nn.fast.common.derived_weight) cannot see, and a policy
            # evaluated after a copy would run partly on the weights of the copy before
            for s, p in zip(self.shadow_params, parameters):
                p.copy_(s)

    return LerpEMA(parameters, **kwargs)


# ---------------------------------------------------------------------- what train and distill share per step


class RunClock:
    """Where this process started (or resumed) the run and how much training time the run has spent (both
    clocks of :class:`~.budget.TrainClock`): the steps per second that the bar and the log show, the time
    budget, and the epoch bookkeeping train and distill share."""

    def __init__(self, progress: Progress, cfg=None) -> None:
        self.first_epoch, self.steps, self.seconds = progress.epoch, progress.step, progress.train_seconds
        self.time = TrainClock(progress.train_seconds, progress.train_cpu_seconds)
        self.budget = Budget(getattr(cfg, "max_minutes", None), getattr(cfg, "budget_clock", "wall"), self.time)
        self._epoch_start = 0.0
        self._epoch_first_step = progress.step

    def start_epoch(self, seed: int, epoch: int, n_windows: int) -> np.ndarray:
        """The epoch's window order: a function of (seed, epoch) alone, so a resumed run draws the batches
        the uninterrupted run would have."""
        self.time.mark()
        self._epoch_start = self.time.spent(self.budget.clock)
        return np.random.default_rng([seed, epoch]).permutation(n_windows)

    def rate(self, progress: Progress) -> float:
        return (progress.step - self.steps) / max(1e-9, self.time.spent("wall") - self.seconds)

    def end_epoch(self, cfg, progress: Progress, stop_after_epochs: int | None, done: bool
                  ) -> tuple[bool, bool, bool]:
        """Count the epoch in ``progress``; then whether to stop now (``stop_after_epochs``), whether this
        was the last epoch, and whether an evaluation is due (every ``eval_every`` epochs, after an epoch
        that crossed a multiple of ``eval_every_steps`` optimizer steps or of ``eval_every_minutes`` of budget
        time, and after the last)."""
        progress.train_seconds, progress.train_cpu_seconds = self.time.bank()
        progress.epoch += 1
        epoch = progress.epoch
        stopping = stop_after_epochs is not None and epoch - self.first_epoch >= stop_after_epochs
        final = done or epoch >= cfg.epochs or stopping or self.budget.exhausted()
        minutes = getattr(cfg, "eval_every_minutes", None)
        timed = minutes_crossed(minutes, self._epoch_start, self.time.spent(self.budget.clock))
        every_steps = getattr(cfg, "eval_every_steps", None)
        stepped = bool(every_steps) and progress.step // every_steps > self._epoch_first_step // every_steps
        self._epoch_first_step = progress.step
        scheduled = bool(cfg.eval_every and epoch % cfg.eval_every == 0)
        at_end = bool(final and cfg.eval_at_end and (cfg.eval_every or minutes or every_steps))
        return stopping, final, scheduled or stepped or timed or at_end


def _agree(acc, flag: bool) -> bool:
    """The main process's ``flag`` on every process (a no-op on one)."""
    if acc.num_processes == 1:
        return flag
    from accelerate.utils import broadcast

    return bool(broadcast(torch.tensor([float(flag)], device=acc.device), from_process=0).item())


def log_step(bar, logger, progress: Progress, epoch: int, rate: float, scheduler, loss, digits: int = 4,
             **extra: float) -> None:
    lr, value = scheduler.get_last_lr()[0], float(loss.detach())
    bar.set_postfix(loss=f"{value:.{digits}f}", lr=f"{lr:.2e}", steps_s=f"{rate:.2f}")
    logger.log(progress.step, loss=value, lr=lr, **extra, epoch=epoch, steps_per_s=rate)


def checkpoint_due(cfg, epoch: int, final: bool, improved: bool) -> bool:
    return bool((cfg.checkpoint_every and epoch % cfg.checkpoint_every == 0) or final or improved)


def record_eval(progress: Progress, logger, say, epoch: int, res) -> bool:
    """Add an evaluation to the history and the log; True when it is the best so far."""
    progress.eval_history.append({"epoch": epoch, "step": progress.step, "success_rate": res.success_rate,
                                  "episodes": len(res.per_episode), "eval_seconds": res.seconds,
                                  "train_seconds": progress.train_seconds,
                                  "train_cpu_seconds": progress.train_cpu_seconds})
    sr = {f"SR_{k}": sr_k(progress.eval_history, k) for k in (1, 3, 5)}
    logger.log(progress.step, epoch=epoch, eval_success=res.success_rate, **sr)
    say(f"epoch {epoch} step {progress.step}: success {res.success_rate:.0%} "
        f"(SR_1 {sr['SR_1']:.0%}, SR_3 {sr['SR_3']:.0%}, SR_5 {sr['SR_5']:.0%})")
    better = res.success_rate > progress.best_success
    progress.best_success = max(progress.best_success, res.success_rate)
    return better


def data_path_of(run: RunConfig) -> Path:
    """The run's demonstrations: ``data``, else (a simulator task) the task's default file."""
    if run.data:
        return Path(run.data)
    if run.task is None:
        raise ValueError("a run without --task trains on a recorded dataset: pass --data DATASET.zarr")
    return default_data_path(run.task, run.policy.num_points)


def ensure_demos(run: RunConfig, log=print) -> Path:
    path = data_path_of(run)
    if path.exists():
        return path
    if run.task is None:
        raise FileNotFoundError(f"no dataset at {path}")
    if not run.task.startswith(("metaworld/", "adroit/")):
        raise FileNotFoundError(f"no demonstrations at {path}; collect them first with "
                                f"`mamba-policy collect {run.task} --episodes 10 --out {path}`")
    from ..collect import collect_demos

    log(f"no demonstrations at {path}: collecting {run.train.demos} expert episodes of {run.task}")
    collect_demos(run.task, run.train.demos, path, points=run.policy.num_points, seed=run.train.seed,
                  workers=run.train.collect_workers, progress=run.train.progress)
    return path


def dataset_camera(path: Path) -> dict:
    """``camera_config`` and ``camera_config_hash`` of a recorded or imported dataset ({} otherwise)."""
    from ..data.replay_buffer import dataset_attrs

    attrs = dataset_attrs(path)
    return {k: attrs[k] for k in ("camera_config", "camera_config_hash") if k in attrs}


def check_demos_match(train_set, run: RunConfig, data_path: Path) -> None:
    """The demonstrations must be of the run's task (when the file says which) and of its sizes."""
    pc, shapes = run.policy, train_set.shapes
    stored = train_set.buffer.attrs.get("task_id")
    if stored is not None and run.task is not None and stored != run.task:
        raise ValueError(f"{data_path} holds demonstrations of {stored}, not of --task {run.task}")
    if shapes["agent_pos"] != (pc.state_dim,) or shapes["action"] != (pc.action_dim,):
        raise ValueError(f"{data_path}: state/action sizes {shapes['agent_pos']}/{shapes['action']} do not match "
                         f"task {run.task} ({pc.state_dim}/{pc.action_dim})")
    points = shapes["point_cloud"][0]
    if points != pc.num_points:
        raise ValueError(f"{data_path}: clouds have {points} points but policy.num_points is {pc.num_points}; "
                         f"collect with --points {pc.num_points} or set policy.num_points={points}")


def recorded_setup(run: RunConfig, data_path: Path, train_eps: list[int], held_out: list[int], resume: bool
                   ) -> dict:
    """Check a recorded run's dataset against what run.json says (a resumed run must find the same data),
    record the episode split in ``run.recorded``; returns what each checkpoint's config.json adds."""
    from ..data.split import SPLIT_SEED
    from .recorded import RecordedSpec, check_same_dataset, read_recorded_spec

    info = run.recorded or {}
    if "spec" not in info:
        raise ValueError("a run without a task needs the recorded dataset's description (run.recorded.spec); "
                         "build it with load_recorded_run_config")
    spec = RecordedSpec.from_dict(info["spec"])
    now = read_recorded_spec(data_path, spec.control_hz if spec.control_hz_from == "--control-hz" else None)
    check_same_dataset(spec, now)
    split = {"train_episodes": train_eps, "held_out_episodes": held_out, "val_ratio": run.train.val_ratio,
             "max_train_episodes": run.train.max_train_episodes, "seed": SPLIT_SEED}
    if resume and info.get("split") not in (None, split):
        raise ValueError(f"{data_path}: the episode split differs from the one the run started with "
                         f"(held out {info['split']['held_out_episodes']}, now {held_out})")
    run.recorded = {**info, "split": split}
    return spec.checkpoint_config()


def record_offline_eval(progress: Progress, logger, say, epoch: int, policy, buffer, held_out: list[int],
                        seed: int) -> bool:
    """An offline evaluation during training, in the history and the log; True when its held-out MSE is the
    lowest so far."""
    from .recorded import offline_eval

    if not held_out:
        return False
    res = offline_eval(policy, buffer, held_out, seed=seed)
    before = [h["action_mse"] for h in progress.eval_history if h.get("action_mse") is not None]
    progress.eval_history.append({"epoch": epoch, "step": progress.step, "action_mse": res["mse"],
                                  "action_mae": res["mae"], "action_mse_executed": res["mse_executed"],
                                  "windows": res["windows"], "eval_seconds": res["seconds"],
                                  "train_seconds": progress.train_seconds,
                                  "train_cpu_seconds": progress.train_cpu_seconds})
    logger.log(progress.step, epoch=epoch, heldout_action_mse=res["mse"], heldout_action_mae=res["mae"])
    say(f"epoch {epoch} step {progress.step}: held-out action MSE {res['mse']:.4g}, MAE {res['mae']:.4g}")
    return not before or res["mse"] < min(before)


OFFLINE_EVAL = "offline_eval"  # inside a run directory: the final offline evaluation's metrics and plots


def final_offline_eval(run: RunConfig, layout: RunLayout, policy, buffer, held_out: list[int], say) -> dict:
    """The saved weights on the held-out episodes: ``offline_eval/`` (metrics, plots, report.md) and the
    summary's ``offline_eval``, ``held_out_episodes``, ``train_episodes`` and ``control_hz``."""
    from .recorded import offline_eval, write_offline_report

    split = run.recorded["split"]
    res = offline_eval(policy, buffer, held_out, seed=run.train.eval_seed)
    metrics = write_offline_report(res, layout.root / OFFLINE_EVAL, Path(str(run.data)).name)
    if metrics.get("mse") is not None:
        say(f"held-out episodes {held_out}: action MSE {metrics['mse']:.4g}, MAE {metrics['mae']:.4g} "
            f"({metrics['windows']} chunks; {layout.root / OFFLINE_EVAL / 'report.md'})")
    else:
        say(f"no offline evaluation: {metrics['note']}")
    return {"offline_eval": metrics, "held_out_episodes": split["held_out_episodes"],
            "train_episodes": split["train_episodes"], "control_hz": run.recorded["spec"]["control_hz"]}


# ------------------------------------------------------------------------------------------------ the loop


def train(run: RunConfig, run_dir: str | os.PathLike, resume: bool = False, stop_after_epochs: int | None = None
          ) -> dict:
    """Train (or resume) a run; returns a summary. ``stop_after_epochs`` ends early (tests, budgets).

    The run directory is locked for the whole run (a second job into it is refused, naming this one's pid);
    a write the disk refuses ends it with the last checkpoint kept, resumable."""
    check_run_config(run)
    trainer = Trainer(run, run.train, run.policy, Path(run_dir), resume, stop_after_epochs)
    return guarded_run(Path(run_dir), resume, trainer.fit, trainer.command)


class OneProcess:
    """What :class:`Trainer` asks of accelerate's ``Accelerator``, for a job that runs in one process."""

    num_processes, process_index, is_main_process = 1, 0, True

    def __init__(self, device: torch.device) -> None:
        self.device = torch.device(device)

    def wait_for_everyone(self) -> None:
        """Nothing to wait for: there is no other process."""


class Trainer:
    """One job in a run directory, read top to bottom in :meth:`fit`: set up (processes, data, run directory,
    policies, optimizer, EMA, resume), the epochs (:meth:`run_epoch`, each followed by its evaluation and
    checkpoint when due), the summary. ``train`` runs it as it is; distillation (:class:`.distill.Distiller`)
    overrides only what differs: the data and policies it starts from, the loss, the optimizer step, the summary.

    ``policy`` is the trained policy; ``ema_policy`` (None without EMA) holds the EMA weights, which are what
    is evaluated and saved (:attr:`saved`). ``cfg`` is the optimisation settings (``run.train``, or
    ``run.distill``: settings the latter lacks, such as ``grad_accum``, take their neutral values).
    """

    command = "train"  # in messages and in the commands they suggest
    verb = "train"  # "nothing to <verb> on"
    log_digits = 4  # of the loss in the progress bar

    def __init__(self, run, cfg, policy_config, run_dir: Path, resume: bool = False,
                 stop_after_epochs: int | None = None) -> None:
        self.run, self.cfg, self.policy_config = run, cfg, policy_config
        self.run_dir, self.layout = Path(run_dir), RunLayout(run_dir)
        self.resume, self.stop_after_epochs = resume, stop_after_epochs
        self.grad_accum = getattr(cfg, "grad_accum", 1)
        self.precision = getattr(cfg, "precision", "fp32")  # train.precision; distillation runs in fp32
        self.camera: dict = {}  # what each checkpoint's config.json adds (the dataset's camera)
        self.recorded, self.held_out = False, []  # a recorded dataset: evaluated offline on held-out episodes
        self.ema_policy = self.ema = None

    def fit(self) -> dict:
        """The whole job; returns its summary, which the main process also writes as summary.json."""
        self.t_start = time.perf_counter()
        self.start_processes()
        self.load_data()
        self.count_steps()  # all checks done: only now is anything written
        if self.main:
            start_fresh(self.layout, self.run, self.resume)
            self.run_dir.mkdir(parents=True, exist_ok=True)
        torch.manual_seed(self.cfg.seed)
        self.build_policies()
        if self.main and not self.resume:
            write_run_spec(self.layout, self.run, self.policy)
        self.build_optimizer()
        self.restore()
        self.logger = RunLog(self.layout, self.main)
        self.loop()
        summary = self.summary()
        if self.main:
            atomic_write_text(self.layout.summary, json.dumps(summary, indent=2))
        return summary

    @property
    def saved(self):
        """The policy that is evaluated and saved: the EMA copy, or the trained policy without EMA."""
        return self.policy if self.ema_policy is None else self.ema_policy

    # -------------------------------------------------------------------------------------------- set-up

    def start_processes(self) -> None:
        """Undo a checkpoint swap a kill interrupted, set the threads and the allocator, start the processes."""
        for ckpt in (self.layout.last, self.layout.best):
            recover_leftovers(ckpt)
        if self.cfg.threads:
            torch.set_num_threads(self.cfg.threads)
        keep_freed_memory()  # no page faults on every step's activations (allocator.py)
        self.acc = self.processes()
        self.main = self.acc.is_main_process
        self.say = (lambda *a: print(*a, flush=True)) if self.main else (lambda *a: None)
        if self.precision == "bf16" and not device_has_bf16(self.acc.device):
            if self.acc.device.type != "cpu":
                raise ValueError(f"train.precision=bf16: {self.acc.device} has no bf16 support; use fp32")
            self.say("train.precision=bf16 on a CPU without avx512_bf16 or AMX: bf16 is emulated there and "
                     "slower than fp32 (mamba-policy doctor)")

    def processes(self):
        """accelerate's: one process alone, or each of an ``accelerate launch`` (DDP)."""
        from accelerate import Accelerator, DistributedDataParallelKwargs

        # At sequence length 1 a scan never uses its decay A (the state starts at zero), so the mid blocks'
        # A_log get no gradient; DDP must be told that some parameters may be unused.
        return Accelerator(cpu=not torch.cuda.is_available(),
                           kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=True)])

    def open_datasets(self, path):
        """The training windows of ``path`` (and the held-out ones), sized by the policy config."""
        from ..data.dataset import WindowSpec, make_datasets

        pc, cfg = self.policy_config, self.cfg
        return make_datasets(path, WindowSpec(pc.horizon, pc.n_obs_steps, pc.n_action_steps), cfg.val_ratio,
                             cfg.max_train_episodes, pc.use_pc_color)

    def load_data(self) -> None:
        """The demonstrations (collected first when a simulator task has none), checked against the run; a
        recorded dataset also gives the camera and the held-out episodes it is evaluated on."""
        run = self.run
        if self.resume and not data_path_of(run).exists():
            raise FileNotFoundError(f"the run's demonstrations {data_path_of(run)} are gone (moved or deleted); "
                                    f"resuming needs the same data: put them back or edit 'data' in "
                                    f"{self.layout.run_spec}")
        data_path = ensure_demos(run, self.say) if self.main else None
        self.acc.wait_for_everyone()
        self.data_path = data_path or data_path_of(run)
        self.camera = dataset_camera(self.data_path)  # real data: checkpoints record the camera of its clouds
        self.train_set, val_set = self.open_datasets(self.data_path)
        check_demos_match(self.train_set, run, self.data_path)
        self.recorded = run.task is None
        if self.recorded:
            self.held_out = [] if val_set is None else [int(e) for e in val_set.episodes]
            self.camera = recorded_setup(run, self.data_path, [int(e) for e in self.train_set.episodes],
                                         self.held_out, self.resume)
        self.normalizer_data = self.train_set.normalizer_data()  # refuses outliers, before anything is written

    def count_steps(self) -> None:
        """Windows per epoch and optimizer steps in the run (``max_steps`` caps them)."""
        cfg = self.cfg
        self.n_windows = len(self.train_set)
        per_epoch = math.ceil(self.n_windows / cfg.batch_size)
        self.total_steps = math.ceil(per_epoch / self.grad_accum) * cfg.epochs
        if cfg.max_steps is not None:
            self.total_steps = min(self.total_steps, cfg.max_steps)
        if self.total_steps <= 0:
            raise ValueError(f"{self.data_path}: no training windows ({self.n_windows}), nothing to {self.verb} on")

    def build_policies(self) -> None:
        """The policy with its normalizer fitted to the demonstrations, and (``use_ema``) its EMA copy."""
        device = self.acc.device
        self.policy = make_policy(self.policy_config)
        self.policy.normalizer.fit(self.normalizer_data)
        self.policy.to(device)
        if self.cfg.use_ema:
            self.ema_policy = make_policy(self.policy_config, self.policy.normalizer)
            self.ema_policy.to(device)
            self.ema_policy.load_state_dict(self.policy.state_dict())
            self.ema_policy.eval()

    def trained_parameters(self) -> list:
        return list(self.policy.parameters())

    def new_ema(self):
        """diffusers' EMA with the paper's warm-up schedule (None without ``use_ema``)."""
        cfg = self.cfg
        if not cfg.use_ema:
            return None
        return make_ema(self.policy.parameters(), decay=cfg.ema_max, min_decay=0.0, update_after_step=0,
                        use_ema_warmup=True, inv_gamma=cfg.ema_inv_gamma, power=cfg.ema_power)

    def build_optimizer(self) -> None:
        """AdamW over the trained parameters, the learning-rate schedule over the run's steps (a floor at
        ``lr_min_ratio`` after the warm-up), the EMA."""
        from diffusers.optimization import get_scheduler

        cfg = self.cfg
        self.trained = self.trained_parameters()
        self.optimizer = make_optimizer(self.trained, lr=cfg.lr, betas=tuple(cfg.betas), eps=cfg.eps,
                                        weight_decay=cfg.weight_decay)
        self.scheduler = get_scheduler(cfg.lr_scheduler, self.optimizer, num_warmup_steps=cfg.warmup_steps,
                                       num_training_steps=self.total_steps)
        floor = getattr(cfg, "lr_min_ratio", 0.0)
        if floor > 0:
            base = self.scheduler.lr_lambdas[0]
            self.scheduler.lr_lambdas[0] = lambda s: max(base(s), floor) if s >= cfg.warmup_steps else base(s)
        self.ema = self.new_ema()

    def restore(self) -> None:
        """``resume``: the last checkpoint's weights, optimizer, schedule, EMA, RNG and counters; the log
        trimmed to its step."""
        from safetensors import SafetensorError

        self.progress = Progress()
        if not self.resume:
            return
        last = self.layout.last
        check_resume_precision(last, self.precision)
        try:
            self.progress = load_training_state(last, self.policy, self.optimizer, self.scheduler, self.ema)
        except (OSError, KeyError, TypeError, RuntimeError, ValueError, SafetensorError) as err:
            raise ValueError(f"{self.layout.state_dir(last)} is damaged, cannot resume: "
                             f"{type(err).__name__}: {' '.join(str(err).split())[:300]}") from None
        self.sync_ema()
        if self.main:
            trim_log(self.layout.log, self.progress.step)
        self.say(f"resumed {self.run_dir} at epoch {self.progress.epoch}, step {self.progress.step}")

    # -------------------------------------------------------------------------------------------- the epochs

    def describe(self) -> str:
        """The progress bar's title."""
        return f"train {self.run.preset} on {self.run.task or self.data_path.name}"

    def loop(self) -> None:
        """The epochs until the run's steps, epochs or time budget are spent (or ``stop_after_epochs``)."""
        from tqdm.auto import tqdm

        p, cfg = self.progress, self.cfg
        self.model = self.acc.prepare_model(self.policy) if self.acc.num_processes > 1 else self.policy
        self.clock = RunClock(p, cfg)
        budget = self.clock.budget
        budget.fit_schedule(self.scheduler, self.total_steps)  # under a time budget the schedule spans the minutes
        self.bar = tqdm(total=None if budget.active else self.total_steps, initial=p.step, desc=self.describe(),
                        disable=not (self.main and cfg.progress), dynamic_ncols=True)
        done = p.step >= self.total_steps or budget.exhausted()
        while not done and p.epoch < cfg.epochs:
            done = self.run_epoch()
            stopping, final, eval_due = self.clock.end_epoch(cfg, p, self.stop_after_epochs, done)
            improved = self.main and eval_due and self.evaluate(p.epoch)
            if self.main and checkpoint_due(cfg, p.epoch, final, improved):
                self.checkpoint(with_best=improved or not cfg.eval_every)
            self.acc.wait_for_everyone()
            if stopping:
                break
        self.bar.close()
        self.logger.close()

    def run_epoch(self) -> bool:
        """One pass over the windows in the epoch's order, ``grad_accum`` batches per optimizer step; True
        when the run is done (its steps, or its time budget, spent)."""
        cfg, p, budget = self.cfg, self.progress, self.clock.budget
        epoch = p.epoch
        order = self.clock.start_epoch(cfg.seed, epoch, self.n_windows)
        self.policy.train()
        batches = [order[i:i + cfg.batch_size] for i in range(0, self.n_windows, cfg.batch_size)]
        for start in range(0, len(batches), self.grad_accum):
            loss = self.accumulate(batches[start:start + self.grad_accum])
            extra = self.optimizer_step()
            p.step += 1
            self.bar.update(1)
            # every rank stops on the main process's clock, so the replicas stay in step
            out_of_time = budget.active and _agree(self.acc, budget.exhausted())
            done = p.step >= self.total_steps or out_of_time
            if p.step % cfg.log_every == 0 or done:
                log_step(self.bar, self.logger, p, epoch, self.clock.rate(p), self.scheduler, loss,
                         self.log_digits, **{k: float(v) for k, v in extra.items()})
            if done:
                return True
        return False

    def accumulate(self, group: list) -> torch.Tensor:
        """Forward and backward over one optimizer step's batches; returns the last batch's loss."""
        rank, world = self.acc.process_index, self.acc.num_processes
        for j, idx in enumerate(group):
            mine = idx[rank::world]
            batch = self.train_set.get_batch(mine)
            if self.acc.device.type != "cpu":
                batch = {k: v.to(self.acc.device, non_blocking=True) for k, v in batch.items()}
            # DDP averages gradients over processes; weigh each shard so the result is the mean over the
            # whole global batch, and divide by the accumulation count.
            weight = len(mine) / len(idx) * world / len(group)
            last = j == len(group) - 1
            with self.acc.no_sync(self.model) if (world > 1 and not last) else contextlib.nullcontext():
                with autocast(self.acc.device, self.precision):  # the forward only; backward follows its dtypes
                    loss = self.loss(batch)
                (loss * weight).backward()
        return loss

    def loss(self, batch: dict) -> torch.Tensor:
        """The policy's own training loss (its ``forward``, which DDP wraps)."""
        return self.model(batch)

    def optimizer_step(self) -> dict:
        """Step the optimizer, the schedule and the EMA; returns what the log adds for the step."""
        self.optimizer.step()
        self.scheduler.step()
        self.optimizer.zero_grad(set_to_none=True)
        if self.ema is not None:
            self.ema.step(self.policy.parameters())
        return {}

    # -------------------------------------------------------------------------------------------- between epochs

    def sync_ema(self) -> None:
        """The EMA weights into ``ema_policy`` (done before it is evaluated or saved)."""
        if self.ema is not None:
            self.ema.copy_to(self.ema_policy.parameters())

    def evaluate(self, epoch: int) -> bool:
        """Evaluate the saved weights (in the simulator, or offline on a recorded dataset's held-out episodes)
        into the history and the log; True when it is the best so far."""
        cfg = self.cfg
        self.sync_ema()
        if self.recorded:
            return record_offline_eval(self.progress, self.logger, self.say, epoch, self.saved,
                                       self.train_set.buffer, self.held_out, cfg.eval_seed)
        from ..evaluate import DiffusionChunkPolicy, rollout

        res, _ = rollout(DiffusionChunkPolicy(self.saved), self.run.task, cfg.eval_episodes, envs=cfg.eval_envs,
                         seed=cfg.eval_seed, num_points=self.policy_config.num_points, progress=False)
        return record_eval(self.progress, self.logger, self.say, epoch, res)

    def checkpoint(self, with_best: bool) -> None:
        """``checkpoints/last`` with the training state (what ``--resume`` needs), and ``best`` without."""
        self.sync_ema()
        state = (self.policy, self.ema_policy, self.optimizer, self.scheduler, self.ema, self.progress)
        save_checkpoint(self.layout.last, *state, with_state=True, extra_config=self.camera,
                        precision=self.precision)
        if with_best:
            save_checkpoint(self.layout.best, *state, with_state=False, extra_config=self.camera)

    # -------------------------------------------------------------------------------------------- the end

    def summary(self) -> dict:
        """What the run did: steps, evaluations, SR_K, times, the replicas' checksums, the machine; a recorded
        dataset's run adds the final offline evaluation of the saved weights."""
        p, cfg, acc, budget = self.progress, self.cfg, self.acc, self.clock.budget
        world = acc.num_processes
        # One number per process: equal values show the replicas trained in step.
        checksum = torch.stack([q.detach().double().sum() for q in self.policy.parameters()]).sum().reshape(1)
        per_rank = acc.gather(checksum.to(acc.device)).cpu().tolist() if world > 1 else checksum.tolist()
        summary = {"run_dir": str(self.run_dir), "steps": p.step, "epochs": p.epoch, "eval_history": p.eval_history,
                   **({} if self.recorded else {f"SR_{k}": sr_k(p.eval_history, k) for k in (1, 3, 5)}),
                   "train_seconds": p.train_seconds, "train_cpu_seconds": p.train_cpu_seconds,
                   **({"max_minutes": cfg.max_minutes, "budget_clock": cfg.budget_clock} if budget.active else {}),
                   "wall_seconds": time.perf_counter() - self.t_start,
                   "world_size": world, "param_checksum_per_rank": per_rank, "precision": self.precision,
                   "checkpoint": str(self.layout.last) if self.layout.last.is_dir() else None}
        if self.main and self.recorded:
            self.sync_ema()
            summary.update(final_offline_eval(self.run, self.layout, self.saved, self.train_set.buffer,
                                              self.held_out, self.say))
        if self.main:
            summary["machine"] = machine_facts(acc.device)
        return summary
