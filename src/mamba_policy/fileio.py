"""Atomic writes and version stamps shared by every job that writes files.

A reader (or a job resumed after a kill) must never see a half-written checkpoint, dataset or report:
everything is written under a hidden temporary name beside its target and renamed into place.
"""

from __future__ import annotations

import os
import shutil
import uuid
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path


def replace_dir(tmp: Path, target: Path) -> None:
    """Move the finished directory ``tmp`` to ``target``; an old target is moved aside first and deleted
    only after the swap (and put back if the swap fails)."""
    tmp, target = Path(tmp), Path(target)
    if not target.exists():
        os.replace(tmp, target)
        return
    old = target.parent / f".{target.name}.old-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    os.replace(target, old)
    try:
        os.replace(tmp, target)
    except BaseException:
        os.replace(old, target)
        raise
    shutil.rmtree(old, ignore_errors=True)


def temp_dir_beside(target: Path) -> Path:
    """A fresh hidden directory next to ``target`` (same filesystem, so the final rename is atomic)."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.parent / f".{target.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    return tmp


def atomic_write_text(path: Path, text: str) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


CORE_PACKAGES = ("mamba-policy", "torch", "numpy", "diffusers", "mujoco", "metaworld", "gymnasium", "zarr",
                 "numcodecs", "fpsample")


def package_versions(names: tuple[str, ...] = CORE_PACKAGES) -> dict[str, str]:
    out = {}
    for name in names:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out
