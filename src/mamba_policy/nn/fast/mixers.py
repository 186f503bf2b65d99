"""The mixers' fast paths: depthwise convs as shifted multiply-adds, Mamba-1's fast scans, and on CUDA
mamba_ssm's fused selective scan when it imports (never required)."""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from ..mixers import BiMamba, Hydra, Mamba, Mamba2
from . import fast_path
from .scan import selective_scan

try:  # optional CUDA kernels
    from mamba_ssm.ops.selective_scan_interface import selective_scan_fn as _cuda_selective_scan
except Exception:  # pragma: no cover - absent on CPU machines
    _cuda_selective_scan = None


def depthwise_conv(x: Tensor, conv: nn.Conv1d, left: int) -> Tensor:
    """A depthwise Conv1d over (b, L, c) tokens as k shifted multiply-adds: y_t = bias + Σ_j w_j · x_{t−left+j},
    zeros outside [0, L). ``left`` = k − 1 is the causal conv; k // 2 is a centred one (Hydra).

    Same result as ``conv(x.transpose(1, 2))`` cut to L steps, without the transposes; at 1–32-step
    sequences oneDNN's depthwise conv (above all its backward) costs far more than these few products.
    """
    L = x.shape[1]
    w = conv.weight[:, 0, :]  # (c, k)
    y = None
    for j in range(w.shape[1]):
        s = left - j  # this tap reads x_{t−s}
        if abs(s) >= L:
            continue  # it only ever meets padding
        if s > 0:
            term = F.pad(x[:, : L - s], (0, 0, s, 0)) * w[:, j]
        elif s < 0:
            term = F.pad(x[:, -s:], (0, 0, 0, -s)) * w[:, j]
        else:
            term = x * w[:, j]
        y = term if y is None else y + term
    return y + conv.bias if conv.bias is not None else y


class _ShiftedConv:
    def _depthwise(self, x: Tensor, conv: nn.Conv1d) -> Tensor:
        if "depthwise_shifts" in self._fast_skip:
            return super()._depthwise(x, conv)
        return depthwise_conv(x, conv, conv.padding[0])


class _FastMamba1(_ShiftedConv):
    def scan(self, x, dt, A, B, C, D=None):  # a method: ``m.scan = f`` on an instance still overrides it
        return selective_scan(x, dt, A, B, C, D, skip=self._fast_skip)

    def _scan(self, x: Tensor, dt: Tensor, dt_proj: nn.Linear, A: Tensor, B: Tensor, C: Tensor, D: Tensor) -> Tensor:
        if "cuda_scan" in self._fast_skip or _cuda_selective_scan is None or not x.is_cuda:
            return super()._scan(x, dt, dt_proj, A, B, C, D)
        return _cuda_selective_scan(  # softplus(dt_proj(dt)) inside the kernel
            x.transpose(1, 2).contiguous(), (dt @ dt_proj.weight.t()).transpose(1, 2).contiguous(), A,
            B.transpose(1, 2).contiguous(), C.transpose(1, 2).contiguous(), D.float(),
            z=None, delta_bias=dt_proj.bias.float(), delta_softplus=True,
        ).transpose(1, 2)


_MAMBA1_PATHS = ("depthwise_shifts", "scan_one_step", "scan_two_step", "scan_backward", "cuda_scan")


@fast_path(Mamba, *_MAMBA1_PATHS)
class FastMamba(_FastMamba1, Mamba):
    pass


@fast_path(BiMamba, *_MAMBA1_PATHS)
class FastBiMamba(_FastMamba1, BiMamba):
    pass


@fast_path(Mamba2, "depthwise_shifts")
class FastMamba2(_ShiftedConv, Mamba2):
    pass


@fast_path(Hydra, "depthwise_shifts")
class FastHydra(_ShiftedConv, Hydra):
    pass
