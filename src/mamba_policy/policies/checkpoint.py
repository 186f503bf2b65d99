"""A policy checkpoint on disk: ``config.json`` + ``model.safetensors`` + ``normalizer.safetensors``.

Every family saves and loads through here, so the format, its atomic write and every check on a file from
somewhere else (a truncated download, a hostile header) are one piece of code. Nothing is ever unpickled.
``config.json`` records the family in ``policy.type``; files written before families existed have none and
are diffusion checkpoints.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from ..config import PolicyConfig
from ..fileio import replace_dir, temp_dir_beside
from ..normalizer import LinearNormalizer
from . import policy_class  # the registry: each family checks its own config

CHECKPOINT_FORMAT = 1
CHECKPOINT_FILES = ("config.json", "model.safetensors", "normalizer.safetensors")


def write_checkpoint(policy: nn.Module, directory: str | os.PathLike) -> Path:
    """Write ``policy``'s config, weights (without the normalizer) and normalizer atomically into ``directory``."""
    from safetensors.torch import save_file

    if not policy.normalizer.keys:
        raise ValueError("the normalizer is not fitted; fit it on the demonstrations before saving")
    target = Path(directory)
    tmp = temp_dir_beside(target)
    try:
        state = {k: v.detach().contiguous().cpu() for k, v in policy.state_dict().items()
                 if not k.startswith("normalizer.")}
        save_file(state, str(tmp / "model.safetensors"), metadata={"format": "pt"})
        save_file(policy.normalizer.to_tensors(), str(tmp / "normalizer.safetensors"))
        meta = {"format_version": CHECKPOINT_FORMAT, "policy": policy.config.to_dict()}
        (tmp / "config.json").write_text(json.dumps(meta, indent=2))
        replace_dir(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return target


def checkpoint_root(directory: Any) -> Path:
    """``directory`` as a checkpoint folder holding every file, or an error naming the first one missing."""
    if not isinstance(directory, (str, os.PathLike)):
        raise ValueError(f"directory must be the path of a checkpoint folder, got {type(directory).__name__}")
    root = Path(directory)
    for name in CHECKPOINT_FILES:
        if not (root / name).is_file():
            raise FileNotFoundError(f"{root} is not a policy checkpoint: {name} is missing")
    return root


def read_config(directory: Any) -> PolicyConfig:
    """The checked config of the checkpoint in ``directory``, of its family's config class."""
    root = checkpoint_root(directory)
    where = root / "config.json"
    try:
        meta = json.loads(where.read_text())
        version = meta.get("format_version") if isinstance(meta, dict) else None
        if version != CHECKPOINT_FORMAT:
            raise ValueError(f"unknown format_version {version!r} (this version reads {CHECKPOINT_FORMAT})")
        config = PolicyConfig.from_dict(meta["policy"])
        policy_class(config.type).check_config(config)
    except RecursionError:
        raise ValueError(f"{where} is not a valid policy config: nested too deeply") from None
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{where} is not a valid policy config: {one_line(err)}") from None
    return config


def read_tensors(root: Path, config: PolicyConfig, device: torch.device) -> tuple[LinearNormalizer, dict[str, Tensor]]:
    """The checkpoint's normalizer (checked against the config's sizes) and its weights on ``device``."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    for name in ("normalizer.safetensors", "model.safetensors"):
        check_safetensors(root / name)
    try:
        tensors = load_file(str(root / "normalizer.safetensors"))
        state = load_file(str(root / "model.safetensors"), device=str(device))
    except (SafetensorError, OSError) as err:
        raise ValueError(f"{root}: cannot read safetensors file: {err}") from None
    normalizer = LinearNormalizer.from_tensors(tensors, where=str(root / "normalizer.safetensors"))
    normalizer.check({"point_cloud": 6 if config.use_pc_color else 3, "agent_pos": config.state_dim,
                      "action": config.action_dim}, str(root / "normalizer.safetensors"))
    return normalizer, state


def check_state(policy: nn.Module, state: Mapping[str, Tensor], where: Path | str) -> None:
    """One line naming the first tensor of ``state`` (weights saved without the normalizer) that is
    missing, unexpected, of another shape than ``policy``'s, or not finite."""
    expected = {k: v for k, v in policy.state_dict().items() if not k.startswith("normalizer.")}
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    if missing or unexpected:
        raise ValueError(f"{where} does not match the config: missing {missing[:5]}, unexpected {unexpected[:5]}")
    for name, want in expected.items():
        got = state[name]
        if tuple(got.shape) != tuple(want.shape):
            raise ValueError(f"{where}: tensor {name} has shape {tuple(got.shape)} but the config makes "
                             f"{tuple(want.shape)}")
        if got.is_floating_point() and not torch.isfinite(got).all():
            raise ValueError(f"{where}: tensor {name} contains NaN or inf")


def check_device(map_location: Any) -> torch.device:
    """``map_location`` as a device this machine has, or a ValueError naming it (torch's own errors about
    pinned memory or a missing driver say nothing about the argument)."""
    try:
        device = torch.device(map_location)
    except (TypeError, RuntimeError, ValueError):
        raise ValueError(f"map_location {map_location!r} is not a device (e.g. 'cpu', 'cuda', 'cuda:1')") from None
    if device.type == "cpu":
        return device
    backend = getattr(torch, device.type, None)
    available = bool(backend is not None and getattr(backend, "is_available", lambda: False)())
    count = backend.device_count() if available and hasattr(backend, "device_count") else int(available)
    if not available:
        raise ValueError(f"map_location {str(map_location)!r}: this machine has no {device.type} device "
                         f"(torch.{device.type}.is_available() is False); use 'cpu'")
    if device.index is not None and device.index >= count:
        raise ValueError(f"map_location {str(map_location)!r}: this machine has {count} {device.type} device(s)")
    return device


# safetensors' dtype names and their sizes in bytes
_SAFETENSORS_BYTES = {"BOOL": 1, "U8": 1, "I8": 1, "F8_E5M2": 1, "F8_E4M3": 1, "I16": 2, "U16": 2, "F16": 2,
                      "BF16": 2, "I32": 4, "U32": 4, "F32": 4, "I64": 8, "U64": 8, "F64": 8}
MAX_SAFETENSORS_HEADER = 100_000_000  # the safetensors format's own limit


def check_safetensors(path: str | os.PathLike) -> None:
    """Check a safetensors file's header against the file's size before any tensor is read: a header
    length, shape or offset that claims more bytes than the file has is named here instead of being
    read until memory runs out."""
    path = Path(path)
    bad = f"{path}: cannot read safetensors file: "
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(8)
        if len(head) < 8:
            raise ValueError(f"{bad}not a safetensors file ({size} bytes, shorter than its 8-byte header length)")
        n = int.from_bytes(head, "little")
        if n > min(size - 8, MAX_SAFETENSORS_HEADER):
            raise ValueError(f"{bad}the header claims {n} bytes but the file has {size - 8} after its length "
                             f"(a truncated or damaged file)")
        raw = f.read(n)
    try:
        header = json.loads(raw)
    except RecursionError:
        raise ValueError(f"{bad}the safetensors header is nested too deeply") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{bad}the safetensors header is not JSON: {one_line(err)}") from None
    if not isinstance(header, dict):
        raise ValueError(f"{bad}the safetensors header is a {type(header).__name__}, not a table of tensors")
    data = size - 8 - n
    for name, entry in header.items():
        if name == "__metadata__":
            continue
        try:
            dtype, shape, (begin, end) = entry["dtype"], entry["shape"], entry["data_offsets"]
            width = _SAFETENSORS_BYTES[dtype]
            if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in (*shape, begin, end)):
                raise TypeError
        except (TypeError, KeyError, ValueError):
            raise ValueError(f"{bad}tensor {name!r} has a malformed header entry {str(entry)[:200]}") from None
        if not begin <= end <= data:
            raise ValueError(f"{bad}tensor {name!r} claims bytes {begin}..{end} but the file holds {data} bytes "
                             f"of tensor data (a truncated or damaged file)")
        if end - begin != math.prod(shape) * width:
            raise ValueError(f"{bad}tensor {name!r} of shape {shape} ({dtype}) needs "
                             f"{math.prod(shape) * width} bytes but its offsets give {end - begin}")


def one_line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__
