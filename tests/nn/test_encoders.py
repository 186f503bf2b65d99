import torch

from mamba_policy.nn.encoders import DP3Encoder, PointNetXYZ, PointNetXYZRGB


def test_encoder_shapes_and_max_pool_permutation_invariance():
    enc = DP3Encoder(state_dim=9)
    pc, pos = torch.randn(6, 128, 3), torch.randn(6, 9)
    out = enc(pc, pos)
    assert out.shape == (6, 128)
    perm = torch.randperm(128)
    torch.testing.assert_close(enc(pc[:, perm], pos), out)


def test_encoder_layout():
    enc = DP3Encoder(state_dim=9, state_mlp=(64, 32))
    assert enc.output_dim == 64 + 32 and isinstance(enc.point_encoder, PointNetXYZ)
    assert [m.out_features for m in enc.point_encoder.mlp if isinstance(m, torch.nn.Linear)] == [64, 128, 256]
    color = DP3Encoder(state_dim=9, use_pc_color=True)
    assert isinstance(color.point_encoder, PointNetXYZRGB)
    assert color.point_encoder.mlp[0].in_features == 6 and color.point_encoder.mlp[-1].out_features == 512
    # colour channels are ignored without use_pc_color
    pc, pos = torch.randn(2, 50, 6), torch.randn(2, 9)
    torch.testing.assert_close(enc(pc, pos), enc(pc[..., :3], pos))
