"""How a policy samples: its diffusers scheduler and the closed-form consistency (LCM) step.

A policy samples with DDIM (``sampler="ddim"``, the reference's: 10 steps, "leading" spacing) or, once
consistency-distilled (``mamba-policy distill``), with diffusers' LCMScheduler (``sampler="lcm"``). The
DDIM update itself is :meth:`DiffusionPolicy.ddim_update`; every sampler (eager, FastSampler, ONNX,
OpenVINO) goes through :meth:`DiffusionPolicy.sampling_step`, so they all follow these settings.
"""

from __future__ import annotations

import hashlib

import torch
from torch import Tensor

SAMPLERS = ("ddim", "lcm")
TIMESTEP_SPACINGS = ("leading", "trailing")
SIGMA_DATA, TIMESTEP_SCALING = 0.5, 10.0  # LCMScheduler's boundary condition (its defaults)


def consistency_scalings(t):
    """(c_skip, c_out) at timestep(s) t, floats or tensors: a consistency model outputs c_skip·x_t + c_out·x̂0,
    which is x_t itself at t = 0 (c_skip = 1, c_out = 0) and almost x̂0 at large t."""
    s = t * TIMESTEP_SCALING
    return SIGMA_DATA ** 2 / (s ** 2 + SIGMA_DATA ** 2), s / (s ** 2 + SIGMA_DATA ** 2) ** 0.5


def make_scheduler(c):
    """DDIM with the config's timestep spacing ("leading" puts a single step at t = 0, on pure noise;
    "trailing" at t = T−1), or for ``sampler="lcm"`` LCMScheduler, whose timesteps lie on the distillation
    grid of ``lcm_grid_steps`` (1 → [99], 2 → [99, 49], 4 → [99, 79, 49, 29])."""
    from diffusers import DDIMScheduler, LCMScheduler

    steps = c.num_inference_steps
    if c.sampler not in SAMPLERS:
        raise ValueError(f"policy.sampler must be one of {', '.join(SAMPLERS)}, got {c.sampler!r}")
    if c.timestep_spacing not in TIMESTEP_SPACINGS:
        raise ValueError(f"policy.timestep_spacing must be one of {', '.join(TIMESTEP_SPACINGS)}, "
                         f"got {c.timestep_spacing!r}")
    limit = c.lcm_grid_steps if c.sampler == "lcm" else c.num_train_timesteps
    if isinstance(steps, bool) or not isinstance(steps, int) or not 1 <= steps <= limit:
        raise ValueError(f"policy.num_inference_steps (--steps) must be an integer in [1, {limit}] for the "
                         f"{c.sampler} sampler of this policy, got {steps!r}")
    common = dict(num_train_timesteps=c.num_train_timesteps, beta_schedule=c.beta_schedule,
                  clip_sample=c.clip_sample, set_alpha_to_one=True, steps_offset=0, prediction_type=c.prediction_type)
    if c.sampler == "lcm":
        sched = LCMScheduler(**common, original_inference_steps=c.lcm_grid_steps, timestep_scaling=TIMESTEP_SCALING)
    else:
        sched = DDIMScheduler(**common, timestep_spacing=c.timestep_spacing)
    sched.set_timesteps(steps)
    return sched


def lcm_table(sched) -> list[tuple[float, float, float, float]]:
    """(ᾱ_t, ᾱ_next, c_skip, c_out) per step of an LCMScheduler, ᾱ_next that of the next timestep."""
    ts, acp = sched.timesteps.tolist(), sched.alphas_cumprod
    return [(float(acp[t]), float(acp[ts[i + 1]]) if i + 1 < len(ts) else float(sched.final_alpha_cumprod),
             *consistency_scalings(float(t))) for i, t in enumerate(ts)]


def lcm_step(x0: Tensor, i: int, x: Tensor, table, renoise: Tensor | None) -> Tensor:
    """LCMScheduler.step from a clipped x̂0: c_out·x̂0 + c_skip·x_t, re-noised to the next timestep with
    ``renoise[i]`` except after the last step."""
    _, a_next, c_skip, c_out = table[i]
    denoised = c_out * x0 + c_skip * x
    if i == len(table) - 1:
        return denoised
    return a_next ** 0.5 * denoised + (1 - a_next) ** 0.5 * renoise[i]


def renoise_draws(noise: Tensor, steps: int) -> Tensor:
    """(steps−1, B, T, Da) standard normal draws, each sample's a fixed function of its starting noise
    ``noise[b]``: a chunk stays a function of (observations, noise), in every sampler and batch."""
    draws = []
    for row in noise.detach().to("cpu", torch.float32).contiguous():
        seed = int.from_bytes(hashlib.blake2b(row.numpy().tobytes(), digest_size=8).digest(), "little") >> 1
        draws.append(torch.randn((steps - 1, *row.shape), generator=torch.Generator().manual_seed(seed)))
    return torch.stack(draws, 1).to(noise.device)
