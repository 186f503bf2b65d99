"""Attention's one-token fold (nn/fast/attention.py) against plain attention."""

import pytest
import torch

from mamba_policy.nn.blocks import Attention
from mamba_policy.nn.fast import use_fast_paths


@pytest.mark.parametrize("L", [1, 2, 4])
@pytest.mark.parametrize("grad", [True, False])
def test_fast_attention_equals_plain(compare, L, grad):
    compare(Attention(64, 8), torch.randn(5, L, 64), grad=grad)


def test_fold_is_one_matmul_and_follows_weight_updates(aten_calls):
    attn = use_fast_paths(Attention(32, 4))
    x = torch.randn(3, 1, 32)
    with torch.no_grad():
        attn(x)  # builds the folded matrix
        calls = [name for name, _ in aten_calls(lambda: attn(x))]
        assert calls.count("addmm") + calls.count("mm") == 1 and "value_out" in attn._inference_cache
        attn.proj.weight.mul_(-1.0)
        want = attn.proj(torch.nn.functional.linear(x, attn.qkv.weight[64:]))
        torch.testing.assert_close(attn(x), want)
