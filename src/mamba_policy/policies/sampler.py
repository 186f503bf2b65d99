"""The sampling loop every family shares: start from noise, call the denoiser once per step, update.

A family's sampler says only what differs: at which timesteps the denoiser is called (:attr:`timesteps`,
what the UNet's time embedding sees), how one output moves the sample (:meth:`update`), and how a known
action looks at a step's noise level (:meth:`noised`, for inpainting). The loop itself, in :meth:`run`, is
the one the eager policy, every deployment backend (PyTorch, ONNX Runtime, OpenVINO, int8) and inpainting
run; a backend only supplies the denoiser call.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import Tensor

Denoise = Callable[[Tensor, int], Tensor]  # (sample, step index) -> the denoiser's output


class Sampler:
    """One family's way to turn noise into a normalised action trajectory in ``len(timesteps)`` calls."""

    name = "sampler"
    timesteps: Sequence[float] = ()

    def prepare(self, noise: Tensor) -> Any:
        """Per-chunk state fixed by the starting noise (e.g. re-noising draws); None when there is none."""
        return None

    def update(self, out: Tensor, i: int, x: Tensor, state: Any) -> Tensor:
        """The sample after step i, given the denoiser's output ``out`` at the sample ``x``."""
        raise NotImplementedError

    def noised(self, x0: Tensor, noise: Tensor, i: int) -> Tensor:
        """Clean (normalised) actions ``x0`` brought to the noise level of the sample entering step i."""
        raise NotImplementedError

    def run(self, denoise: Denoise, noise: Tensor, known: Tensor | None = None,
            mask: Tensor | None = None) -> Tensor:
        """Noise (B, T, Da) → normalised trajectory, calling ``denoise(x, i)`` once per step.

        Hard inpainting, forward only: where ``mask`` (B, T) is set, the sample is replaced before every
        denoiser call by ``known`` (normalised actions, B × T × Da) at that step's noise level, and by
        ``known`` itself at the end; the other steps of the chunk are denoised around them, so a robot's
        new chunk continues the actions it has already committed to."""
        state = self.prepare(noise)
        x = noise
        m = None if mask is None else mask.to(torch.bool)[..., None]
        for i in range(len(self.timesteps)):
            if m is not None:
                x = torch.where(m, self.noised(known, noise, i), x)
            x = self.update(denoise(x, i), i, x, state)
        if m is not None:
            x = torch.where(m, known, x)
        return x
