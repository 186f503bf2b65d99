"""DP3's observation encoder: a PointNet over the cloud and an MLP over the robot state (reference-spec §3)."""

from __future__ import annotations

from torch import Tensor, nn
import torch


CACHE_POINTS = 4096


def max_pool_points(mlp: nn.Module, points: Tensor) -> Tensor:
    """max over points of a per-point network, (N, P, C) → (N, features), with a cheap exact backward.

    Under max-pooling only the point that wins a feature channel receives that channel's gradient, and
    the network acts on each point alone, so points that win no channel add nothing to any gradient. In
    training, the whole cloud goes through the network without autograd, and only the winning points are
    run again with it: the backward (and the saved activations) shrink to those points. Values equal the
    plain ``mlp(points).amax(1)``; gradients equal its gradients up to float rounding (a tie between points
    with identical features sends the whole gradient through one of them instead of splitting it).
    """
    N, P, C = points.shape
    # ReLU commutes with the max and passes no gradient where it clips, so a trailing ReLU is applied once
    # to the pooled (N, F) values, and the winners are those of its input (for a channel that is ≤ 0
    # everywhere any point wins with value 0 and zero gradient).
    relu_last = isinstance(mlp, nn.Sequential) and len(mlp) > 1 and isinstance(mlp[-1], nn.ReLU)
    body = mlp[:-1] if relu_last else mlp
    # a few thousand points at a time keep each layer's activations in cache: ~2× faster than one pass;
    # 2-D rows, so no layer copies a 3-D view
    flat = points.reshape(N * P, C)
    rows = max(1, CACHE_POINTS // P) * P
    chunks = flat.split(rows)
    if not torch.is_grad_enabled() or not (points.requires_grad or any(p.requires_grad for p in mlp.parameters())):
        pooled = torch.cat([_pool(body, c, P) for c in chunks])
        return torch.relu(pooled) if relu_last else pooled
    with torch.no_grad():
        winner = torch.cat([_winners(body, c, P) for c in chunks])  # (N, F): the point that wins each channel
    chosen = torch.zeros(N, P, dtype=torch.bool, device=points.device).scatter_(1, winner, True).view(-1)
    row = (chosen.cumsum(0) - 1).view(N, P).gather(1, winner)  # winner's row among the chosen points
    feats = mlp(flat[chosen])  # (M, F), M ≪ N·P
    return feats.gather(0, row)


def _pool(body: nn.Module, rows: Tensor, P: int) -> Tensor:
    out = body(rows)
    return out.view(-1, P, out.shape[-1]).amax(dim=1)


def _winners(body: nn.Module, rows: Tensor, P: int) -> Tensor:
    out = body(rows)
    return out.view(-1, P, out.shape[-1]).max(dim=1).indices


class PointNetXYZ(nn.Module):
    """Per-point 3→64→128→256 (LayerNorm + ReLU each), max-pool over points, then 256→out + LayerNorm."""

    def __init__(self, in_channels: int = 3, out_channels: int = 64, widths=(64, 128, 256),
                 final_norm: bool = True) -> None:
        super().__init__()
        layers, c = [], in_channels
        for w in widths:
            layers += [nn.Linear(c, w), nn.LayerNorm(w), nn.ReLU()]
            c = w
        self.mlp = nn.Sequential(*layers)
        self.final_projection = nn.Sequential(nn.Linear(c, out_channels),
                                              nn.LayerNorm(out_channels) if final_norm else nn.Identity())

    def forward(self, points: Tensor) -> Tensor:
        """points (N, P, C) → (N, out)."""
        return self.final_projection(max_pool_points(self.mlp, points))


class PointNetXYZRGB(nn.Module):
    """Colour variant: widths 64-128-256-512, the last Linear without norm or activation."""

    def __init__(self, in_channels: int = 6, out_channels: int = 64, final_norm: bool = True) -> None:
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(in_channels, 64), nn.LayerNorm(64), nn.ReLU(),
            nn.Linear(64, 128), nn.LayerNorm(128), nn.ReLU(),
            nn.Linear(128, 256), nn.LayerNorm(256), nn.ReLU(),
            nn.Linear(256, 512),
        )
        self.final_projection = nn.Sequential(nn.Linear(512, out_channels),
                                              nn.LayerNorm(out_channels) if final_norm else nn.Identity())

    def forward(self, points: Tensor) -> Tensor:
        return self.final_projection(max_pool_points(self.mlp, points))


class DP3Encoder(nn.Module):
    """Encodes each observation step to [point feature ‖ state feature] (64 + 64 by default)."""

    def __init__(self, state_dim: int, out_channels: int = 64, state_mlp=(64, 64), use_pc_color: bool = False,
                 final_norm: bool = True) -> None:
        super().__init__()
        self.use_pc_color = use_pc_color
        self.point_encoder = (PointNetXYZRGB(6, out_channels, final_norm) if use_pc_color
                              else PointNetXYZ(3, out_channels, final_norm=final_norm))
        layers, c = [], state_dim
        for k, w in enumerate(state_mlp):
            layers.append(nn.Linear(c, w))
            if k < len(state_mlp) - 1:
                layers.append(nn.ReLU())
            c = w
        self.state_mlp = nn.Sequential(*layers)
        self.output_dim = out_channels + c

    def forward(self, point_cloud: Tensor, agent_pos: Tensor) -> Tensor:
        """point_cloud (N, P, 3|6), agent_pos (N, Ds) → (N, output_dim)."""
        pts = point_cloud if self.use_pc_color else point_cloud[..., :3]
        return torch.cat([self.point_encoder(pts), self.state_mlp(agent_pos)], dim=-1)
