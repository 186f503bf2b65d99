"""How a diffusion policy samples: DDIM (the reference's) and, once consistency-distilled, LCM.

A policy samples with DDIM (``sampler="ddim"``, the reference's: 10 steps, "leading" spacing) or, once
consistency-distilled (``mamba-policy distill``), with diffusers' LCMScheduler (``sampler="lcm"``). The
schedulers come from diffusers; their updates are restated here in a few tensor ops (diffusers' ``step()``
does general-purpose bookkeeping that costs more per call than the rest of a fast step outside the
denoiser), equal within float rounding, and run in the shared loop of :class:`~..sampler.Sampler`.
"""

from __future__ import annotations

import hashlib

import torch
from torch import Tensor

from ..sampler import LinearForm, Sampler, StepForm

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


def predicted_x0(config, model_out: Tensor, x: Tensor, a_t) -> Tensor:
    """x̂0 from the denoiser's output at ᾱ_t (a float or a tensor broadcastable against x), unclipped."""
    if config.prediction_type == "epsilon":
        return (x - (1 - a_t) ** 0.5 * model_out) / a_t ** 0.5
    return model_out


def ddim_alphas(sched, config) -> list[tuple[float, float]] | None:
    """(ᾱ_t, ᾱ_prev) for every inference step, computed once per sampler; None where :func:`ddim_update`'s
    closed form does not cover the scheduler's configuration (thresholding, other prediction types), which
    then falls back to diffusers' ``step()``. prev = t − T // steps for both spacings (diffusers' rule),
    below 0 after the last step, where ᾱ_prev is the final ᾱ = 1."""
    released_x0 = config.ddim_released_bug and config.prediction_type == "sample"  # 0.11.1 had no thresholding
    if not released_x0 and (sched.config.thresholding or config.prediction_type not in ("sample", "epsilon")):
        return None
    stride = sched.config.num_train_timesteps // sched.num_inference_steps
    acp = sched.alphas_cumprod
    return [(float(acp[t]), float(acp[t - stride]) if t - stride >= 0 else float(sched.final_alpha_cumprod))
            for t in sched.timesteps.tolist()]


def ddim_update(sched, config, model_out: Tensor, i: int, x: Tensor, alphas) -> Tensor:
    """Step i of deterministic DDIM (η = 0), given :func:`ddim_alphas`: the update of diffusers'
    DDIMScheduler.step in five tensor ops; equal within float rounding.

    With ``ddim_released_bug`` and x0 prediction it is the update of the released code, diffusers 0.11.1
    (huggingface/diffusers#1486), which used the raw model output as the direction term:
    x_prev = √ᾱ_prev·clip(x̂0) + √(1−ᾱ_prev)·x̂0. The alphas may be tensors broadcastable against x
    (a batch at different steps: distillation's teacher solve)."""
    if alphas is None:
        return sched.step(model_out, int(sched.timesteps[i]), x).prev_sample
    a_t, a_prev = alphas[i]
    if config.prediction_type == "epsilon":
        eps = model_out
        x0 = (x - (1 - a_t) ** 0.5 * model_out) / a_t ** 0.5
    else:
        x0 = model_out
        eps = model_out if config.ddim_released_bug else (x - a_t ** 0.5 * model_out) / (1 - a_t) ** 0.5
    if config.clip_sample:
        clip = sched.config.clip_sample_range
        x0 = x0.clamp(-clip, clip)
    return a_prev ** 0.5 * x0 + (1 - a_prev) ** 0.5 * eps


class DdimSampler(Sampler):
    """Deterministic DDIM at the scheduler's timesteps."""

    name = "ddim"

    def __init__(self, sched, config) -> None:
        self.scheduler, self.config = sched, config
        self.timesteps = sched.timesteps.tolist()
        self.table = self.make_table()
        acp = sched.alphas_cumprod
        self.levels = [float(acp[t]) for t in self.timesteps]  # ᾱ of the sample entering each call

    def make_table(self):
        return ddim_alphas(self.scheduler, self.config)

    def update(self, out: Tensor, i: int, x: Tensor, state) -> Tensor:
        return ddim_update(self.scheduler, self.config, out, i, x, self.table)

    def noised(self, x0: Tensor, noise: Tensor, i: int) -> Tensor:
        return self.levels[i] ** 0.5 * x0 + (1 - self.levels[i]) ** 0.5 * noise

    def _x0_form(self, a_t: float) -> tuple[float, float, float | None]:
        """(p, q, clip) of x̂0 = p·x + q·out at ᾱ_t, as :func:`predicted_x0` and the config's clipping."""
        clip = float(self.scheduler.config.clip_sample_range) if self.config.clip_sample else None
        if self.config.prediction_type == "epsilon":
            return a_t ** -0.5, -((1 - a_t) / a_t) ** 0.5, clip
        return 0.0, 1.0, clip

    def linear_form(self) -> LinearForm:
        """:func:`ddim_update` as numbers: x_prev = √ᾱ_prev·x̂0 + √(1−ᾱ_prev)·ε̂, where ε̂ is the output (ε
        prediction, or x0 prediction with ``ddim_released_bug``) or (x − √ᾱ_t·out)/√(1−ᾱ_t)."""
        if self.table is None:
            return super().linear_form()  # the diffusers fallback (thresholding): no closed form
        steps = []
        for i, (a_t, a_prev) in enumerate(self.table):
            p, q, clip = self._x0_form(a_t)
            direct = self.config.prediction_type == "epsilon" or self.config.ddim_released_bug
            r = 0.0 if direct else ((1 - a_prev) / (1 - a_t)) ** 0.5
            u = (1 - a_prev) ** 0.5 if direct else -((1 - a_prev) * a_t / (1 - a_t)) ** 0.5
            steps.append(StepForm(p, q, clip, r, a_prev ** 0.5, u, 0.0, *self._known(i)))
        return LinearForm(tuple(float(t) for t in self.timesteps), tuple(steps))

    def _known(self, i: int) -> tuple[float, float]:
        return self.levels[i] ** 0.5, (1 - self.levels[i]) ** 0.5


class LcmSampler(DdimSampler):
    """LCMScheduler's multi-step consistency sampling, its re-noising draws a function of the start noise."""

    name = "lcm"

    def make_table(self):
        return lcm_table(self.scheduler)

    def prepare(self, noise: Tensor):
        return renoise_draws(noise, len(self.timesteps)) if len(self.timesteps) > 1 else None

    def update(self, out: Tensor, i: int, x: Tensor, state) -> Tensor:
        x0 = predicted_x0(self.config, out, x, self.table[i][0])
        if self.config.clip_sample:
            clip = self.scheduler.config.clip_sample_range
            x0 = x0.clamp(-clip, clip)
        return lcm_step(x0, i, x, self.table, state)

    def linear_form(self) -> LinearForm:
        """:func:`lcm_step` as numbers: c_skip·x + c_out·x̂0, then (all but the last step) scaled by √ᾱ_next
        and re-noised with √(1−ᾱ_next)·z_i."""
        steps = []
        for i, (a_t, a_next, c_skip, c_out) in enumerate(self.table):
            p, q, clip = self._x0_form(a_t)
            last = i == len(self.table) - 1
            k = 1.0 if last else a_next ** 0.5
            steps.append(StepForm(p, q, clip, k * c_skip, k * c_out, 0.0, 0.0 if last else (1 - a_next) ** 0.5,
                                  *self._known(i)))
        return LinearForm(tuple(float(t) for t in self.timesteps), tuple(steps), renoise=len(steps) > 1)


def make_sampler(config) -> Sampler:
    """The sampler the config names, on its scheduler (:func:`make_scheduler`)."""
    with torch.device("cpu"):  # the schedule's tables are host numbers, also when a policy is built on meta
        sched = make_scheduler(config)
        return (LcmSampler if config.sampler == "lcm" else DdimSampler)(sched, config)
