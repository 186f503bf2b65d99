"""The sampling loop every family shares: start from noise, call the denoiser once per step, update.

A family's sampler says only what differs: at which timesteps the denoiser is called (:attr:`timesteps`,
what the UNet's time embedding sees), how one output moves the sample (:meth:`update`), and how a known
action looks at a step's noise level (:meth:`noised`, for inpainting). The loop itself, in :meth:`run`, is
the one the eager policy, every deployment backend (PyTorch, ONNX Runtime, OpenVINO, int8) and inpainting
run; a backend only supplies the denoiser call.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import Tensor

Denoise = Callable[[Tensor, int], Tensor]  # (sample, step index) -> the denoiser's output


@dataclass(frozen=True)
class StepForm:
    """One step of a sampler as six numbers, so that a runtime without torch can apply it (``mamba_policy.edge``):

        x̂0 = p·x + q·out, clipped to ±clip when clip is set;
        x_next = r·x + s·x̂0 + u·out + w·z_i          (z_i: the chunk's i-th re-noising draw, where w ≠ 0)

    and ``known_a·x0 + known_b·noise`` is :meth:`Sampler.noised` at this step (inpainting)."""

    p: float
    q: float
    clip: float | None
    r: float
    s: float
    u: float
    w: float
    known_a: float
    known_b: float


@dataclass(frozen=True)
class LinearForm:
    """A whole sampler as numbers: its timesteps, one :class:`StepForm` per step, the clip of the final sample
    (None: none) and whether it re-noises from draws seeded by the starting noise (LCM, more than one step)."""

    timesteps: tuple[float, ...]
    steps: tuple[StepForm, ...]
    final_clip: float | None = None
    renoise: bool = False

    def to_dict(self) -> dict:
        return {"timesteps": list(self.timesteps), "steps": [asdict(s) for s in self.steps],
                "final_clip": self.final_clip, "renoise": self.renoise}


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

    def linear_form(self) -> LinearForm:
        """:meth:`update` and :meth:`noised` as coefficients (:class:`LinearForm`), for an exported policy's
        runtime; a sampler whose update is not of that form raises NotImplementedError naming itself."""
        raise NotImplementedError(f"the {self.name} sampler has no linear form: it cannot be exported")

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
