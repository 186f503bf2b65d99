"""One-token attention for inference: the value and output projections folded into one d×d matrix."""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor

from ..blocks import Attention
from . import fast_path
from .common import derived_weight, needs_grad


@fast_path(Attention, "attention_fold")
class FastAttention(Attention):
    """At one token the output is proj(value(x)); without autograd the two products become one, with
    half the weights to read (the UNet's deepest level in every denoising step)."""

    def forward(self, x: Tensor) -> Tensor:
        d = x.shape[-1]
        w_v, w_o = self.qkv.weight, self.proj.weight
        if x.shape[1] == 1 and not needs_grad(w_v, w_o, self.proj.bias):
            w = derived_weight(self, "value_out", (w_v, w_o), lambda: w_o @ w_v[2 * d:])
            return F.linear(x, w, self.proj.bias)
        return super().forward(x)
