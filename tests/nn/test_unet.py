import pytest
import torch
import torch.nn.functional as F

from mamba_policy.config import load_policy_config
from mamba_policy.model_stats import build_on_meta, count_flops, count_params
from mamba_policy.nn.blocks import Attention, BlockConfig, XMambaBlock
from mamba_policy.nn.encoders import DP3Encoder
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
    assert released["denoiser"] == 31_320_088  # reference-spec §8.2: parameters actually used in forward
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


def test_single_token_attention_shortcut_is_exact():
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


def test_encoder_shapes_and_max_pool_permutation_invariance():
    enc = DP3Encoder(state_dim=9)
    pc, pos = torch.randn(6, 128, 3), torch.randn(6, 9)
    out = enc(pc, pos)
    assert out.shape == (6, 128)
    perm = torch.randperm(128)
    torch.testing.assert_close(enc(pc[:, perm], pos), out)


def test_horizon_must_divide_unet_levels():
    cfg = load_policy_config("mamba_policy_small", ["horizon=6", "n_action_steps=3"], task="metaworld/reach")
    with pytest.raises(ValueError, match="divisible by 4"):
        build_on_meta(cfg)


def test_unknown_override_is_a_clear_error():
    with pytest.raises(ValueError, match="invalid policy configuration"):
        load_policy_config("mamba_policy", ["no_such_key=1"])
    with pytest.raises(ValueError, match="unknown policy preset"):
        load_policy_config("not_a_preset")


@pytest.mark.parametrize("L", [1, 2, 3, 8])
def test_same_conv_skips_only_padding_taps(L):
    """SameConv1d at sequences shorter than its kernel equals the full nn.Conv1d, values and gradients."""
    from mamba_policy.nn.blocks import SameConv1d

    torch.manual_seed(L)
    conv = SameConv1d(5, 7, 5, padding=2)
    x = torch.randn(4, 5, L, requires_grad=True)
    ref = torch.nn.functional.conv1d(x, conv.weight, conv.bias, padding=2)
    got = conv(x)
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-6)
    g = torch.randn_like(ref)
    for a, b in zip(torch.autograd.grad(got, [x, conv.weight, conv.bias], g),
                    torch.autograd.grad(ref, [x, conv.weight, conv.bias], g)):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_same_conv_inference_copy_follows_weight_updates():
    """The contiguous tap copy used without autograd is refreshed when the kernel changes in place."""
    from mamba_policy.nn.blocks import SameConv1d

    conv = SameConv1d(3, 4, 5, padding=2)
    x = torch.randn(2, 3, 1)
    with torch.no_grad():
        first = conv(x)
        conv.weight.mul_(2.0)  # an optimizer step or load_state_dict
        conv.bias.zero_()
        second = conv(x)
    torch.testing.assert_close(second, torch.nn.functional.conv1d(x, conv.weight, conv.bias, padding=2))
    assert not torch.allclose(first, second)


@pytest.mark.parametrize("kind,L", [("down", 2), ("down", 4), ("up", 1), ("up", 2), ("residual", 1), ("residual", 2),
                                    ("same", 1), ("same", 2)])
@pytest.mark.parametrize("grad", [True, False])
def test_short_convs_equal_torch_convs(kind, L, grad):
    """The UNet's convs at the horizon's short lengths (one matmul over the flattened input where that
    pays, see short_conv) give torch's conv values and, under autograd, its gradients."""
    from mamba_policy.nn.blocks import Downsample1d, SameConv1d, Upsample1d

    torch.manual_seed(L)
    conv = {"down": lambda: Downsample1d(6), "up": lambda: Upsample1d(6),
            "residual": lambda: SameConv1d(5, 7, 1), "same": lambda: SameConv1d(5, 7, 5, padding=2)}[kind]()
    torch_conv = F.conv_transpose1d if kind == "up" else F.conv1d
    x = torch.randn(3, conv.in_channels, L, requires_grad=grad)
    with torch.set_grad_enabled(grad):
        ref = torch_conv(x, conv.weight, conv.bias, stride=conv.stride, padding=conv.padding)
        got = conv(x)
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-6)
    if grad:
        g = torch.randn_like(ref)
        for a, b in zip(torch.autograd.grad(got, [x, conv.weight, conv.bias], g),
                        torch.autograd.grad(ref, [x, conv.weight, conv.bias], g)):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_short_conv_matrix_places_each_tap():
    """conv_matrix's blocks: the downsampling conv at length 2 reads taps 1 and 2, the upsampling one at
    length 1 writes taps 1 and 2, and a same conv at length 2 holds three taps with the centre twice."""
    from mamba_policy.nn.blocks import conv_matrix

    w = torch.arange(2 * 3 * 4, dtype=torch.float32).view(2, 3, 4)  # (c_out | c_in, c_in | c_out, k)
    down = conv_matrix(w[:, :, :3], L=2, stride=2, padding=1)  # (2·1, 3·2): input step s uses tap s + 1
    torch.testing.assert_close(down.view(2, 3, 2), w[:, :, 1:3])
    up = conv_matrix(w, L=1, stride=2, padding=1, transposed=True)  # (3·2, 2·1): output step t uses tap t + 1
    torch.testing.assert_close(up.view(3, 2, 2), w[:, :, 1:3].permute(1, 2, 0))
    same = conv_matrix(w[:, :, :3], L=2, stride=1, padding=1).view(2, 2, 3, 2)  # (o, t, i, s): tap s − t + 1
    for t in range(2):
        for s in range(2):
            torch.testing.assert_close(same[:, t, :, s], w[:, :, s - t + 1])
