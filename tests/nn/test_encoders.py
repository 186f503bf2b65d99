import pytest
import torch

from mamba_policy.nn import encoders
from mamba_policy.nn.encoders import DP3Encoder


def _grads(enc, pc, pos):
    enc.zero_grad()
    out = enc(pc, pos)
    (out.square().sum() + out.sum()).backward()
    return out.detach(), [p.grad.clone() for p in enc.parameters()]


@pytest.mark.parametrize("color", [False, True])
def test_winner_only_backward_equals_plain_max_pool(monkeypatch, color):
    """The encoder's training path (max-pool winners re-run with autograd) gives the plain amax results."""
    torch.manual_seed(0)
    enc = DP3Encoder(9, use_pc_color=color)
    pc = torch.rand(6, 300, 6 if color else 3)
    pc[0, 150:] = pc[0, :150]  # duplicated points tie on every channel
    pos = torch.rand(6, 9)
    fast_out, fast_grads = _grads(enc, pc, pos)
    monkeypatch.setattr(encoders, "max_pool_points", lambda mlp, points: mlp(points).amax(dim=1))
    ref_out, ref_grads = _grads(enc, pc, pos)
    torch.testing.assert_close(fast_out, ref_out, rtol=1e-6, atol=1e-6)
    for got, want in zip(fast_grads, ref_grads):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)


def test_winner_only_backward_touches_few_points():
    """The re-run covers only points that win a channel: far fewer than the cloud (the source of the speed)."""
    torch.manual_seed(0)
    mlp = DP3Encoder(9).point_encoder.mlp
    pc = torch.rand(4, 512, 3)
    seen = []
    h = mlp.register_forward_hook(lambda m, i, o: seen.append(i[0].shape))
    encoders.max_pool_points(mlp, pc).sum().backward()
    h.remove()
    rerun = seen[-1]
    assert len(rerun) == 2 and rerun[0] <= 4 * 256 and rerun[0] < 0.5 * 4 * 512
    with torch.no_grad():  # inference: the plain pooled values, no re-run
        torch.testing.assert_close(encoders.max_pool_points(mlp, pc), mlp(pc).amax(dim=1))
