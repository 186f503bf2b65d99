"""Samplers for deployment: the eager policy's DDIM sampling, restructured for batch-1 latency.

:func:`make_sampler` picks one: ``"torch"`` (:class:`FastSampler`, always available), ``"onnx"`` (the denoiser
steps in ONNX Runtime; the ``onnx`` extra) or ``"openvino"`` (the same graph in OpenVINO; the ``openvino`` extra,
fastest on Intel CPUs). The policy module never imports this package, so training does not load it.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from ..policy import DiffusionPolicy

INFERENCE_BACKENDS = ("torch", "onnx", "openvino")
INFERENCE_PRECISIONS = ("fp32", "int8")  # int8: weights only, OpenVINO only


def check_precision(precision: str) -> str:
    if precision not in INFERENCE_PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; choose one of {INFERENCE_PRECISIONS}")
    return precision


def make_sampler(policy: DiffusionPolicy, backend: str = "torch", precision: str = "fp32",
                 threads: int | None = None) -> "FastSampler":
    """The sampler for ``backend``; in fp32 each returns the eager policy's actions within 1e-4.
    ``precision="int8"`` (OpenVINO only, the ``int8`` extra) stores the weights as int8: faster at batch 1,
    with actions that differ from the eager policy's (``mamba-policy bench`` reports by how much)."""
    if check_precision(precision) != "fp32" and backend != "openvino":
        raise ValueError(f"precision {precision!r} needs the openvino backend, not {backend!r}")
    if backend == "torch":
        return FastSampler(policy)
    if backend == "onnx":
        from .onnx_sampler import OnnxSampler

        return OnnxSampler(policy, threads=threads)
    if backend == "openvino":
        from .openvino_sampler import OpenVinoSampler

        return OpenVinoSampler(policy, threads=threads, precision=precision)
    raise ValueError(f"unknown inference backend {backend!r}; choose one of {INFERENCE_BACKENDS}")


class FastSampler:
    """The same sampling as :meth:`DiffusionPolicy.predict_trajectory` (DDIM at the policy's step count and
    spacing, or LCM for a distilled policy), with less work per chunk.

    The timestep embeddings of all inference steps and every block's FiLM scale and bias for all of them
    are computed up front in one batched matmul per block (the condition is fixed during sampling, only
    the timestep changes), so each denoising step runs only the convolution/mixer path. Sequence-length-1
    shortcuts (attention over one token is its value projection; a scan from a zero state needs no decay)
    are in the modules' fast paths. ``compile=True`` additionally hands the per-step body to torch.compile.
    Actions equal the eager policy's up to float rounding.
    """

    def __init__(self, policy: DiffusionPolicy, compile: bool = False) -> None:
        self.policy = policy
        self.config = policy.config
        model = policy.model
        self.films = [blk.film for blk in model.residual_blocks()]
        self.body = torch.compile(model.forward_with_cond, dynamic=False) if compile else model.forward_with_cond
        self._scheduler = None
        self._schedule()

    def _schedule(self) -> None:
        # the policy's step count or spacing may change after the sampler is made (policy.set_sampling)
        sched = self.policy.noise_scheduler
        if sched is not self._scheduler or sched.timesteps.tolist() != self.timesteps:
            self._scheduler = sched
            self.timesteps = sched.timesteps.tolist()
            self.table = self.policy.sampling_table()

    @torch.no_grad()
    def predict_trajectory(self, obs: Mapping[str, Any], noise: Tensor | None = None,
                           generator: torch.Generator | None = None, known: Tensor | None = None,
                           mask: Tensor | None = None) -> Tensor:
        """Actions (B, T, Da) for checked observations; with ``known`` (B, T, Da) actions and a ``mask``
        (B, T) of the steps they fix, those steps are inpainted (:meth:`sample`)."""
        pol = self.policy
        obs = pol.check_obs(obs)
        x = pol.initial_noise(obs["point_cloud"].shape[0], noise, generator)
        return self.sample(obs["point_cloud"], obs["agent_pos"], x, known, mask)

    def sample(self, point_cloud: Tensor, agent_pos: Tensor, noise: Tensor, known: Tensor | None = None,
               mask: Tensor | None = None) -> Tensor:
        """Checked observations (B, To, P, C), (B, To, Ds) and noise (B, T, Da) → unnormalised trajectory.
        Subclasses may run :meth:`denoise_step` elsewhere (in onnxruntime or OpenVINO).

        Hard inpainting, forward only: where ``mask`` (B, T) is set, the sample is replaced before every
        denoiser call by ``known`` (unnormalised actions, B × T × Da) noised to that step's level with the
        starting noise, and by ``known`` itself at the end. The other steps of the chunk are denoised
        around them, so a robot's new chunk continues the actions it has already committed to. With one
        step the denoiser sees only noise, and only the fixed steps change."""
        pol = self.policy
        self._schedule()
        feats = pol.encode_obs({"point_cloud": point_cloud, "agent_pos": agent_pos})  # (B, F)
        films = self.film_table(feats)
        x, renoise = noise, pol.sampling_noise(noise)
        if mask is not None:
            m = mask.to(torch.bool)[..., None]
            x0 = pol.normalizer.normalize("action", known.to(noise.dtype))
            levels = self.noise_levels()
        for i in range(len(self.timesteps)):
            if mask is not None:
                x = torch.where(m, levels[i] ** 0.5 * x0 + (1 - levels[i]) ** 0.5 * noise, x)
            x = pol.sampling_step(self.denoise_step(x, films[i]), i, x, self.table, renoise)
        if mask is not None:
            x = torch.where(m, x0, x)
        return pol.normalizer.unnormalize("action", x)

    def noise_levels(self) -> list[float]:
        """ᾱ of the sample that enters each denoiser call."""
        acp = self.policy.noise_scheduler.alphas_cumprod
        return [float(acp[t]) for t in self.timesteps]

    def film_table(self, feats: Tensor) -> Tensor:
        """Every block's FiLM (scale ‖ bias) for every inference step: (S, B, Σ 2·C), one matmul per block."""
        S, B = len(self.timesteps), feats.shape[0]
        t_emb = self.policy.model.diffusion_step_encoder(torch.tensor(self.timesteps, device=feats.device))
        cond = torch.cat([t_emb[:, None].expand(S, B, -1), feats[None].expand(S, B, -1)], dim=-1).reshape(S * B, -1)
        return torch.cat([film.proj(cond) for film in self.films], dim=-1).view(S, B, -1)

    def denoise_step(self, x: Tensor, film: Tensor) -> Tensor:
        """One denoiser call from a row of :meth:`film_table`: x (B, T, Da), film (B, Σ 2·C) → (B, T, Da)."""
        per_block, k = [], 0
        for f in self.films:
            c = f.channels
            per_block.append((film[:, k:k + c, None], film[:, k + c:k + 2 * c, None]))
            k += 2 * c
        return self.body(x.transpose(1, 2), per_block).transpose(1, 2)

    def predict_action_chunk(self, obs, noise=None, generator=None) -> Tensor:
        start = self.config.n_obs_steps - 1
        return self.predict_trajectory(obs, noise, generator)[:, start:start + self.config.n_action_steps]
