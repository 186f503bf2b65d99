"""The UNet's convs at the horizon's 1–2-step levels: one matmul, or only the taps that meet data.

At the deepest levels (L ≤ 2) a conv is a handful of tap products; oneDNN's convolution and especially its
backward are several times slower there than one matmul over the flattened input. Exact up to float
summation order. FLOP counts in the paper's convention include the taps that only meet padding: count
inside :func:`nn.fast.plain_paths`.
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..blocks import Downsample1d, SameConv1d, Upsample1d
from . import fast_path
from .common import derived_weight, needs_grad


@functools.lru_cache(maxsize=None)
def _tap_grid(k: int, L: int, stride: int, padding: int, transposed: bool) -> tuple[tuple[int, ...], int, int]:
    """For a 1-D conv (or transposed conv) at input length L: the tap that maps input step s to output
    step t, for every (t, s) in row-major order (k where no tap does), the output length, and how many
    (t, s) pairs a tap connects."""
    if transposed:
        L_out = (L - 1) * stride - 2 * padding + k
        tap = lambda t, s: t - stride * s + padding  # noqa: E731
    else:
        L_out = (L + 2 * padding - k) // stride + 1
        tap = lambda t, s: s - stride * t + padding  # noqa: E731
    taps = tuple(j if 0 <= j < k else k for t in range(L_out) for s in range(L) for j in (tap(t, s),))
    return taps, L_out, sum(j < k for j in taps)


@functools.lru_cache(maxsize=None)
def _tap_index(taps: tuple[int, ...], device: torch.device) -> Tensor:
    # made once per device: building it per call would be a host-to-device copy in every CUDA training step;
    # outside inference mode, or a first call under torch.inference_mode() would cache a tensor that autograd
    # refuses to save for any later training step
    with torch.inference_mode(False):
        return torch.tensor(taps, device=device)


def conv_matrix(weight: Tensor, L: int, stride: int, padding: int, transposed: bool = False) -> Tensor:
    """The conv at input length L as one (c_out·L_out, c_in·L) matrix acting on the input flattened
    channels-first, (c_in, L) → c_in·L: block (t, s) is the tap that maps step s to step t, zero where
    none does. Differentiable in ``weight``."""
    k = weight.shape[-1]
    taps, L_out, _ = _tap_grid(k, L, stride, padding, transposed)
    if len(taps) == 1:  # a single block: the tap itself
        w = weight[:, :, taps[0]]
        return w.t() if transposed else w
    by_tap = F.pad(weight, (0, 1)).permute(2, 1, 0) if transposed else F.pad(weight, (0, 1)).permute(2, 0, 1)
    c_out, c_in = by_tap.shape[1:]  # (k + 1, c_out, c_in) with a zero tap at index k
    blocks = by_tap.contiguous().index_select(0, _tap_index(taps, weight.device))
    return blocks.view(L_out, L, c_out, c_in).permute(2, 0, 3, 1).reshape(c_out * L_out, c_in * L)


def short_conv(conv: nn.Conv1d | nn.ConvTranspose1d, x: Tensor) -> Tensor | None:
    """``conv(x)`` as one matmul with :func:`conv_matrix` where the horizon is so short that this pays,
    else None.

    Under autograd the matrix is used when it has at most 4 blocks and at most a quarter of them are
    zero (no multiplications wasted on padding beyond that); for inference only when it holds no more
    weights than the taps the input meets, so a batch-1 step streams no extra bytes.
    """
    transposed = isinstance(conv, nn.ConvTranspose1d)
    if ("conv_matrix" in conv._fast_skip or conv.groups != 1 or conv.dilation[0] != 1
            or isinstance(conv.padding, str) or conv.padding_mode != "zeros"
            or (transposed and conv.output_padding[0]) or x.dim() != 3):
        return None
    L, k, stride, pad = int(x.shape[-1]), conv.kernel_size[0], conv.stride[0], conv.padding[0]  # int: a traced shape is a tensor
    taps, L_out, used = _tap_grid(k, L, stride, pad, transposed)
    w, b = conv.weight, conv.bias
    if needs_grad(w, *(() if b is None else (b,))):
        if len(taps) > 4 or 4 * used < 3 * len(taps):
            return None
        m = conv_matrix(w, L, stride, pad, transposed)
        bias = None if b is None else (b.repeat_interleave(L_out) if L_out > 1 else b)
    else:
        if used != len(taps) or len(set(taps)) != len(taps):
            return None  # the matrix would repeat a tap or hold zero blocks: more bytes than the conv
        m = derived_weight(conv, f"matrix{L}", (w,), lambda: conv_matrix(w, L, stride, pad, transposed))
        bias = None if b is None else derived_weight(conv, f"matrix_bias{L}", (b,), lambda: b.repeat_interleave(L_out))
    return F.linear(x.reshape(x.shape[0], -1), m, bias).view(x.shape[0], -1, L_out)  # (b, c_out, L_out)


@fast_path(SameConv1d, "conv_matrix", "conv_taps")
class FastSameConv1d(SameConv1d):
    """At length 1 only the centre tap of a 5-tap kernel touches data, so the conv is a matmul with that
    slice (:func:`short_conv`, which also takes length 2 under autograd); other lengths shorter than the
    padding convolve with the 2L − 1 taps the input meets. Dropping taps that multiply zeros is exact."""

    def forward(self, x: Tensor) -> Tensor:
        y = short_conv(self, x)
        if y is not None:
            return y
        L, p = x.shape[-1], self.padding[0]
        if ("conv_taps" in self._fast_skip or L > p or self.groups != 1 or self.stride[0] != 1
                or self.dilation[0] != 1 or isinstance(self.padding, str)):
            return super().forward(x)
        if torch.onnx.is_in_onnx_export():
            return super().forward(x)  # the TorchScript exporter cannot type a conv over a sliced kernel
        return F.conv1d(x, self._taps(L), self.bias, padding=L - 1)

    def _taps(self, L: int) -> Tensor:
        """The 2L − 1 taps a length-L input meets. A slice is strided: under autograd it is taken afresh
        (its gradient flows to the kernel); for inference a contiguous copy is kept, so each call streams
        only those taps instead of re-copying or striding over the whole kernel."""
        p = self.padding[0]
        w = self.weight
        taps = lambda: w[:, :, p - L + 1: p + L]  # noqa: E731
        if needs_grad(w):
            return taps()
        return derived_weight(self, f"taps{L}", (w,), taps)


@fast_path(Downsample1d, "conv_matrix")
class FastDownsample1d(Downsample1d):
    def forward(self, x: Tensor) -> Tensor:
        y = short_conv(self, x)
        return super().forward(x) if y is None else y


@fast_path(Upsample1d, "conv_matrix")
class FastUpsample1d(Upsample1d):
    def forward(self, x: Tensor, output_size=None) -> Tensor:
        y = short_conv(self, x) if output_size is None else None
        return super().forward(x, output_size) if y is None else y
