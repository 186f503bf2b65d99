"""Arithmetic precision: fp32, or bf16 matmuls and convolutions under autocast where the hardware has them.

A leaf module (torch and the standard library only), shared by training (``train.precision``), the torch
backend (``--precision bf16``), the bench and ``doctor``. Under bf16 only the ops autocast lists (matmuls,
linear layers, convolutions) run in bf16; the parameters, gradients, optimizer and EMA stay fp32 (autocast
casts a copy of each weight per forward), and so do the normaliser, the loss and the samplers' update
arithmetic, which are elementwise ops on fp32 tensors. What must stay fp32 for accuracy turns autocast off
itself: the selective scans (``nn/mixers.py``).
"""

from __future__ import annotations

import contextlib

import torch

PRECISIONS = ("fp32", "bf16")  # what training and the torch backend run in


def check_precision(precision: str, allowed: tuple[str, ...] = PRECISIONS, what: str = "precision") -> str:
    if precision not in allowed:
        raise ValueError(f"unknown {what} {precision!r}; choose one of {', '.join(allowed)}")
    return precision


def cpu_flags() -> set[str]:
    """The CPU's feature flags from /proc/cpuinfo (empty where there is none)."""
    try:
        with open("/proc/cpuinfo") as f:
            return set(next((line for line in f if line.startswith("flags")), "").split(":", 1)[-1].split())
    except OSError:
        return set()


def cpu_bf16() -> dict:
    """What this CPU has for bf16: native bf16 dot products (``avx512_bf16``), AMX tiles (``amx_bf16``), and
    whether oneDNN says bf16 kernels are supported. Without the first two, bf16 is emulated and slower."""
    flags = cpu_flags()
    try:
        onednn = bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        onednn = False
    return {"avx512_bf16": "avx512_bf16" in flags, "amx_bf16": "amx_bf16" in flags, "onednn_bf16": onednn,
            "native": ("avx512_bf16" in flags or "amx_bf16" in flags) and onednn}


def device_has_bf16(device) -> bool:
    """Whether bf16 matmuls are native on ``device``: a CUDA GPU that supports them, or a CPU with
    ``avx512_bf16`` or AMX."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    return cpu_bf16()["native"]


def recommended_precision(device="cpu") -> str:
    """bf16 where it is native on ``device`` (docs/efficiency.md measures the gain), else fp32."""
    return "bf16" if device_has_bf16(device) else "fp32"


def autocast(device, precision: str):
    """A context in which ``precision`` holds: bf16 autocast on ``device``'s type, or nothing for fp32."""
    if check_precision(precision) == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16)

