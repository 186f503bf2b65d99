"""DP3's observation encoder: a PointNet over the cloud and an MLP over the robot state (docs/reference.md §3).

Fast path (``nn.fast``, switched on by ``use_fast_paths``): ``pointnet_pool`` (fast/pointnet.py) runs
PointNetXYZ's and PointNetXYZRGB's ``mlp(points).amax(1)`` in cache-sized chunks of points, and in training
keeps only the winning points' activations for a hand-written backward. Same values; the same gradients
up to float rounding (a tie sends a channel's gradient through one of the tied points).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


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
        return self.final_projection(self.mlp(points).amax(dim=1))  # (N, P, C) → (N, features) → (N, out)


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
        return self.final_projection(self.mlp(points).amax(dim=1))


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
