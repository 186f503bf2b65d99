"""Conditional flow matching on DP3's encoder and the preset's UNet (as FlowPolicy and ManiFlow build on DP3).

The path from noise ε to the normalised action horizon x is straight: x_t = (1 − t)·ε + t·x, t ∈ [0, 1],
with velocity x − ε (rectified flow, Liu et al. 2022; flow matching, Lipman et al. 2022). The UNet sees
(x_t, t, observations) and predicts either the clean actions x̂ (``prediction_type="sample"``, trained with
the MSE to x, the velocity then (x̂ − x_t)/(1 − t)) or the velocity itself (``"velocity"``, MSE to x − ε).
Sampling integrates the velocity from t = 0 with Euler steps; one step is a single denoiser call.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from ..base import Policy
from ..sampler import LinearForm, Sampler, StepForm
from .config import FLOW_PREDICTIONS, FLOW_SAMPLERS, TIME_SAMPLINGS, FlowConfig


class EulerSampler(Sampler):
    """Euler integration of the velocity on K equal steps from t = 0 (noise) to t = 1 (actions)."""

    name = "euler"

    def __init__(self, config: FlowConfig) -> None:
        k = config.num_inference_steps
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ValueError(f"policy.num_inference_steps (--steps) must be a positive integer, got {k!r}")
        self.times = [i / k for i in range(k)]
        self.dt = 1.0 / k
        self.timesteps = [t * config.num_train_timesteps for t in self.times]  # what the time embedding sees
        self.clip = config.clip_sample
        self.predicts_sample = config.prediction_type == "sample"

    def velocity(self, out: Tensor, i: int, x: Tensor) -> Tensor:
        if not self.predicts_sample:
            return out
        if self.clip:
            out = out.clamp(-1.0, 1.0)  # the normalised action range
        return (out - x) / (1 - self.times[i])

    def update(self, out: Tensor, i: int, x: Tensor, state) -> Tensor:
        x = x + self.dt * self.velocity(out, i, x)
        if self.clip and i == len(self.times) - 1:
            x = x.clamp(-1.0, 1.0)
        return x

    def noised(self, x0: Tensor, noise: Tensor, i: int) -> Tensor:
        t = self.times[i]
        return (1 - t) * noise + t * x0

    def linear_form(self) -> LinearForm:
        """The Euler step as numbers: x + dt·(x̂ − x)/(1 − t) for a sample prediction (x̂ clipped to ±1 with
        ``clip_sample``), x + dt·out for a velocity; the final sample clipped with ``clip_sample``."""
        clip = 1.0 if self.clip else None
        steps = []
        for t in self.times:
            if self.predicts_sample:
                k = self.dt / (1 - t)
                steps.append(StepForm(0.0, 1.0, clip, 1 - k, k, 0.0, 0.0, t, 1 - t))
            else:
                steps.append(StepForm(0.0, 0.0, None, 1.0, 0.0, self.dt, 0.0, t, 1 - t))
        return LinearForm(tuple(float(t) for t in self.timesteps), tuple(steps), final_clip=clip)


class FlowPolicy(Policy):
    family = "flow"
    config_class = FlowConfig

    @classmethod
    def check_config(cls, config) -> None:
        if not isinstance(config, FlowConfig):
            raise ValueError(f"a flow policy needs a FlowConfig (policy.type: flow), got {type(config).__name__}")
        super().check_config(config)
        if config.sampler not in FLOW_SAMPLERS:
            raise ValueError(f"policy.sampler must be one of {', '.join(FLOW_SAMPLERS)} for a flow policy, "
                             f"got {config.sampler!r}")
        if config.prediction_type not in FLOW_PREDICTIONS:
            raise ValueError(f"policy.prediction_type must be one of {', '.join(FLOW_PREDICTIONS)} for a flow "
                             f"policy, got {config.prediction_type!r}")
        if config.time_sampling not in TIME_SAMPLINGS:
            raise ValueError(f"policy.time_sampling must be one of {', '.join(TIME_SAMPLINGS)}, "
                             f"got {config.time_sampling!r}")

    def make_sampler(self, config: FlowConfig) -> Sampler:
        if config.sampler not in FLOW_SAMPLERS:
            raise ValueError(f"policy.sampler must be one of {', '.join(FLOW_SAMPLERS)} for a flow policy, "
                             f"got {config.sampler!r}")
        return EulerSampler(config)

    def sample_times(self, batch: int, device: torch.device) -> Tensor:
        if self.config.time_sampling == "beta":
            beta = torch.distributions.Beta(torch.tensor(1.5), torch.tensor(1.0))
            return (1 - beta.sample((batch,))).to(device)
        return torch.rand(batch, device=device)

    def compute_loss(self, batch: Mapping[str, Any], noise: Tensor | None = None,
                     times: Tensor | None = None) -> Tensor:
        """MSE between the UNet's output and its target on the path (x, or the velocity x − ε)."""
        obs, x = self.check_training_batch(batch)
        cond = self.encode_obs(obs)
        if noise is None:
            noise = torch.randn_like(x)
        if times is None:
            times = self.sample_times(x.shape[0], x.device)
        t = times.view(-1, 1, 1)
        x_t = (1 - t) * noise + t * x
        pred = self.model(x_t, times * self.config.num_train_timesteps, cond)
        # .float(): the loss in fp32 when the UNet ran under bf16 autocast (train.precision=bf16)
        return F.mse_loss(pred.float(), x if self.config.prediction_type == "sample" else x - noise)
