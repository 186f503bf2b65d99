"""The UNet convs' fast paths (nn/fast/conv.py) against the plain convs."""

import pytest
import torch

from mamba_policy.nn.blocks import Downsample1d, SameConv1d, Upsample1d
from mamba_policy.nn.fast import use_fast_paths
from mamba_policy.nn.fast.conv import FastSameConv1d, conv_matrix


def _conv(kind):
    return {"down": lambda: Downsample1d(6), "up": lambda: Upsample1d(6), "residual": lambda: SameConv1d(5, 7, 1),
            "same": lambda: SameConv1d(5, 7, 5, padding=2)}[kind]()


# the UNet's horizons are 4–16 at the top, so its deepest levels see lengths 1–2 (and the down convs 2–4)
@pytest.mark.parametrize("kind,L", [("down", 2), ("down", 4), ("up", 1), ("up", 2), ("residual", 1), ("residual", 2),
                                    ("same", 1), ("same", 2), ("same", 3), ("same", 8)])
@pytest.mark.parametrize("grad", [True, False])
@pytest.mark.parametrize("skip", [(), ("conv_matrix",), ("conv_taps",)])
def test_fast_convs_equal_plain_convs(compare, kind, L, grad, skip):
    torch.manual_seed(L)
    conv = _conv(kind)
    compare(conv, torch.randn(3, conv.in_channels, L), grad=grad, skip=skip)


def _kernels(calls):
    """The kernel widths of the convolutions called, and whether any matmul ran."""
    widths = [args[1].shape[-1] for name, args in calls if name == "convolution"]
    return widths, any(name in ("mm", "addmm") for name, _ in calls)


@pytest.mark.parametrize("grad", [True, False])
def test_same_conv_runs_the_taps_that_meet_data(aten_calls, grad):
    """At length 1 a 5-tap conv is one matmul with its centre tap; at length 2 under autograd one matmul
    too; at length 2 without, a conv over the 3 taps that meet data; longer than the padding, the conv."""
    conv = use_fast_paths(SameConv1d(5, 7, 5, padding=2))
    conv.requires_grad_(grad)
    run = lambda L: _kernels(aten_calls(lambda: conv(torch.randn(2, 5, L))))  # noqa: E731
    assert run(1) == ([], True)
    assert run(2) == (([], True) if grad else ([3], False))
    assert run(3) == ([5], False)
    use_fast_paths(conv, skip=("conv_matrix",))
    assert run(1) == ([1], False)


def test_down_and_up_convs_become_matmuls_at_short_lengths(aten_calls):
    for conv, L in [(Downsample1d(6), 2), (Upsample1d(6), 1)]:
        use_fast_paths(conv)
        widths, matmul = _kernels(aten_calls(lambda: conv(torch.randn(2, 6, L))))
        assert widths == [] and matmul


def test_same_conv_inference_copy_follows_weight_updates():
    """The contiguous tap copy used without autograd is refreshed when the kernel changes in place."""
    conv = use_fast_paths(SameConv1d(3, 4, 5, padding=2))
    x = torch.randn(2, 3, 2)  # the tap-slice path (length 2 without autograd)
    with torch.no_grad():
        first = conv(x)
        assert "taps2" in conv._inference_cache
        conv.weight.mul_(2.0)  # an optimizer step or load_state_dict
        conv.bias.zero_()
        second = conv(x)
    torch.testing.assert_close(second, torch.nn.functional.conv1d(x, conv.weight, conv.bias, padding=2))
    assert not torch.allclose(first, second)


def test_onnx_export_sees_the_full_kernel(monkeypatch, aten_calls):
    """While exporting to ONNX the tap-sliced conv is not used (the exporter cannot type it)."""
    conv = use_fast_paths(SameConv1d(5, 7, 5, padding=2)).requires_grad_(False)
    monkeypatch.setattr(torch.onnx, "is_in_onnx_export", lambda: True)
    assert isinstance(conv, FastSameConv1d)
    assert _kernels(aten_calls(lambda: conv(torch.randn(2, 5, 2)))) == ([5], False)


def test_short_conv_matrix_places_each_tap():
    """conv_matrix's blocks: the downsampling conv at length 2 reads taps 1 and 2, the upsampling one at
    length 1 writes taps 1 and 2, and a same conv at length 2 holds three taps with the centre twice."""
    w = torch.arange(2 * 3 * 4, dtype=torch.float32).view(2, 3, 4)  # (c_out | c_in, c_in | c_out, k)
    down = conv_matrix(w[:, :, :3], L=2, stride=2, padding=1)  # (2·1, 3·2): input step s uses tap s + 1
    torch.testing.assert_close(down.view(2, 3, 2), w[:, :, 1:3])
    up = conv_matrix(w, L=1, stride=2, padding=1, transposed=True)  # (3·2, 2·1): output step t uses tap t + 1
    torch.testing.assert_close(up.view(3, 2, 2), w[:, :, 1:3].permute(1, 2, 0))
    same = conv_matrix(w[:, :, :3], L=2, stride=1, padding=1).view(2, 2, 3, 2)  # (o, t, i, s): tap s − t + 1
    for t in range(2):
        for s in range(2):
            torch.testing.assert_close(same[:, t, :, s], w[:, :, s - t + 1])


def test_training_after_a_first_call_under_inference_mode():
    """The tap index is cached per device: made first under inference_mode it must still serve autograd."""
    from mamba_policy.nn.fast.conv import _tap_index

    _tap_index.cache_clear()
    conv = use_fast_paths(Downsample1d(16))
    x = torch.randn(2, 16, 2)
    with torch.inference_mode():
        conv(x)
    conv(x).sum().backward()  # raised "Inference tensors cannot be saved for backward" before
    assert conv.weight.grad is not None and conv.weight.grad.abs().sum() > 0
