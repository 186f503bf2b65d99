"""The PointNet's chunked max-pool and winners-only backward (nn/fast/pointnet.py) against the plain pool."""

import pytest
import torch

from mamba_policy.nn.encoders import DP3Encoder
from mamba_policy.nn.fast import plain_paths, use_fast_paths
from mamba_policy.nn.fast.pointnet import max_pool_points


def _grads(enc, pc, pos):
    enc.zero_grad()
    pc = pc.detach().requires_grad_()
    out = enc(pc, pos)
    (out.square().sum() + out.sum()).backward()
    return out.detach(), [p.grad.clone() for p in enc.parameters()] + [pc.grad]


@pytest.mark.parametrize("color", [False, True])
def test_winner_only_backward_equals_plain_max_pool(color):
    """The encoder's training path (winning points' activations, hand-written backward) gives the plain
    amax results: values, every parameter's gradient, and the points' gradient — where points tie, as
    the sum over the tied pair (one of them takes the whole channel gradient)."""
    torch.manual_seed(0)
    enc = use_fast_paths(DP3Encoder(9, use_pc_color=color))
    pc = torch.rand(6, 300, 6 if color else 3)
    pc[0, 150:] = pc[0, :150]  # duplicated points tie on every channel: amax splits their gradient
    pos = torch.rand(6, 9)
    fast_out, fast_grads = _grads(enc, pc, pos)
    with plain_paths(enc):
        ref_out, ref_grads = _grads(enc, pc, pos)
    torch.testing.assert_close(fast_out, ref_out, rtol=1e-6, atol=1e-6)
    *fast_params, fast_pc = fast_grads
    *ref_params, ref_pc = ref_grads
    for got, want in zip(fast_params, ref_params):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(fast_pc[1:], ref_pc[1:], rtol=1e-4, atol=1e-5)
    tied = lambda g: g[0, :150] + g[0, 150:]  # noqa: E731
    assert tied(ref_pc).abs().sum() > 0
    torch.testing.assert_close(tied(fast_pc), tied(ref_pc), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("color", [False, True])
@pytest.mark.parametrize("grad", [True, False])
def test_fast_encoder_equals_plain(compare, color, grad):
    """Without ties: values and gradients (points and parameters), over several cache-sized chunks."""
    torch.manual_seed(1)
    enc = DP3Encoder(9, use_pc_color=color)
    compare(enc, torch.rand(4, 1500, 6 if color else 3), torch.rand(4, 9), grad=grad, grad_rtol=1e-4)


def test_backward_keeps_only_the_winning_points():
    """Training keeps the activations of the points that win some channel, no others: far fewer than the
    cloud (the source of the speed)."""
    torch.manual_seed(0)
    mlp = DP3Encoder(9).point_encoder.mlp
    pc = torch.rand(4, 512, 3)
    out = max_pool_points(mlp, pc)
    pool = out.grad_fn.next_functions[0][0]  # under the trailing ReLU: the pooling node, its autograd context
    assert type(pool).__name__ == "_WinnersMaxPoolBackward"
    kept = torch.cat([rows for rows, _, _ in pool.chunks])
    with torch.no_grad():
        pre = mlp[:-1](pc)
    expected = (pre == pre.amax(dim=1, keepdim=True)).any(dim=-1).view(-1).nonzero().squeeze(1)
    assert torch.equal(kept, expected) and len(kept) < 0.5 * 4 * 512
    with torch.no_grad():  # inference: the plain pooled values
        torch.testing.assert_close(max_pool_points(mlp, pc), mlp(pc).amax(dim=1))


def test_other_per_point_networks_pool_plainly():
    torch.manual_seed(0)
    mlp = torch.nn.Sequential(torch.nn.Linear(3, 16), torch.nn.GELU(), torch.nn.Linear(16, 8))
    pc = torch.rand(3, 40, 3)
    out = max_pool_points(mlp, pc)
    out.sum().backward()
    got = [p.grad.clone() for p in mlp.parameters()]
    mlp.zero_grad()
    mlp(pc).amax(dim=1).sum().backward()
    torch.testing.assert_close(out, mlp(pc).amax(dim=1))
    for g, p in zip(got, mlp.parameters()):
        torch.testing.assert_close(g, p.grad)


def test_second_backward_through_the_encoder_is_refused_clearly():
    mlp = DP3Encoder(9).point_encoder.mlp
    out = max_pool_points(mlp, torch.rand(2, 64, 3)).sum()
    out.backward(retain_graph=True)
    with pytest.raises(RuntimeError, match="backward ran twice"):
        out.backward()


def test_encoder_trains_under_mixed_precision():
    """Under bf16 autocast the PointNet's training path multiplies in bf16 (LayerNorms and the parameters'
    gradients fp32): values and gradients near the plain layers' under the same autocast, and near fp32."""
    torch.manual_seed(0)
    mlp = DP3Encoder(9).point_encoder.mlp
    pc = torch.rand(3, 1500, 3)  # several cache-sized chunks

    def run(fast: bool, bf16: bool):
        mlp.zero_grad()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = max_pool_points(mlp, pc) if fast else mlp(pc).amax(1)
        out.float().square().sum().backward()
        return out.float().detach(), [p.grad.clone() for p in mlp.parameters()]

    fp32_out, fp32_grads = run(True, False)
    out, grads = run(True, True)
    plain_out, plain_grads = run(False, True)
    assert not torch.equal(out, fp32_out)  # bf16 ran
    assert all(g.dtype == torch.float32 for g in grads)
    rel = lambda a, b: ((a - b).norm() / b.norm()).item()  # noqa: E731
    # no further from fp32 than the plain layers under the same autocast (bf16's rounding, ~5-9 % on
    # the gradients of this random network), values and every gradient
    assert rel(out, fp32_out) <= 1.25 * rel(plain_out, fp32_out) + 1e-4
    for g, p, r in zip(grads, plain_grads, fp32_grads):
        assert rel(g, r) <= 1.25 * rel(p, r) + 1e-3 and rel(g, r) < 0.15
