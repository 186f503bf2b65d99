import math

import pytest
import torch

from mamba_policy.nn.fast import use_fast_paths
from mamba_policy.nn.mixers import BiMamba, Hydra, Mamba, Mamba2, naive_selective_scan, selective_scan, ssd_scan


def _randomize(module: torch.nn.Module, scale: float = 0.3) -> None:
    """Move A/D/dt away from their init so tests exercise the whole function."""
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for name, p in module.named_parameters():
            if name.endswith("A_log") or name.endswith("D") or "bias" in name:
                p.add_(scale * torch.randn(p.shape, generator=g))


@pytest.mark.parametrize("cls", [Mamba, Mamba2])
@pytest.mark.parametrize("fast", [False, True])
def test_full_forward_equals_one_token_recurrence(cls, fast):
    m = use_fast_paths(cls(32) if cls is Mamba else cls(32, headdim=16, d_state=8), fast)
    _randomize(m)
    u = torch.randn(3, 9, 32)
    y_full = m(u)
    state = m.init_state(3)
    steps = []
    for t in range(u.shape[1]):
        y_t, state = m.step(u[:, t], state)
        steps.append(y_t)
    torch.testing.assert_close(torch.stack(steps, 1), y_full, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("cls,causal", [(Mamba, True), (Mamba2, True), (BiMamba, False), (Hydra, False)])
@pytest.mark.parametrize("fast", [False, True])
def test_causality(cls, causal, fast):
    kwargs = {"headdim": 16} if cls in (Mamba2, Hydra) else {}
    m = use_fast_paths(cls(32, **kwargs), fast)
    _randomize(m)
    u = torch.randn(2, 8, 32)
    t = 4
    u2 = u.clone()
    u2[:, t + 1:] += torch.randn_like(u2[:, t + 1:])
    y, y2 = m(u), m(u2)
    past_change = (y[:, : t + 1] - y2[:, : t + 1]).abs().max().item()
    assert (y[:, t + 1:] - y2[:, t + 1:]).abs().max() > 1e-3  # the future itself does change
    if causal:
        assert past_change < 1e-6
    else:
        assert past_change > 1e-4


def _scan_inputs(b=2, L=5, c=3, n=4, dtype=torch.float64):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(b, L, c, generator=g, dtype=dtype)
    dt = torch.rand(b, L, c, generator=g, dtype=dtype) * 0.5 + 0.05
    A = -torch.rand(c, n, generator=g, dtype=dtype) * 2 - 0.1
    B = torch.randn(b, L, n, generator=g, dtype=dtype)
    C = torch.randn(b, L, n, generator=g, dtype=dtype)
    D = torch.randn(c, generator=g, dtype=dtype)
    return [t.requires_grad_() for t in (x, dt, A, B, C, D)]


@pytest.mark.parametrize("L", [1, 2, 5])
def test_selective_scan_gradcheck(L):
    assert torch.autograd.gradcheck(lambda *a: selective_scan(*a), _scan_inputs(L=L))


def test_selective_scan_with_state_gradcheck():
    x, dt, A, B, C, D = _scan_inputs(L=3)
    h0 = torch.randn(2, 3, 4, dtype=torch.float64, requires_grad=True)
    fn = lambda x, dt, A, B, C, D, h0: selective_scan(x, dt, A, B, C, D, state=h0, return_state=True)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (x, dt, A, B, C, D, h0))


@pytest.mark.parametrize("L", [1, 4, 6])
def test_ssd_scan_gradcheck(L):
    g = torch.Generator().manual_seed(0)
    b, h, p, gr, n = 2, 4, 3, 2, 5
    x = torch.randn(b, L, h, p, generator=g, dtype=torch.float64, requires_grad=True)
    dt = (torch.rand(b, L, h, generator=g, dtype=torch.float64) + 0.1).requires_grad_()
    A = (-torch.rand(h, generator=g, dtype=torch.float64) - 0.1).requires_grad_()
    B = torch.randn(b, L, gr, n, generator=g, dtype=torch.float64, requires_grad=True)
    C = torch.randn(b, L, gr, n, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(ssd_scan, (x, dt, A, B, C))


def test_ssd_scan_equals_recurrence():
    g = torch.Generator().manual_seed(2)
    b, L, h, p, n = 2, 7, 4, 3, 5
    x, dt = torch.randn(b, L, h, p, generator=g), torch.rand(b, L, h, generator=g) + 0.1
    A, B, C = -torch.rand(h, generator=g) - 0.1, torch.randn(b, L, 1, n, generator=g), torch.randn(b, L, 1, n, generator=g)
    state = torch.zeros(b, h, p, n)
    ys = []
    for t in range(L):
        state = torch.exp(dt[:, t] * A)[..., None, None] * state + (dt[:, t, :, None] * x[:, t])[..., None] * B[:, t, :, None, :]
        ys.append((state * C[:, t, :, None, :]).sum(-1))
    torch.testing.assert_close(ssd_scan(x, dt, A, B, C), torch.stack(ys, 1), atol=1e-5, rtol=1e-5)


def _naive_mamba(m: Mamba, u: torch.Tensor) -> torch.Tensor:
    """An independent Mamba-1 written from the paper's equations with plain loops over time and channels."""
    b, L, _ = u.shape
    di, N, R, K = m.d_inner, m.d_state, m.dt_rank, m.d_conv
    xz = u @ m.in_proj.weight.T
    x, z = xz[..., :di], xz[..., di:]
    w = m.conv1d.weight[:, 0, :]  # (di, K): the last tap multiplies the current step
    xc = torch.zeros_like(x)
    for t in range(L):
        acc = m.conv1d.bias.clone().expand(b, di).clone()
        for k in range(K):
            s = t - (K - 1) + k
            if s >= 0:
                acc = acc + w[:, k] * x[:, s]
        xc[:, t] = acc * torch.sigmoid(acc)
    proj = xc @ m.x_proj.weight.T
    dt = torch.nn.functional.softplus(proj[..., :R] @ m.dt_proj.weight.T + m.dt_proj.bias)
    Bm, Cm = proj[..., R:R + N], proj[..., R + N:]
    A = -torch.exp(m.A_log)
    h = torch.zeros(b, di, N)
    y = torch.zeros(b, L, di)
    for t in range(L):
        h = torch.exp(dt[:, t, :, None] * A) * h + dt[:, t, :, None] * Bm[:, t, None, :] * xc[:, t, :, None]
        y[:, t] = (h * Cm[:, t, None, :]).sum(-1) + m.D * xc[:, t]
    y = y * (z * torch.sigmoid(z))
    return y @ m.out_proj.weight.T


@pytest.mark.parametrize("L", [1, 2, 4, 16])
@pytest.mark.parametrize("fast", [False, True])
def test_mamba1_equals_independent_reference(L, fast):
    m = use_fast_paths(Mamba(24), fast)
    _randomize(m)
    u = torch.randn(2, L, 24)
    with torch.no_grad():
        torch.testing.assert_close(m(u), _naive_mamba(m, u), atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("L", [1, 2, 16])
def test_scan_equals_naive_indexing_scan(L):
    x, dt, A, B, C, D = [t.detach() for t in _scan_inputs(L=L, dtype=torch.float32)]
    torch.testing.assert_close(selective_scan(x, dt, A, B, C, D), naive_selective_scan(x, dt, A, B, C, D))


def test_mamba1_parameters_match_mamba_ssm_layout():
    d = 64
    m = Mamba(d)
    di, R, N = 2 * d, math.ceil(d / 16), 16
    shapes = {k: tuple(v.shape) for k, v in m.state_dict().items()}
    assert shapes == {
        "in_proj.weight": (2 * di, d), "out_proj.weight": (d, di),
        "conv1d.weight": (di, 1, 4), "conv1d.bias": (di,),
        "x_proj.weight": (R + 2 * N, di), "dt_proj.weight": (di, R), "dt_proj.bias": (di,),
        "A_log": (di, N), "D": (di,),
    }
    # mamba_ssm's init: A = -(1..N) per channel, softplus(dt bias) inside [1e-3, 0.1]
    torch.testing.assert_close(-torch.exp(m.A_log[0]), -torch.arange(1.0, N + 1))
    dt = torch.nn.functional.softplus(m.dt_proj.bias)
    assert dt.min() >= 1e-4 - 1e-9 and dt.max() <= 0.1 + 1e-6
    assert sum(p.numel() for p in m.parameters()) == 6 * d * d + 4 * d * R + 110 * d


def test_mamba2_and_hydra_parameter_layout():
    m2 = Mamba2(128, headdim=32, d_state=128)
    di, H, N = 256, 8, 128
    s = {k: tuple(v.shape) for k, v in m2.state_dict().items()}
    assert s["in_proj.weight"] == (2 * di + 2 * N + H, 128)
    assert s["conv1d.weight"] == (di + 2 * N, 1, 4)
    assert s["dt_bias"] == s["A_log"] == s["D"] == (H,)
    assert s["norm.weight"] == (di,)
    # Hydra's count per mixer at d=128 is 137,484 (docs/reference.md §2.5)
    assert sum(p.numel() for p in Hydra(128).parameters()) == 137_484
    assert sum(p.numel() for p in Hydra(256).parameters()) == 473_624


def test_bimamba_has_separate_backward_parameters():
    m = BiMamba(32)
    names = set(dict(m.named_parameters()))
    assert {"conv1d_b.weight", "x_proj_b.weight", "dt_proj_b.weight", "A_b_log", "D_b"} <= names
    assert m.conv1d.weight.data_ptr() != m.conv1d_b.weight.data_ptr()


def test_mamba2_does_not_pad_short_sequences():
    """Mamba-2 at L=4 builds no tensor with a 256-long axis (the reference pads to its chunk size)."""
    m = Mamba2(64, headdim=32)
    seen = []
    hook = lambda mod, inp, out: seen.append(out.shape)  # noqa: E731
    m.conv1d.register_forward_hook(hook)
    m(torch.randn(2, 4, 64))
    assert all(256 not in s for s in seen)
