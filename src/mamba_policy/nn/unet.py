"""The conditional 1-D UNet over the action horizon, with a pluggable residual block (docs/reference.md §1.4).

Wiring as the reference: len(down_dims) down levels of two blocks each (the last without downsampling),
two mid blocks, len(down_dims)−1 up levels that all upsample, and the first level's skip never used.
``simple=True`` gives Simple DP3's layout: one block per level and one mid block.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .blocks import BlockConfig, Conv1dBlock, Downsample1d, SinusoidalPosEmb, Upsample1d, build_block


class ConditionalUnet1D(nn.Module):
    def __init__(
        self, action_dim: int, global_cond_dim: int, down_dims: list[int], block: BlockConfig,
        diffusion_step_embed_dim: int = 128, simple: bool = False,
    ) -> None:
        super().__init__()
        dsed = diffusion_step_embed_dim
        self.diffusion_step_encoder = nn.Sequential(
            SinusoidalPosEmb(dsed), nn.Linear(dsed, 4 * dsed), nn.Mish(), nn.Linear(4 * dsed, dsed)
        )
        cond_dim = dsed + global_cond_dim
        dims = [action_dim, *down_dims]
        pairs = list(zip(dims[:-1], dims[1:]))
        per_level = 1 if simple else 2

        def level(c_in: int, c_out: int, resample: nn.Module) -> nn.ModuleList:
            blocks = [build_block(c_in, c_out, cond_dim, block)]
            blocks += [build_block(c_out, c_out, cond_dim, block) for _ in range(per_level - 1)]
            return nn.ModuleList([*blocks, resample])

        self.down_modules = nn.ModuleList(
            level(i, o, Downsample1d(o) if k < len(pairs) - 1 else nn.Identity())
            for k, (i, o) in enumerate(pairs)
        )
        mid = down_dims[-1]
        self.mid_modules = nn.ModuleList(build_block(mid, mid, cond_dim, block) for _ in range(per_level))
        self.up_modules = nn.ModuleList(
            level(2 * o, i, Upsample1d(i)) for i, o in reversed(pairs[1:])
        )
        self.final_conv = nn.Sequential(
            Conv1dBlock(down_dims[0], down_dims[0], block.kernel_size, block.n_groups),
            nn.Conv1d(down_dims[0], action_dim, 1),
        )
        self.horizon_multiple = 2 ** (len(down_dims) - 1)

    def forward(self, sample: Tensor, timestep: Tensor, global_cond: Tensor) -> Tensor:
        """sample (B, T, Da), timestep (B,) or scalar, global_cond (B, C) → (B, T, Da)."""
        x = sample.transpose(1, 2)
        t = torch.as_tensor(timestep, device=x.device)
        if t.dim() == 0:
            t = t.expand(x.shape[0])
        cond = torch.cat([self.diffusion_step_encoder(t), global_cond], dim=-1)
        return self.forward_with_cond(x, cond).transpose(1, 2)

    def forward_with_cond(self, x: Tensor, cond: Tensor | list) -> Tensor:
        """Channels-first body, given the full FiLM condition [t_emb ‖ obs features], or one precomputed
        (scale, bias) per residual block in the order of :meth:`residual_blocks`."""
        per_block = isinstance(cond, list)
        k = 0
        skips = []

        def run(blk, x):
            nonlocal k
            out = blk(x, cond[k] if per_block else cond)
            k += 1
            return out

        for *blocks, down in self.down_modules:
            for blk in blocks:
                x = run(blk, x)
            skips.append(x)
            x = down(x)
        for blk in self.mid_modules:
            x = run(blk, x)
        for *blocks, up in self.up_modules:
            x = torch.cat([x, skips.pop()], dim=1)
            for blk in blocks:
                x = run(blk, x)
            x = up(x)
        return self.final_conv(x)

    @property
    def film_width(self) -> int:
        """Width of one row of :meth:`film_table`: every residual block's scale and bias."""
        return 2 * sum(self._film_channels())

    def film_table(self, timesteps: Tensor, global_cond: Tensor) -> Tensor:
        """Every residual block's FiLM (scale ‖ bias) at each of S timesteps for a fixed condition:
        (S, B, film_width), one matmul per block. Sampling calls the denoiser S times with one condition,
        so this is computed once per chunk and each call runs only the convolution and mixer path."""
        S, B = len(timesteps), global_cond.shape[0]
        t_emb = self.diffusion_step_encoder(torch.as_tensor(timesteps, device=global_cond.device))
        cond = torch.cat([t_emb[:, None].expand(S, B, -1), global_cond[None].expand(S, B, -1)], dim=-1)
        cond = cond.reshape(S * B, -1)
        return torch.cat([blk.film.proj(cond) for blk in self.residual_blocks()], dim=-1).view(S, B, -1)

    def denoise(self, sample: Tensor, films: Tensor) -> Tensor:
        """The denoiser given one row of :meth:`film_table`: sample (B, T, Da), films (B, film_width) → (B, T, Da);
        equal to :meth:`forward` at that row's timestep and condition."""
        per_block, k = [], 0
        for c in self._film_channels():
            per_block.append((films[:, k:k + c, None], films[:, k + c:k + 2 * c, None]))
            k += 2 * c
        return self.forward_with_cond(sample.transpose(1, 2), per_block).transpose(1, 2)

    def _film_channels(self) -> tuple[int, ...]:
        channels = self.__dict__.get("_film_channels_cache")  # fixed by the architecture; a plain attribute
        if channels is None:
            channels = self.__dict__["_film_channels_cache"] = tuple(b.film.channels for b in self.residual_blocks())
        return channels

    def residual_blocks(self) -> list[nn.Module]:
        """The residual blocks in the order the body runs them."""
        blocks = [b for *bs, _ in self.down_modules for b in bs]
        blocks += list(self.mid_modules)
        blocks += [b for *bs, _ in self.up_modules for b in bs]
        return blocks
