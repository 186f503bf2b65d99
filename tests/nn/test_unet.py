import pytest
import torch

from mamba_policy.config import load_policy_config
from mamba_policy.model_stats import build_on_meta, count_flops, count_params
from mamba_policy.nn.blocks import Attention, BlockConfig, XMambaBlock
from mamba_policy.nn.unet import ConditionalUnet1D


def _stats(preset, task="adroit/pen"):
    p = build_on_meta(load_policy_config(preset, task=task))
    return count_params(p), count_flops(p)


def test_parameter_counts_match_the_paper():
    mp, mp_flops = _stats("mamba_policy")
    dp3, dp3_flops = _stats("dp3")
    assert abs(mp["denoiser"] / 47.9e6 - 1) < 0.005
    assert abs(dp3["denoiser"] / 255.1e6 - 1) < 0.005
    assert mp["encoder"] == dp3["encoder"] == 64_832
    # the paper's "0.30 GFLOPs" are MACs of one DP3 denoiser call at horizon 4
    assert abs(dp3_flops["macs_per_denoiser_call"] / 0.30e9 - 1) < 0.05
    assert dp3_flops["macs_per_denoiser_call"] >= 5 * mp_flops["macs_per_denoiser_call"]


def test_released_preset_allocates_no_attention():
    released, _ = _stats("mamba_policy_released")
    assert released["denoiser"] == 31_320_088  # docs/reference.md §8.2: parameters actually used in forward
    policy = build_on_meta(load_policy_config("mamba_policy_released", task="adroit/pen"))
    assert not any(".attn." in n for n, _ in policy.model.named_parameters())
    assert not any("gamma" in n for n, _ in policy.model.named_parameters())


def test_component_ablation_presets_build_what_they_say():
    def names(preset):
        pol = build_on_meta(load_policy_config(preset, task="metaworld/assembly"))
        return [n for n, _ in pol.model.named_parameters()]

    film = names("mamba_policy_film_only")
    assert not any(".mamba." in n or ".attn." in n for n in film)
    attn = names("mamba_policy_attn_mlp")
    assert any(".attn." in n for n in attn) and not any(".mamba." in n for n in attn)
    no_mlp = names("mamba_policy_mamba_attn")
    assert any(".mamba." in n for n in no_mlp) and not any(".mlp." in n for n in no_mlp)
    full = names("mamba_policy")
    assert any(".mamba.mlp." in n for n in full) and any(".attn.mlp." in n for n in full)


def test_single_token_attention_is_the_value_projection():
    """Plain attention at one token skips the query and key (softmax over one key is 1): the same as SDPA."""
    attn = Attention(64, 8)
    x = torch.randn(5, 1, 64)
    b, L, d = x.shape
    q, k, v = attn.qkv(x).view(b, L, 3, 8, 8).permute(2, 0, 3, 1, 4)
    full = attn.proj(torch.nn.functional.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, L, d))
    torch.testing.assert_close(attn(x), full)


def test_unet_shapes_and_unused_first_skip():
    block = BlockConfig(kind="xmamba", mixer="mamba1", drop_path=0.0)
    net = ConditionalUnet1D(4, 256, [16, 32, 64], block).eval()
    x, t, cond = torch.randn(2, 8, 4), torch.tensor([3, 50]), torch.randn(2, 256)
    y = net(x, t, cond)
    assert y.shape == x.shape
    # up path: (64+64 → 32) then (32+32 → 16); the 16-channel skip of the first level is never concatenated
    first_up = net.up_modules[0][0]
    assert first_up.conv[0].in_channels == 128 and net.up_modules[1][0].conv[0].in_channels == 64
    assert len(net.up_modules) == 2 and len(net.down_modules) == 3


def test_film_conditions_the_output():
    block = BlockConfig(kind="dp3")
    net = ConditionalUnet1D(4, 32, [16, 32, 64], block).eval()
    x, t = torch.randn(2, 4, 4), torch.tensor([1, 1])
    c1, c2 = torch.randn(2, 32), torch.randn(2, 32)
    assert (net(x, t, c1) - net(x, t, c2)).abs().max() > 1e-4
    assert (net(x, t, c1) - net(x, torch.tensor([90, 90]), c1)).abs().max() > 1e-4


def test_drop_path_only_in_training():
    blk = XMambaBlock(16, 16, 8, BlockConfig(drop_path=0.5, use_attention=True))
    x, c = torch.randn(8, 16, 4), torch.randn(8, 8)
    blk.eval()
    torch.testing.assert_close(blk(x, c), blk(x, c))
    blk.train()
    torch.manual_seed(0)
    a = blk(x, c)
    torch.manual_seed(1)
    assert (a - blk(x, c)).abs().max() > 1e-6


def test_horizon_must_divide_unet_levels():
    cfg = load_policy_config("mamba_policy_small", ["horizon=6", "n_action_steps=3"], task="metaworld/reach")
    with pytest.raises(ValueError, match="divisible by 4"):
        build_on_meta(cfg)


def test_unknown_override_is_a_clear_error():
    with pytest.raises(ValueError, match="invalid policy configuration"):
        load_policy_config("mamba_policy", ["no_such_key=1"])
    with pytest.raises(ValueError, match="unknown policy preset"):
        load_policy_config("not_a_preset")
