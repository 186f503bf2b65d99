"""The training loop (docs/reference.md §2.4): AdamW over all parameters, a cosine schedule with linear
warm-up stepped per optimizer step, an EMA copy of the weights that is what gets evaluated and saved, periodic
closed-loop evaluations whose best-K means are the paper's SR_K.

Resuming is bit-for-bit: the data order of epoch e depends only on (seed, e) and checkpoints are taken at
epoch boundaries. Runs under ``accelerate launch`` for DDP: each process takes its share of every global batch.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from ..fileio import WriteFailed, atomic_write_text, check_writable, exclusive, recover_leftovers, write_failure
from ..layout import RunLayout
from .config import RunConfig, check_run_config, default_data_path
from .budget import Budget, TrainClock, minutes_crossed
from .state import Progress, load_training_state, save_checkpoint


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


class _Logger:
    """``log.jsonl`` (and TensorBoard when installed). A line the disk refuses is taken back whole, so the
    log never ends in half a line that a resumed run would append after."""

    def __init__(self, layout: RunLayout, enabled: bool) -> None:
        self.enabled = enabled
        self.path = layout.log
        self.tb = None
        self.fd = None
        if enabled:
            self.fd = os.open(layout.log, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(layout.tensorboard))
            except Exception:  # tensorboard missing: JSONL still records everything
                self.tb = None

    def log(self, step: int, **values: Any) -> None:
        if not self.enabled:
            return
        line = (json.dumps({"step": step, "time": time.time(), **values}) + "\n").encode()
        size = os.fstat(self.fd).st_size
        try:
            view = memoryview(line)
            while view:
                view = view[os.write(self.fd, view):]
        except OSError as err:
            os.ftruncate(self.fd, size)
            reason = write_failure(err)
            if reason:
                raise WriteFailed(f"writing {self.path} failed: {reason}") from None
            raise
        if self.tb is not None:
            for k, v in values.items():
                if isinstance(v, (int, float)) and not isinstance(v, bool):
                    self.tb.add_scalar(k, v, step)

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None
        if self.tb is not None:
            tb, self.tb = self.tb, None
            tb.close()


def trim_log(path: Path, step: int) -> None:
    """Drop what a stopped run logged after its last checkpoint (and any unreadable line): the resumed run
    logs those steps again."""
    if not path.is_file():
        return
    kept, dropped = [], False
    for line in path.read_text(errors="replace").splitlines():
        try:
            ok = json.loads(line)["step"] <= step
        except (ValueError, TypeError, KeyError):
            ok = False
        kept.append(line) if ok else None
        dropped = dropped or not ok
    if dropped:
        atomic_write_text(path, "".join(f"{ln}\n" for ln in kept))


def _is_main_rank() -> bool:
    """Whether this process is the one that writes (rank 0 under ``accelerate launch``, or alone)."""
    return os.environ.get("RANK", "0") in ("", "0")


def run_lock(run_dir: Path, what: str = "--out", reentrant: bool = False):
    """The run directory's lock, taken by the process that writes (the others of an ``accelerate launch``
    write nothing, and wait for it at the process group's start)."""
    if not _is_main_rank():
        return contextlib.nullcontext()
    return exclusive(Path(run_dir), what, reentrant=reentrant)


def _same_spec(layout: RunLayout, run) -> bool:
    try:
        return json.loads(layout.run_spec.read_text()) == json.loads(json.dumps(dataclasses.asdict(run)))
    except (OSError, ValueError):
        return False


def start_fresh(layout: RunLayout, run, resume: bool) -> None:
    """A new run never lands on another: a directory holding a run is refused, except the same run killed
    before its first checkpoint, whose leftovers (log, TensorBoard files) are cleared to start it over."""
    import shutil

    if resume or not layout.run_spec.exists():
        return
    if layout.last_state.is_file() or not _same_spec(layout, run):
        raise ValueError(f"{layout.root} already holds a run; use --resume {layout.root} or another --out")
    for path in (layout.log, layout.summary):
        path.unlink(missing_ok=True)
    for path in (layout.tensorboard, layout.checkpoints):
        shutil.rmtree(path, ignore_errors=True)


def failed_write(err: BaseException, layout: RunLayout, ours: bool, created: bool, command: str = "train"
                 ) -> OSError | None:
    """A write the disk refused, as one error that says what is kept and how to go on. Before the first
    checkpoint a new run's files (``ours``: the directory held no run when it started) are taken away, and
    the directory if the run made it; a run started over by ``--resume`` keeps its run.json. None: not a
    failed write."""
    import shutil

    if isinstance(err, WriteFailed):
        what = str(err)
    elif write_failure(err):
        what = f"writing in {layout.root} failed: {write_failure(err)}"
    else:
        return None
    if layout.last_state.is_file():
        try:
            step = f" (step {json.loads(layout.last_state.read_text())['progress']['step']})"
        except (OSError, ValueError, KeyError, TypeError):
            step = ""
        return WriteFailed(f"{what}; the last checkpoint {layout.last}{step} is kept: free space and continue "
                           f"with `mamba-policy {command} --resume {layout.root}`")
    if not ours:
        return WriteFailed(f"{what}; {layout.root} has no checkpoint yet: free space and start it again with "
                           f"`mamba-policy {command} --resume {layout.root}`")
    for path in (layout.run_spec, layout.log, layout.summary):
        path.unlink(missing_ok=True)
    for path in (layout.tensorboard, layout.checkpoints):
        shutil.rmtree(path, ignore_errors=True)
    if created:
        try:
            layout.root.rmdir()
        except OSError:
            pass
    return WriteFailed(f"{what}; nothing of the run is left in {layout.root}: free space and start it again")


# ------------------------------------------------------------------------------------------------ the loop


def train(run: RunConfig, run_dir: str | os.PathLike, resume: bool = False, stop_after_epochs: int | None = None
          ) -> dict:
    """Train (or resume) a run; returns a summary. ``stop_after_epochs`` ends early (tests, budgets).

    The run directory is locked for the whole run (a second job into it is refused, naming this one's pid);
    a write the disk refuses ends it with the last checkpoint kept, resumable."""
    check_run_config(run)
    return guarded_run(Path(run_dir), resume, lambda: _train(run, Path(run_dir), resume, stop_after_epochs))


def guarded_run(run_dir: Path, resume: bool, body: Callable[[], dict], command: str = "train") -> dict:
    """``body()`` as one job of a run directory: under its lock, and a write the disk refuses ends it with
    the last checkpoint kept (``failed_write``), shared by ``train`` and ``distill``."""
    check_writable(run_dir)
    main = _is_main_rank()
    with run_lock(run_dir, reentrant=True):
        created = not run_dir.exists()
        ours = not resume and not RunLayout(run_dir).run_spec.exists()
        try:
            return body()
        except Exception as err:
            failed = failed_write(err, RunLayout(run_dir), ours, created, command) if main else None
            if failed is None:
                raise
            raise failed from None


def _train(run: RunConfig, run_dir: Path, resume: bool, stop_after_epochs: int | None) -> dict:
    from accelerate import Accelerator, DistributedDataParallelKwargs
    from diffusers.optimization import get_scheduler
    from tqdm.auto import tqdm

    from ..allocator import keep_freed_memory
    from ..data.dataset import WindowSpec, make_datasets
    from ..policy import DiffusionPolicy

    t_start = time.perf_counter()
    cfg = run.train
    for ckpt in (RunLayout(run_dir).last, RunLayout(run_dir).best):
        recover_leftovers(ckpt)  # a kill between the two renames of a checkpoint swap
    if resume:
        data = data_path_of(run)
        if not data.exists():
            raise FileNotFoundError(f"the run's demonstrations {data} are gone (moved or deleted); resuming "
                                    f"needs the same data: put them back or edit 'data' in {RunLayout(run_dir).run_spec}")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    keep_freed_memory()  # no page faults on every step's activations (allocator.py)
    # At sequence length 1 a scan never uses its decay A (the state starts at zero), so the mid blocks'
    # A_log get no gradient; DDP must be told that some parameters may be unused.
    acc = Accelerator(cpu=not torch.cuda.is_available(),
                      kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=True)])
    main = acc.is_main_process
    run_dir = Path(run_dir)
    layout = RunLayout(run_dir)
    say = (lambda *a: print(*a, flush=True)) if main else (lambda *a: None)

    data_path = ensure_demos(run, say) if main else None
    acc.wait_for_everyone()
    data_path = data_path or data_path_of(run)
    camera = dataset_camera(data_path)  # real data: the checkpoint records the camera its clouds came from
    pc = run.policy
    train_set, val_set = make_datasets(data_path, WindowSpec(pc.horizon, pc.n_obs_steps, pc.n_action_steps),
                                       cfg.val_ratio, cfg.max_train_episodes, pc.use_pc_color)
    check_demos_match(train_set, run, data_path)
    recorded = run.task is None  # no simulator: evaluated offline on held-out episodes
    held_out: list[int] = []
    if recorded:
        held_out = [] if val_set is None else [int(e) for e in val_set.episodes]
        camera = recorded_setup(run, data_path, [int(e) for e in train_set.episodes], held_out, resume)
    normalizer_data = train_set.normalizer_data()  # refuses outliers, before anything is written
    if main:
        start_fresh(layout, run, resume)
    if main:  # only now: a refused run leaves no directory behind
        run_dir.mkdir(parents=True, exist_ok=True)
    if main and not resume:
        atomic_write_text(layout.run_spec, json.dumps(dataclasses.asdict(run), indent=2))

    torch.manual_seed(cfg.seed)
    policy = DiffusionPolicy(pc)
    policy.normalizer.fit(normalizer_data)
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
    if total_steps <= 0:
        raise ValueError(f"{data_path}: no training windows ({n_windows}), nothing to train on")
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
    last_dir, best_dir = layout.last, layout.best
    if resume:
        from safetensors import SafetensorError

        try:
            progress = load_training_state(last_dir, policy, optimizer, scheduler, ema)
        except (OSError, KeyError, TypeError, RuntimeError, ValueError, SafetensorError) as err:
            raise ValueError(f"{layout.state_dir(last_dir)} is damaged, cannot resume: "
                             f"{type(err).__name__}: {' '.join(str(err).split())[:300]}") from None
        if main:
            trim_log(layout.log, progress.step)
        say(f"resumed {run_dir} at epoch {progress.epoch}, step {progress.step}")
    model = acc.prepare_model(policy) if acc.num_processes > 1 else policy
    logger = _Logger(layout, main)

    def sync_ema() -> None:
        if ema is not None:
            ema.copy_to(ema_policy.parameters())

    def checkpoint(with_best: bool) -> None:
        if not main:
            return
        sync_ema()
        save_checkpoint(last_dir, policy, ema_policy, optimizer, scheduler, ema, progress, with_state=True,
                        extra_config=camera)
        if with_best:
            save_checkpoint(best_dir, policy, ema_policy, optimizer, scheduler, ema, progress, with_state=False,
                            extra_config=camera)

    def evaluate_now(epoch: int) -> bool:
        sync_ema()
        if recorded:
            return record_offline_eval(progress, logger, say, epoch, ema_policy or policy, train_set.buffer,
                                       held_out, cfg.eval_seed)
        from ..evaluate import DiffusionChunkPolicy, rollout

        res, _ = rollout(DiffusionChunkPolicy(ema_policy or policy), run.task, cfg.eval_episodes,
                         envs=cfg.eval_envs, seed=cfg.eval_seed, num_points=pc.num_points, progress=False)
        return record_eval(progress, logger, say, epoch, res)

    rank, world = acc.process_index, acc.num_processes
    clock = RunClock(progress, cfg)
    budget = clock.budget
    budget.fit_schedule(scheduler, total_steps)  # under a time budget the schedule spans the minutes
    bar = tqdm(total=None if budget.active else total_steps, initial=progress.step,
               desc=f"train {run.preset} on {run.task or data_path.name}", disable=not (main and cfg.progress),
               dynamic_ncols=True)
    done = progress.step >= total_steps or budget.exhausted()
    while not done and progress.epoch < cfg.epochs:
        epoch = progress.epoch
        order = clock.start_epoch(cfg.seed, epoch, n_windows)
        policy.train()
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
            # every rank stops on the main process's clock, so the replicas stay in step
            out_of_time = budget.active and _agree(acc, budget.exhausted())
            if progress.step >= total_steps or out_of_time:
                done = True
            if progress.step % cfg.log_every == 0 or done:
                log_step(bar, logger, progress, epoch, clock.rate(progress), scheduler, loss)
            if done:
                break
        stopping, final, eval_due = clock.end_epoch(cfg, progress, stop_after_epochs, done)
        epoch = progress.epoch
        improved = main and eval_due and evaluate_now(epoch)
        if main and checkpoint_due(cfg, epoch, final, improved):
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
               **({} if recorded else {f"SR_{k}": sr_k(progress.eval_history, k) for k in (1, 3, 5)}),
               "train_seconds": progress.train_seconds, "train_cpu_seconds": progress.train_cpu_seconds,
               **({"max_minutes": cfg.max_minutes, "budget_clock": cfg.budget_clock} if budget.active else {}),
               "wall_seconds": time.perf_counter() - t_start,
               "world_size": world, "param_checksum_per_rank": per_rank,
               "checkpoint": str(last_dir) if last_dir.is_dir() else None}
    if main and recorded:
        sync_ema()
        summary.update(final_offline_eval(run, layout, ema_policy or policy, train_set.buffer, held_out, say))
    if main:
        from ..bench_measure import machine_facts

        summary["machine"] = machine_facts(acc.device)
        atomic_write_text(layout.summary, json.dumps(summary, indent=2))
    return summary
