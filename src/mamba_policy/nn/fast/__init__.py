"""CPU speed paths beside the plain modules in ``nn``, switched on explicitly with :func:`use_fast_paths`.

The plain modules are the math. Each fast path is a subclass of one plain module that computes the same
values (and gradients) faster at this project's shapes: 1–32-step horizons, 1–2 steps at the UNet's deepest
levels, a few thousand points per cloud. Switching swaps a module's ``__class__`` between the plain class
and its fast subclass, so parameters, buffers and ``state_dict`` keys are untouched and checkpoints load
either way. A fast module reads the names of the paths it must leave off from ``_fast_skip``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Collection, Iterator

from torch import nn

FAST_PATHS: dict[str, str] = {
    "conv_matrix": "SameConv1d / Downsample1d / Upsample1d at 1–2 steps as one matmul over the flattened input",
    "conv_taps": "SameConv1d shorter than its padding: only the kernel taps that meet data",
    "attention_fold": "one-token attention for inference: value and output projections folded into one matrix",
    "depthwise_shifts": "the mixers' depthwise conv as k shifted multiply-adds over (b, L, c) tokens",
    "scan_one_step": "Mamba-1 scan at L = 1 from a zero state in closed form",
    "scan_two_step": "Mamba-1 scan at L = 2 from a zero state in closed form, with a hand-written backward",
    "scan_backward": "Mamba-1 scan under autograd with a hand-written backward",
    "cuda_scan": "Mamba-1 scan on CUDA with mamba_ssm's fused kernel, when it imports",
    "pointnet_pool": "PointNet max-pool in cache-sized chunks, backward through the winning points only",
}

_FAST: dict[type, type] = {}  # plain class -> its fast subclass
_PLAIN: dict[type, type] = {}  # fast subclass -> its plain class


def fast_path(plain: type[nn.Module], *paths: str):
    """Class decorator: the decorated subclass of ``plain`` is its fast version, implementing ``paths``."""
    unknown = set(paths) - set(FAST_PATHS)
    if unknown:
        raise ValueError(f"unknown fast paths {sorted(unknown)}")

    def register(cls: type) -> type:
        cls.fast_paths = tuple(paths)
        _FAST[plain], _PLAIN[cls] = cls, plain
        return cls
    return register


def _load() -> None:
    from . import attention, conv, mixers, pointnet  # noqa: F401  (each registers its classes)


def use_fast_paths(module: nn.Module, enabled: bool = True, skip: Collection[str] = ()) -> nn.Module:
    """Switch every submodule of ``module`` that has a fast path to it (``enabled=False``: back to the
    plain classes), in place, and return ``module``. Paths named in ``skip`` stay off; a module all of whose
    paths are skipped stays plain. Idempotent; each call sets the full state."""
    _load()
    skip = frozenset(skip)
    unknown = skip - set(FAST_PATHS)
    if unknown:
        raise ValueError(f"unknown fast paths {sorted(unknown)}; choose from {sorted(FAST_PATHS)}")
    for m in module.modules():
        plain = _PLAIN.get(type(m), type(m))
        fast = _FAST.get(plain)
        if fast is None:
            continue
        off = skip.intersection(fast.fast_paths)
        if enabled and len(off) < len(fast.fast_paths):
            m.__class__, m._fast_skip = fast, off
        else:
            m.__class__ = plain
            m.__dict__.pop("_fast_skip", None)
    return module


def enabled_paths(module: nn.Module) -> set[str]:
    """The fast paths some submodule of ``module`` runs now."""
    return {p for m in module.modules() if type(m) in _PLAIN
            for p in type(m).fast_paths if p not in m._fast_skip}


@contextlib.contextmanager
def _switched(module: nn.Module, enabled: bool, skip: Collection[str]) -> Iterator[nn.Module]:
    saved = [(m, type(m), m.__dict__.get("_fast_skip")) for m in module.modules()]
    use_fast_paths(module, enabled, skip)
    try:
        yield module
    finally:
        for m, cls, off in saved:
            m.__class__ = cls
            if off is None:
                m.__dict__.pop("_fast_skip", None)
            else:
                m._fast_skip = off


def plain_paths(module: nn.Module, keep: Collection[str] = ()):
    """Context manager: inside it ``module`` runs the plain computation (the paths named in ``keep`` on,
    all others off); on exit every submodule gets back the class and paths it had."""
    keep = frozenset(keep)
    return _switched(module, bool(keep), frozenset(FAST_PATHS) - keep)


def fast_paths(module: nn.Module, skip: Collection[str] = ()):
    """Context manager: inside it ``module`` runs every fast path but those in ``skip``; restored on exit."""
    return _switched(module, True, skip)


__all__ = ["FAST_PATHS", "use_fast_paths", "plain_paths", "fast_paths", "enabled_paths", "fast_path"]
