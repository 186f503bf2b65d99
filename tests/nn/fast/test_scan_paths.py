"""Mamba-1's fast scans and the mixers' shifted depthwise convs (nn/fast/scan.py, nn/fast/mixers.py)."""

import pytest
import torch

from mamba_policy.nn import mixers
from mamba_policy.nn.fast import mixers as fast_mixers
from mamba_policy.nn.fast import use_fast_paths
from mamba_policy.nn.fast.scan import _TwoStepScan, _ZeroStateScan, selective_scan
from mamba_policy.nn.mixers import BiMamba, Hydra, Mamba, Mamba2, naive_selective_scan

SCAN_PATHS = ("scan_one_step", "scan_two_step", "scan_backward")


def _scan_inputs(b=2, L=5, c=3, n=4, dtype=torch.float64):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(b, L, c, generator=g, dtype=dtype)
    dt = torch.rand(b, L, c, generator=g, dtype=dtype) * 0.5 + 0.05
    A = -torch.rand(c, n, generator=g, dtype=dtype) * 2 - 0.1
    B = torch.randn(b, L, n, generator=g, dtype=dtype)
    C = torch.randn(b, L, n, generator=g, dtype=dtype)
    D = torch.randn(c, generator=g, dtype=dtype)
    return [t.requires_grad_() for t in (x, dt, A, B, C, D)]


@pytest.mark.parametrize("L", [1, 2, 5])  # one step, the two-step closed form, the loop's backward
def test_fast_scan_gradcheck(L):
    assert torch.autograd.gradcheck(lambda *a: selective_scan(*a), _scan_inputs(L=L))


@pytest.mark.parametrize("fn,L", [(_TwoStepScan, 2), (_ZeroStateScan, 1), (_ZeroStateScan, 2), (_ZeroStateScan, 5)])
def test_scan_functions_gradcheck(fn, L):
    x, dt, A, B, C, _ = _scan_inputs(L=L)
    assert torch.autograd.gradcheck(lambda x, dt, A, B, C: fn.apply(dt * x, dt, A, B, C), (x, dt, A, B, C))


def _backward_node(y):
    return type(y.grad_fn.next_functions[0][0]).__name__  # under the D term's add


@pytest.mark.parametrize("L,skip,node", [(2, (), "_TwoStepScanBackward"), (5, (), "_ZeroStateScanBackward"),
                                         (2, ("scan_two_step",), "_ZeroStateScanBackward"),
                                         (1, ("scan_one_step",), "_ZeroStateScanBackward")])
def test_training_takes_the_hand_written_backwards(L, skip, node):
    y = selective_scan(*_scan_inputs(L=L), skip=skip)
    assert _backward_node(y) == node


@pytest.mark.parametrize("L", [1, 2, 3, 8])
@pytest.mark.parametrize("grad", [True, False])
@pytest.mark.parametrize("skip", [(), ("scan_two_step",), ("scan_one_step", "scan_backward")])
def test_fast_scan_equals_plain_scan(L, grad, skip):
    ins = _scan_inputs(L=L, dtype=torch.float32)
    with torch.set_grad_enabled(grad):
        got, want = selective_scan(*ins, skip=skip), mixers.selective_scan(*ins)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    if grad:
        gy = torch.randn_like(want)
        grads = lambda y: [torch.zeros_like(t) if d is None else d  # noqa: E731  (A is unused at L = 1)
                           for t, d in zip(ins, torch.autograd.grad(y, ins, gy, allow_unused=True))]
        for a, b in zip(grads(got), grads(want)):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_scan_with_state_takes_the_plain_loop():
    x, dt, A, B, C, D = _scan_inputs(L=3)
    h0 = torch.randn(2, 3, 4, dtype=torch.float64)
    got = selective_scan(x, dt, A, B, C, D, state=h0, return_state=True)
    want = mixers.selective_scan(x, dt, A, B, C, D, state=h0, return_state=True)
    for a, b in zip(got, want):
        assert torch.equal(a, b)


@pytest.mark.parametrize("L", [2, 4])
def test_training_scan_gradients_equal_autograd_of_naive_scan(L):
    """The hand-written backwards (two-step closed form, loop) against autograd through the textbook scan,
    at float32 and the widths the UNet uses, where a wrong index would not hide in gradcheck's tiny sizes."""
    g = torch.Generator().manual_seed(3)
    b, c, n = 4, 64, 16
    x, B, C = (torch.randn(b, L, k, generator=g) for k in (c, n, n))
    dt = torch.rand(b, L, c, generator=g) * 0.2 + 0.01
    A = -torch.rand(c, n, generator=g) * 16
    D = torch.randn(c, generator=g)
    ins = [t.requires_grad_() for t in (x, dt, A, B, C, D)]
    gy = torch.randn(b, L, c, generator=g)
    ours = torch.autograd.grad(selective_scan(*ins), ins, gy)
    ref = torch.autograd.grad(naive_selective_scan(*ins), ins, gy)
    for name, a, r in zip("x dt A B C D".split(), ours, ref):
        torch.testing.assert_close(a, r, rtol=1e-4, atol=1e-4 * r.abs().max().item(), msg=name)


def _mixer(cls):
    m = cls(32, headdim=16, d_state=8) if cls in (Mamba2, Hydra) else cls(32)
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():  # A, D and dt away from their init
        for name, p in m.named_parameters():
            if name.endswith("A_log") or name.endswith("D") or "bias" in name:
                p.add_(0.3 * torch.randn(p.shape, generator=g))
    return m


@pytest.mark.parametrize("cls", [Mamba, BiMamba, Mamba2, Hydra])
@pytest.mark.parametrize("L", [1, 2, 4, 8])
@pytest.mark.parametrize("grad", [True, False])
def test_fast_mixers_equal_plain_mixers(compare, cls, L, grad):
    compare(_mixer(cls), torch.randn(3, L, 32), grad=grad, rtol=1e-5, atol=1e-5, grad_rtol=1e-4, grad_atol=1e-4)


@pytest.mark.parametrize("cls", [Mamba, Hydra])
def test_fast_mixers_run_no_convolution(aten_calls, cls):
    m = use_fast_paths(_mixer(cls))
    assert not any(name == "convolution" for name, _ in aten_calls(lambda: m(torch.randn(2, 4, 32))))
    use_fast_paths(m, skip=("depthwise_shifts",))
    assert any(name == "convolution" for name, _ in aten_calls(lambda: m(torch.randn(2, 4, 32))))


def test_a_scan_set_on_the_instance_still_wins():
    m = use_fast_paths(_mixer(Mamba))
    calls = []  # benchmarks/mixers.py times the textbook scan by setting it on a Mamba
    m.scan = lambda *a: calls.append(1) or naive_selective_scan(*a)
    m(torch.randn(2, 4, 32))
    assert calls == [1]


@pytest.mark.parametrize("k,left", [(4, 3), (4, 2), (7, 3), (3, 0)])
@pytest.mark.parametrize("L", [1, 2, 3, 5, 16])
def test_shifted_depthwise_conv_equals_conv1d(k, left, L):
    """The shifted multiply-adds give nn.Conv1d's output (and gradients) for any length, kernel and padding."""
    torch.manual_seed(L * 10 + k)
    conv = torch.nn.Conv1d(6, 6, k, groups=6, padding=max(left, k - 1 - left))
    x = torch.randn(3, L, 6, requires_grad=True)
    full = conv(x.transpose(1, 2))
    start = conv.padding[0] - left  # the output index where y_t reads x_{t-left}
    ref = full[..., start:start + L].transpose(1, 2)
    got = fast_mixers.depthwise_conv(x, conv, left)
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-6)
    g = torch.randn_like(ref)
    ref_grads = torch.autograd.grad(ref, [x, conv.weight, conv.bias], g)
    got_grads = torch.autograd.grad(got, [x, conv.weight, conv.bias], g)
    for a, b in zip(got_grads, ref_grads):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


@pytest.mark.skipif(not (fast_mixers._cuda_selective_scan is not None and torch.cuda.is_available()),
                    reason="mamba_ssm CUDA kernels not available")
def test_cuda_scan_equals_plain_mamba():  # pragma: no cover - needs a GPU with mamba_ssm
    m = use_fast_paths(Mamba(64).cuda())
    u = torch.randn(4, 16, 64, device="cuda")
    fast = m(u)
    use_fast_paths(m, skip=("cuda_scan",))
    torch.testing.assert_close(fast, m(u), atol=1e-4, rtol=1e-3)
    use_fast_paths(m, enabled=False)
    torch.testing.assert_close(fast, m(u), atol=1e-4, rtol=1e-3)
