"""Building blocks of the conditional 1-D UNets (docs/reference.md §1.2-§1.3).

Tensors inside the UNet are channels-first, (B, C, T). The residual mixer blocks see the horizon as the
sequence and the channels as features, so they transpose to (B, T, C) around their mixers.

Fast paths (``nn.fast``, switched on by ``use_fast_paths``; same values and gradients):

* ``conv_matrix`` (fast/conv.py): SameConv1d, Downsample1d and Upsample1d at the UNet's 1–2-step levels
  as one matmul over the flattened input; in training where the matrix has ≤ 4 blocks, mostly non-zero,
  in inference where it holds no more weights than the taps the input meets.
* ``conv_taps`` (fast/conv.py): SameConv1d shorter than its padding convolves with only the taps that
  meet data (a cached contiguous copy in inference).
* ``attention_fold`` (fast/attention.py): Attention at one token, in inference: value and output
  projections folded into one cached matrix.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .mixers import build_mixer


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


class SameConv1d(nn.Conv1d):
    """A 'same'-padded Conv1d (kernel 1: the UNet's residual projection). Its own class so the fast path
    can find it; the plain forward is the conv itself."""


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


class Upsample1d(nn.ConvTranspose1d):
    def __init__(self, dim: int) -> None:
        super().__init__(dim, dim, 4, stride=2, padding=1)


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

    def forward(self, x: Tensor) -> Tensor:  # (b, L, d) → (b, L, d)
        b, L, d = x.shape
        if L == 1:  # softmax over a single key is 1: the output is the value projection, exactly
            return self.proj(F.linear(x, self.qkv.weight[2 * d:]))
        q, k, v = self.qkv(x).view(b, L, 3, self.num_heads, d // self.num_heads).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v)  # (b, heads, L, d / heads)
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
