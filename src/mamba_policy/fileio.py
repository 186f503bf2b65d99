"""Atomic writes and version stamps shared by every job that writes files.

A reader (or a job resumed after a kill) must never see a half-written checkpoint, dataset or report:
everything is written under a hidden temporary name beside its target and renamed into place.
"""

from __future__ import annotations

import os
import shutil
import uuid
from contextlib import contextmanager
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


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def _leftovers(target: Path, kind: str) -> list[Path]:
    """Dead processes' ``.<name>.<kind>-<pid>-<hex>`` directories beside ``target``, oldest first."""
    prefix = f".{target.name}.{kind}-"
    found = []
    if not target.parent.is_dir():
        return found
    for entry in target.parent.iterdir():
        pid = entry.name[len(prefix):].split("-", 1)[0] if entry.name.startswith(prefix) else ""
        if pid.isdigit() and int(pid) != os.getpid() and not _pid_alive(int(pid)):
            found.append(entry)
    return sorted(found, key=lambda e: e.stat().st_mtime)


def recover_leftovers(target: Path) -> None:
    """Undo what a kill left beside ``target``: a swap killed between its two renames left the old version
    as ``.old-*`` and no target (put back); half-written ``.tmp-*`` and finished ``.old-*`` are deleted."""
    target = Path(target)
    olds = _leftovers(target, "old")
    if olds and not target.exists():
        os.replace(olds.pop(), target)
    for entry in olds + _leftovers(target, "tmp"):
        shutil.rmtree(entry, ignore_errors=True)


def check_writable(target: Path, what: str = "--out") -> None:
    """Fail before any work when ``target`` could not be written: its nearest existing ancestor must be a
    writable directory."""
    target = Path(target)
    probe = target if target.exists() else target.parent
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise ValueError(f"{what} {target} cannot be written: {probe} is not a directory")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ValueError(f"{what} {target} cannot be written: no write permission in {probe}")


@contextmanager
def exclusive(target: Path):
    """Hold ``.<name>.lock`` beside ``target`` for the duration, so two jobs never write one target at
    once; the lock dies with its process, so a kill leaves nothing to clear by hand."""
    import fcntl

    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    lock = target.parent / f".{target.name}.lock"
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            other = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            raise ValueError(f"{target} is being written by another process (pid {other}); "
                             f"wait for it or choose another --out") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        yield
        os.unlink(lock)
    finally:
        os.close(fd)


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
