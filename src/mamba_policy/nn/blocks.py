"""Building blocks of the conditional 1-D UNets (reference-spec §1.2-§1.3).

Tensors inside the UNet are channels-first, (B, C, T). The residual mixer blocks see the horizon as the
sequence and the channels as features, so they transpose to (B, T, C) around their mixers.
"""

from __future__ import annotations

import contextlib
import functools
import math
from dataclasses import dataclass, field
from typing import Any, Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .mixers import _needs_grad, build_mixer


class SinusoidalPosEmb(nn.Module):
    """Timestep embedding: [sin(t·f_i), cos(t·f_i)] with f_i = exp(−i·ln 10⁴/(half−1))."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        half = dim // 2
        freqs = torch.exp(torch.arange(half, dtype=torch.float32) * -(math.log(10000.0) / (half - 1)))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, t: Tensor) -> Tensor:
        arg = t.float()[:, None] * self.freqs[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


def derived_weight(module: nn.Module, name: str, sources: tuple[Tensor, ...], build) -> Tensor:
    """A weight computed from parameters for inference (a contiguous slice of taps, a product of two
    projections), kept in ``module._inference_cache`` until a source tensor changes: in-place optimizer
    steps bump ``_version``, ``.to()`` moves ``data_ptr``. The bench counts these as weights read."""
    key = tuple((t.data_ptr(), t._version, t.dtype) for t in sources)
    cache = module.__dict__.setdefault("_inference_cache", {})
    hit = cache.get(name)
    if hit is None or hit[0] != key:
        with torch.no_grad():
            hit = cache[name] = (key, build().detach().contiguous())  # detached: may alias the parameter
    return hit[1]


_shortcuts = True  # False inside reference_computation()


def _inference(*params: Tensor) -> bool:
    """True when no gradient can flow to ``params``: a derived copy may stand in for them."""
    return not _needs_grad(*params)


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


@functools.lru_cache(maxsize=None)
def _tap_index(taps: tuple[int, ...], device: torch.device) -> Tensor:
    # made once per device: building it per call would be a host-to-device copy in every CUDA training step
    return torch.tensor(taps, device=device)


def short_conv(conv: nn.Conv1d | nn.ConvTranspose1d, x: Tensor) -> Tensor | None:
    """``conv(x)`` as one matmul with :func:`conv_matrix` where the horizon is so short that this pays,
    else None.

    At the UNet's deepest levels (L ≤ 2) a conv is a handful of tap products; oneDNN's convolution and
    especially its backward are several times slower there than one matmul over the flattened input.
    Under autograd the matrix is used when it has at most 4 blocks and at most a quarter of them are
    zero (no multiplications wasted on padding beyond that); for inference only when it holds no more
    weights than the taps the input meets, so a batch-1 step streams no extra bytes. Exact up to float
    summation order.
    """
    transposed = isinstance(conv, nn.ConvTranspose1d)
    if (not _shortcuts or conv.groups != 1 or conv.dilation[0] != 1 or isinstance(conv.padding, str)
            or conv.padding_mode != "zeros" or (transposed and conv.output_padding[0]) or x.dim() != 3):
        return None
    L, k, stride, pad = int(x.shape[-1]), conv.kernel_size[0], conv.stride[0], conv.padding[0]  # int: a traced shape is a tensor
    taps, L_out, used = _tap_grid(k, L, stride, pad, transposed)
    w, b = conv.weight, conv.bias
    if not _inference(w, *(() if b is None else (b,))):
        if len(taps) > 4 or 4 * used < 3 * len(taps):
            return None
        m = conv_matrix(w, L, stride, pad, transposed)
        bias = None if b is None else (b.repeat_interleave(L_out) if L_out > 1 else b)
    else:
        if used != len(taps) or len(set(taps)) != len(taps):
            return None  # the matrix would repeat a tap or hold zero blocks: more bytes than the conv
        m = derived_weight(conv, f"matrix{L}", (w,), lambda: conv_matrix(w, L, stride, pad, transposed))
        bias = None if b is None else derived_weight(conv, f"matrix_bias{L}", (b,), lambda: b.repeat_interleave(L_out))
    return F.linear(x.reshape(x.shape[0], -1), m, bias).view(x.shape[0], -1, L_out)


class SameConv1d(nn.Conv1d):
    """A 'same'-padded Conv1d that skips the taps which can only ever meet padding.

    At the UNet's deepest levels the horizon is 1–2 steps, shorter than the kernel: at length 1 only the
    centre tap of a 5-tap kernel touches data, so the conv is a matmul with that slice (:func:`short_conv`,
    which also takes length 2 under autograd). Dropping taps that multiply zeros is exact, and oneDNN's
    conv backward at these shapes is slow. FLOP counts in the paper's convention include those taps:
    count inside :func:`reference_computation`. With kernel 1 it is the UNet's residual projection.
    """

    def forward(self, x: Tensor) -> Tensor:
        y = short_conv(self, x)
        if y is not None:
            return y
        L, p = x.shape[-1], self.padding[0]
        if not _shortcuts or L > p or self.groups != 1 or self.stride[0] != 1 or self.dilation[0] != 1 or isinstance(self.padding, str):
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
        if not _inference(w):
            return taps()
        return derived_weight(self, f"taps{L}", (w,), taps)


@contextlib.contextmanager
def reference_computation():
    """Run every SameConv1d as a plain Conv1d and attention at one token as its value then output
    projection, without the inference fold: the reference computation, for FLOP counts."""
    global _shortcuts
    before, _shortcuts = _shortcuts, False
    try:
        yield
    finally:
        _shortcuts = before


class Conv1dBlock(nn.Sequential):
    """Conv1d → GroupNorm → Mish."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int = 8) -> None:
        if kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be odd for 'same' padding, got {kernel_size}")
        super().__init__(
            SameConv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, c_out),
            nn.Mish(),
        )


class Downsample1d(nn.Conv1d):
    def __init__(self, dim: int) -> None:
        super().__init__(dim, dim, 3, stride=2, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        y = short_conv(self, x)
        return super().forward(x) if y is None else y


class Upsample1d(nn.ConvTranspose1d):
    def __init__(self, dim: int) -> None:
        super().__init__(dim, dim, 4, stride=2, padding=1)

    def forward(self, x: Tensor, output_size=None) -> Tensor:
        y = short_conv(self, x) if output_size is None else None
        return super().forward(x, output_size) if y is None else y


class FiLM(nn.Module):
    """Mish → Linear on the condition, giving a raw scale and a bias per channel (h ← scale·h + bias, no "1 +")."""

    def __init__(self, cond_dim: int, channels: int) -> None:
        super().__init__()
        self.channels = channels
        self.proj = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * channels))

    def forward(self, h: Tensor, cond: Tensor | tuple[Tensor, Tensor]) -> Tensor:
        """``cond`` is the condition vector, or an already computed (scale, bias) pair."""
        scale, bias = cond if isinstance(cond, tuple) else self.scale_bias(cond)
        return scale * h + bias

    def scale_bias(self, cond: Tensor) -> tuple[Tensor, Tensor]:
        scale, bias = self.proj(cond).unsqueeze(-1).chunk(2, dim=1)
        return scale, bias


class Mlp(nn.Sequential):
    def __init__(self, dim: int, ratio: float = 4.0) -> None:
        hidden = int(dim * ratio)
        super().__init__(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))


class Attention(nn.Module):
    """Multi-head self-attention with a bias-free qkv projection (timm layout)."""

    def __init__(self, dim: int, num_heads: int = 8) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"attention width {dim} is not divisible by {num_heads} heads")
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=False)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        b, L, d = x.shape
        if L == 1:
            # Softmax over a single key is 1: the output is the value projection, exactly. For inference
            # the value and output projections are folded into one d×d matrix: half the weights to read.
            w_v, w_o = self.qkv.weight, self.proj.weight
            if _shortcuts and _inference(w_v, w_o, self.proj.bias):
                w = derived_weight(self, "value_out", (w_v, w_o), lambda: w_o @ w_v[2 * d:])
                return F.linear(x, w, self.proj.bias)
            return self.proj(F.linear(x, w_v[2 * d:]))
        q, k, v = self.qkv(x).view(b, L, 3, self.num_heads, d // self.num_heads).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v)
        return self.proj(y.transpose(1, 2).reshape(b, L, d))


class DropPath(nn.Module):
    """Stochastic depth: drop a residual branch for whole samples, rescaled by 1/keep; identity in eval."""

    def __init__(self, p: float = 0.0) -> None:
        super().__init__()
        self.p = p

    def forward(self, x: Tensor) -> Tensor:
        if self.p == 0.0 or not self.training:
            return x
        keep = 1.0 - self.p
        # the 1/keep goes into the (B, 1, …) mask: one full-size product instead of two
        mask = x.new_empty((x.shape[0],) + (1,) * (x.dim() - 1)).bernoulli_(keep).div_(keep)
        return x * mask


class ResidualMixer(nn.Module):
    """x ← x + DropPath(γ₁·Mixer(LN(x))); x ← x + DropPath(γ₂·MLP(LN(x))), over (B, T, C) tokens.

    ``layer_scale`` None keeps γ ≡ 1 without parameters (the released code); a float makes γ trainable,
    initialised to that value (the paper).
    """

    def __init__(self, dim: int, mixer: nn.Module, use_mlp: bool = True, drop_path: float = 0.2,
                 layer_scale: float | None = None, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.mixer = mixer
        self.norm2 = nn.LayerNorm(dim) if use_mlp else None
        self.mlp = Mlp(dim, mlp_ratio) if use_mlp else None
        self.drop_path = DropPath(drop_path)
        if layer_scale is not None:
            self.gamma_1 = nn.Parameter(torch.full((dim,), float(layer_scale)))
            self.gamma_2 = nn.Parameter(torch.full((dim,), float(layer_scale))) if use_mlp else None
        else:
            self.gamma_1 = self.gamma_2 = None

    @staticmethod
    def _scale(y: Tensor, gamma: Tensor | None) -> Tensor:
        return y if gamma is None else y * gamma

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.drop_path(self._scale(self.mixer(self.norm1(x)), self.gamma_1))
        if self.mlp is not None:
            x = x + self.drop_path(self._scale(self.mlp(self.norm2(x)), self.gamma_2))
        return x


@dataclass
class BlockConfig:
    """What goes inside each residual block of the UNet."""

    kind: str = "xmamba"  # "xmamba" (Mamba Policy) or "dp3" (Conv-FiLM-Conv)
    kernel_size: int = 5
    n_groups: int = 8
    mixer: Optional[str] = "mamba1"  # None: no SSM sub-block
    mixer_kwargs: dict[str, Any] = field(default_factory=dict)
    use_attention: bool = True
    use_mlp: bool = True
    attention_heads: int = 8
    drop_path: float = 0.2
    layer_scale: Optional[float] = None


class ConditionalResidualBlock(nn.Module):
    """DP3 block: Conv1dBlock → FiLM → Conv1dBlock, plus a 1×1 residual conv."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, cfg: BlockConfig) -> None:
        super().__init__()
        self.conv1 = Conv1dBlock(c_in, c_out, cfg.kernel_size, cfg.n_groups)
        self.film = FiLM(cond_dim, c_out)
        self.conv2 = Conv1dBlock(c_out, c_out, cfg.kernel_size, cfg.n_groups)
        self.residual = SameConv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        h = self.conv2(self.film(self.conv1(x), cond))
        return h + self.residual(x)


class XMambaBlock(nn.Module):
    """XMamba block: Conv1dBlock → FiLM → [Mamba mixer + MLP] → [attention + MLP], plus a 1×1 residual conv.

    Sub-blocks switched off are not built, so an ablation preset carries no dead weights.
    """

    def __init__(self, c_in: int, c_out: int, cond_dim: int, cfg: BlockConfig) -> None:
        super().__init__()
        self.conv = Conv1dBlock(c_in, c_out, cfg.kernel_size, cfg.n_groups)
        self.film = FiLM(cond_dim, c_out)
        common = dict(use_mlp=cfg.use_mlp, drop_path=cfg.drop_path, layer_scale=cfg.layer_scale)
        self.mamba = (ResidualMixer(c_out, build_mixer(cfg.mixer, c_out, **cfg.mixer_kwargs), **common)
                      if cfg.mixer else None)
        self.attn = (ResidualMixer(c_out, Attention(c_out, cfg.attention_heads), **common)
                     if cfg.use_attention else None)
        self.residual = SameConv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        h = self.film(self.conv(x), cond)
        if self.mamba is not None or self.attn is not None:
            h = h.transpose(1, 2)
            if self.mamba is not None:
                h = self.mamba(h)
            if self.attn is not None:
                h = self.attn(h)
            h = h.transpose(1, 2)
        return h + self.residual(x)


BLOCKS = {"xmamba": XMambaBlock, "dp3": ConditionalResidualBlock}


def build_block(c_in: int, c_out: int, cond_dim: int, cfg: BlockConfig) -> nn.Module:
    try:
        return BLOCKS[cfg.kind](c_in, c_out, cond_dim, cfg)
    except KeyError:
        raise ValueError(f"unknown block kind {cfg.kind!r}; choose one of {sorted(BLOCKS)}") from None
