"""Atomic writes and version stamps shared by every job that writes files.

A reader (or a job resumed after a kill) must never see a half-written checkpoint, dataset or report:
everything is written under a hidden temporary name beside its target and renamed into place.
"""

from __future__ import annotations

import errno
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
    if target.is_symlink():  # written through: the link stays a link, what it points to is replaced
        link, target = target, Path(os.path.realpath(target))
        if target.exists() and os.stat(tmp).st_dev != os.stat(target).st_dev:
            raise OSError(f"{link} links to {target} on another file system, where it cannot be replaced "
                          f"atomically; write to {target} directly")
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


_HELD: dict[str, int] = {}  # lock path -> fd, for the locks this process holds


def _make_parents(directory: Path) -> list[Path]:
    """``mkdir -p``; returns the directories it made, deepest last, so a refusal can take them away."""
    made = []
    for d in reversed([directory, *directory.parents]):
        if not d.exists():
            try:
                d.mkdir()
                made.append(d)
            except FileExistsError:
                pass
    return made


def _remove_if_empty(dirs: list[Path]) -> None:
    for d in reversed(dirs):
        try:
            d.rmdir()
        except OSError:  # no longer empty: it holds what the job wrote
            return


def lock_path(target: Path) -> Path:
    """Where :func:`exclusive` keeps the lock of ``target``: ``.<name>.lock`` beside it."""
    target = Path(target)
    return target.parent / f".{target.name}.lock"


@contextmanager
def exclusive(target: Path, what: str = "--out", reentrant: bool = False):
    """Hold ``.<name>.lock`` beside ``target`` for the duration, so two jobs never write one target at
    once. The lock is an flock, so it dies with its process: a lock file left by a killed job is taken over
    with nothing to clear by hand. ``reentrant``: a lock this process already holds through another call
    is fine (the job called by the command that took it); otherwise it is refused like anyone's. A refusal
    leaves nothing behind, not even the directories made for the lock."""
    import fcntl

    target = Path(target)
    lock = lock_path(target)
    key = os.path.abspath(lock)
    if reentrant and key in _HELD:
        yield
        return
    made = _make_parents(target.parent)
    while True:
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        except BaseException:
            _remove_if_empty(made)
            raise
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            other = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            _remove_if_empty(made)
            raise ValueError(f"{target} is being written by another process (pid {other}); "
                             f"wait for it or choose another {what}") from None
        try:  # the holder may have unlinked the file between our open and our flock: lock the one there now
            same = os.stat(lock).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    _HELD[key] = fd
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        yield
    finally:
        del _HELD[key]
        try:
            os.unlink(lock)  # while still holding it, so nobody locks a file about to vanish unnoticed
        except FileNotFoundError:
            pass
        os.close(fd)
        _remove_if_empty(made)


class WriteFailed(OSError):
    """A write the filesystem refused, with the file named: bad input to the CLI (one line, exit 2)."""


WRITE_ERRNOS = {errno.ENOSPC, errno.EFBIG, errno.EDQUOT, errno.EROFS, errno.EIO}


def write_failure(err: BaseException) -> str | None:
    """What went wrong when ``err`` is a write the filesystem refused (disk full, file-size limit, quota,
    read-only), as a short phrase; None for any other error. safetensors reports these as its own error
    type with the OS error in its message."""
    if isinstance(err, OSError) and err.errno in WRITE_ERRNOS:
        return os.strerror(err.errno)
    if type(err).__name__ == "SafetensorError":
        text = str(err)
        for code in WRITE_ERRNOS:
            if f"os error {code})" in text:
                return os.strerror(code)
    return None


def atomic_write_text(path: Path, text: str) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    except BaseException as err:
        tmp.unlink(missing_ok=True)
        reason = write_failure(err)
        if reason:
            raise WriteFailed(f"writing {path} failed: {reason}") from None
        raise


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
