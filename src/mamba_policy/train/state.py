"""A checkpoint's training state: online weights, optimizer, scheduler, EMA, step counters and RNG state.

All of it is safetensors + JSON (no pickles), written beside the EMA weights in ``checkpoints/last`` so
``--resume`` continues bit-for-bit. The optimizer's state dict is flattened into named tensors plus its
scalars, because safetensors holds only tensors.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..fileio import WriteFailed, replace_dir, temp_dir_beside, write_failure
from ..layout import STATE_DIR, RunLayout

ONLINE_MODEL = "online_model.safetensors"
OPTIMIZER = "optimizer.safetensors"
RNG_AND_EMA = "rng_and_ema.safetensors"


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
    train_seconds: float = 0.0  # wall time spent training (evaluations and checkpoints excluded)
    train_cpu_seconds: float = 0.0  # the same on the process's CPU clock (train/budget.py)


def save_checkpoint(target: Path, policy, ema_policy, optimizer, scheduler, ema, progress: Progress,
                    with_state: bool, extra_config: dict | None = None, precision: str = "fp32") -> None:
    """``target`` with the saved weights and (``with_state``) the training state; ``precision`` is the
    arithmetic the run trains in (its state is fp32 either way), recorded so a resume can check it."""
    from safetensors.torch import save_file

    tmp = temp_dir_beside(target)
    try:
        saved = (ema_policy or policy).save_pretrained(tmp / "policy")
        for f in saved.iterdir():
            os.replace(f, tmp / f.name)
        saved.rmdir()
        if extra_config:  # e.g. the dataset's camera config and hash, checked by the robot runtime
            cfg_path = tmp / "config.json"
            cfg_path.write_text(json.dumps({**json.loads(cfg_path.read_text()), **extra_config}, indent=2))
        if with_state:
            sd = RunLayout.state_dir(tmp)
            sd.mkdir()
            save_file({k: v.detach().contiguous().cpu() for k, v in policy.state_dict().items()
                       if not k.startswith("normalizer.")}, str(sd / ONLINE_MODEL))
            opt_t, opt_meta = _flatten_optimizer(optimizer)
            save_file(opt_t, str(sd / OPTIMIZER))
            rng = {"torch": torch.get_rng_state()}
            if torch.cuda.is_available():
                rng.update({f"cuda.{i}": st for i, st in enumerate(torch.cuda.get_rng_state_all())})
            if ema is not None:
                rng.update({f"ema.{i}": p.detach().contiguous().cpu() for i, p in enumerate(ema.shadow_params)})
            save_file(rng, str(sd / RNG_AND_EMA))
            meta = {"progress": dataclasses.asdict(progress), "optimizer": opt_meta,
                    "scheduler": scheduler.state_dict(),
                    "ema_optimization_step": None if ema is None else int(ema.optimization_step),
                    "precision": precision}
            (sd / RunLayout.STATE).write_text(json.dumps(meta, indent=1, default=float))
        replace_dir(tmp, target)
    except BaseException as err:
        shutil.rmtree(tmp, ignore_errors=True)
        reason = write_failure(err)
        if reason:
            raise WriteFailed(f"writing the checkpoint {target} failed: {reason}") from None
        raise


class PrecisionMismatch(ValueError):
    """A resume that would continue a run in another arithmetic precision than its checkpoint's."""


def check_resume_precision(ckpt: Path, precision: str) -> None:
    """Refuse, by name, to resume a checkpoint trained in another precision (one without a record is fp32).

    The state itself would load (weights, optimizer and EMA are fp32 in both), but the continuation would
    not be the run's: resuming is bit-for-bit only in the precision the steps so far were taken in."""
    path = RunLayout.state_dir(ckpt) / RunLayout.STATE
    try:
        saved = json.loads(path.read_text()).get("precision", "fp32")
    except (OSError, ValueError, AttributeError):
        return  # missing or unreadable: load_training_state says so
    if saved != precision:
        raise PrecisionMismatch(
            f"{ckpt} was trained with train.precision={saved}, the run asks for {precision}: a resume continues "
            f"bit-for-bit only in the precision it was trained in; resume with train.precision={saved}, or start "
            f"a new run (--out) for {precision}")


def load_training_state(ckpt: Path, policy, optimizer, scheduler, ema) -> Progress:
    from safetensors.torch import load_file

    sd = RunLayout.state_dir(ckpt)
    if not (sd / RunLayout.STATE).is_file():
        raise FileNotFoundError(f"{ckpt} has no {STATE_DIR}/ to resume from")
    meta = json.loads((sd / RunLayout.STATE).read_text())
    result = policy.load_state_dict(load_file(str(sd / ONLINE_MODEL)), strict=False)
    missing = [k for k in result.missing_keys if not k.startswith("normalizer.")]
    if missing or result.unexpected_keys:
        raise ValueError(f"{sd / ONLINE_MODEL} does not match the run's policy: missing {missing[:5]}, "
                         f"unexpected {result.unexpected_keys[:5]}")
    optimizer.load_state_dict(_unflatten_optimizer(load_file(str(sd / OPTIMIZER)), meta["optimizer"]))
    scheduler.load_state_dict(meta["scheduler"])
    rng = load_file(str(sd / RNG_AND_EMA))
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
