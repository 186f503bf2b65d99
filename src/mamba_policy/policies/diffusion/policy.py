"""The diffusion family: DDPM training on the action horizon, DDIM (or distilled LCM) sampling.

One class serves every diffusion preset (Mamba Policy, its ablations, DP3, Simple DP3); the preset only
changes the denoiser's blocks. The reference trains with x0 prediction on a squared-cosine schedule of 100
steps and samples with 10 DDIM steps (docs/reference.md).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from ...config import PolicyConfig
from ..base import Policy
from . import sampling
from .sampling import ddim_alphas, ddim_update, predicted_x0

BETA_SCHEDULES = ("linear", "scaled_linear", "squaredcos_cap_v2")


class DiffusionPolicy(Policy):
    family = "diffusion"

    @classmethod
    def check_config(cls, config: PolicyConfig) -> None:
        super().check_config(config)
        c = config
        if c.prediction_type not in ("sample", "epsilon"):
            raise ValueError(f"prediction_type must be 'sample' or 'epsilon', got {c.prediction_type!r}")
        if c.num_inference_steps > c.num_train_timesteps:
            raise ValueError(f"policy.num_inference_steps ({c.num_inference_steps}) cannot exceed "
                             f"policy.num_train_timesteps ({c.num_train_timesteps})")
        if c.beta_schedule not in BETA_SCHEDULES:
            raise ValueError(f"policy.beta_schedule must be one of {', '.join(BETA_SCHEDULES)}, "
                             f"got {c.beta_schedule!r}")

    def make_sampler(self, config: PolicyConfig):
        return sampling.make_sampler(config)  # DDIM (either spacing) or LCM

    def configure_sampling(self, config: PolicyConfig) -> None:
        self.sampler = self.make_sampler(config)
        self.noise_scheduler = self.sampler.scheduler  # training noises with it; distillation reads its ᾱ

    def compute_loss(self, batch: Mapping[str, Any], noise: Tensor | None = None,
                     timesteps: Tensor | None = None) -> Tensor:
        """MSE of the denoiser's target (x0 for 'sample', ε for 'epsilon') on a batch of windows.

        batch: point_cloud (B, ≥To, P, 3), agent_pos (B, ≥To, Ds), action (B, T, Da).
        """
        c = self.config
        obs, x0 = self.check_training_batch(batch)
        cond = self.encode_obs(obs)
        if noise is None:
            noise = torch.randn_like(x0)
        if timesteps is None:
            timesteps = torch.randint(0, c.num_train_timesteps, (x0.shape[0],), device=x0.device)
        noisy = self.noise_scheduler.add_noise(x0, noise, timesteps)
        pred = self.model(noisy, timesteps, cond)
        target = x0 if c.prediction_type == "sample" else noise
        return F.mse_loss(pred.float(), target)  # in fp32 when the UNet ran under bf16 autocast

    # ------------------------------------------------------------------ the sampler's pieces, for distillation and tests

    def sampling_table(self):
        """Per-step coefficients of the sampler: (ᾱ_t, ᾱ_prev) for DDIM, (ᾱ_t, ᾱ_next, c_skip, c_out) for LCM."""
        return self.sampler.table

    def sampling_noise(self, noise: Tensor) -> Tensor | None:
        """The re-noising draws of multi-step consistency sampling; None where there are none."""
        return self.sampler.prepare(noise)

    def sampling_step(self, model_out: Tensor, i: int, x: Tensor, table=None, renoise: Tensor | None = None) -> Tensor:
        """Step i of the policy's sampler (the table argument is the sampler's own, kept for callers)."""
        return self.sampler.update(model_out, i, x, renoise)

    def predicted_x0(self, model_out: Tensor, x: Tensor, a_t) -> Tensor:
        return predicted_x0(self.config, model_out, x, a_t)

    def ddim_alphas(self):
        return ddim_alphas(self.noise_scheduler, self.config)

    def ddim_update(self, model_out: Tensor, i: int, x: Tensor, alphas) -> Tensor:
        """Step i of deterministic DDIM given :meth:`ddim_alphas` (tensors allowed: distillation's teacher)."""
        return ddim_update(self.noise_scheduler, self.config, model_out, i, x, alphas)
