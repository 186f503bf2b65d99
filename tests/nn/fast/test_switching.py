"""use_fast_paths / plain_paths: what switches, what stays, and a policy-sized UNet plain against fast."""

import copy

import pytest
import torch

from mamba_policy.config import load_policy_config
from mamba_policy.nn import fast
from mamba_policy.nn.blocks import Attention, BlockConfig, SameConv1d
from mamba_policy.nn.encoders import DP3Encoder
from mamba_policy.nn.fast import FAST_PATHS, enabled_paths, fast_paths, plain_paths, use_fast_paths
from mamba_policy.nn.unet import ConditionalUnet1D


def _unet(mixer="mamba1", kind="xmamba"):
    torch.manual_seed(0)
    kw = {"headdim": 16} if mixer in ("mamba2", "hydra") else {}
    block = BlockConfig(kind=kind, mixer=mixer, mixer_kwargs=kw, drop_path=0.0)
    return ConditionalUnet1D(4, 32, [16, 32, 64], block).eval()


def _classes(m):
    return [type(x) for x in m.modules()]


def test_every_fast_path_is_implemented_and_named():
    fast._load()
    implemented = {p for cls in fast._PLAIN for p in cls.fast_paths}
    assert implemented == set(FAST_PATHS)


@pytest.mark.parametrize("mixer", ["mamba1", "bimamba", "mamba2", "hydra"])
def test_switching_keeps_parameters_and_state_dict(mixer):
    net = _unet(mixer)
    plain_classes, params = _classes(net), {n: p for n, p in net.named_parameters()}
    keys = list(net.state_dict())
    assert enabled_paths(net) == set()  # built plain
    use_fast_paths(net)
    assert enabled_paths(net) >= {"conv_matrix", "conv_taps", "attention_fold", "depthwise_shifts"}
    assert _classes(net) != plain_classes
    assert all(issubclass(f, p) for f, p in zip(_classes(net), plain_classes))
    assert list(net.state_dict()) == keys
    assert all(p is params[n] for n, p in net.named_parameters())
    use_fast_paths(net, enabled=False)
    assert _classes(net) == plain_classes and list(net.state_dict()) == keys
    assert not any("_fast_skip" in m.__dict__ for m in net.modules())


def test_switching_is_idempotent_and_each_call_sets_the_whole_state():
    net = use_fast_paths(use_fast_paths(_unet()))
    once = _classes(use_fast_paths(_unet()))
    assert _classes(net) == once
    use_fast_paths(net, skip=("conv_taps", "attention_fold"))
    assert enabled_paths(net) == set(FAST_PATHS) - {"conv_taps", "attention_fold", "pointnet_pool"}
    assert not any(isinstance(m, Attention) and type(m) is not Attention for m in net.modules())
    use_fast_paths(net)
    assert _classes(net) == once
    with pytest.raises(ValueError, match="unknown fast paths"):
        use_fast_paths(net, skip=("no_such_path",))


def test_plain_paths_restores_what_was_on():
    net = use_fast_paths(_unet(), skip=("scan_two_step",))
    before = [(type(m), m.__dict__.get("_fast_skip")) for m in net.modules()]
    with plain_paths(net):
        assert enabled_paths(net) == set()
    with plain_paths(net, keep=("depthwise_shifts",)):
        assert enabled_paths(net) == {"depthwise_shifts"}
    with fast_paths(net):
        assert "scan_two_step" in enabled_paths(net)
    assert [(type(m), m.__dict__.get("_fast_skip")) for m in net.modules()] == before


def test_a_fast_copy_loads_a_plain_checkpoint():
    net = _unet()
    other = use_fast_paths(copy.deepcopy(net))
    with torch.no_grad():
        for p in other.parameters():
            p.zero_()
    other.load_state_dict(net.state_dict())
    x, t, c = torch.randn(2, 8, 4), torch.tensor([1, 7]), torch.randn(2, 32)
    with torch.no_grad():
        torch.testing.assert_close(other(x, t, c), net(x, t, c), rtol=1e-5, atol=1e-5)
    assert isinstance(other.final_conv[0][0], SameConv1d) and type(other.final_conv[0][0]) is not SameConv1d


@pytest.mark.parametrize("mixer,kind", [("mamba1", "xmamba"), ("bimamba", "xmamba"), ("mamba2", "xmamba"),
                                        ("hydra", "xmamba"), (None, "dp3")])
@pytest.mark.parametrize("T", [4, 8])
@pytest.mark.parametrize("grad", [True, False])
def test_small_unet_plain_equals_fast(compare, mixer, kind, T, grad):
    net = _unet(mixer or "mamba1", kind)
    compare(net, torch.randn(3, T, 4), torch.tensor([1, 5, 9]), torch.randn(3, 32), grad=grad,
            atol=1e-5, grad_rtol=1e-3, grad_atol=1e-4)


def test_policy_sized_unet_plain_equals_fast():
    """The Mamba Policy preset's UNet (Adroit Pen sizes, horizon 4: levels of 4, 2 and 1 steps) and DP3's
    encoder, plain against fast: forward values at batch 2."""
    from mamba_policy.policy import DiffusionPolicy

    cfg = load_policy_config("mamba_policy", task="adroit/pen")
    torch.manual_seed(0)
    policy = DiffusionPolicy(cfg).eval()
    use_fast_paths(policy)
    x = torch.randn(2, cfg.horizon, cfg.action_dim)
    t = torch.tensor([3, 70])
    cond = torch.randn(2, policy.encoder.output_dim * cfg.n_obs_steps)
    pc, pos = torch.rand(2 * cfg.n_obs_steps, 512, 3), torch.rand(2 * cfg.n_obs_steps, cfg.state_dim)
    with torch.no_grad():
        got, got_enc = policy.model(x, t, cond), policy.encoder(pc, pos)
        with plain_paths(policy):
            want, want_enc = policy.model(x, t, cond), policy.encoder(pc, pos)
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(got_enc, want_enc, rtol=1e-5, atol=1e-6)
    assert {"conv_matrix", "attention_fold", "scan_one_step", "pointnet_pool"} <= enabled_paths(policy)


def test_encoder_switches_its_point_net():
    enc = DP3Encoder(9)
    use_fast_paths(enc)
    assert enabled_paths(enc) == {"pointnet_pool"}
    use_fast_paths(enc, skip=("pointnet_pool",))
    assert enabled_paths(enc) == set() and _classes(enc) == _classes(DP3Encoder(9))
