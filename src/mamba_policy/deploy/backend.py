"""What a deployment backend is: a policy whose denoiser step runs somewhere else.

Every backend samples with the policy's own loop (:meth:`Policy.predict_trajectory`) through the denoiser
interface and replaces only :meth:`Backend.step`; :mod:`.fast` picks one by name.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

INFERENCE_BACKENDS = ("torch", "onnx", "openvino")
INFERENCE_PRECISIONS = ("fp32", "int8")  # int8: weights only, OpenVINO only


def check_precision(precision: str) -> str:
    if precision not in INFERENCE_PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; choose one of {INFERENCE_PRECISIONS}")
    return precision


class Backend:
    """A policy whose denoiser step runs somewhere else; everything else is the policy's."""

    name = "backend"

    def __init__(self, policy) -> None:
        self.policy = policy

    @property
    def config(self):
        return self.policy.config

    def step(self, x: Tensor, cond: Tensor) -> Tensor:
        raise NotImplementedError

    def predict_trajectory(self, obs: Mapping[str, Any], noise: Tensor | None = None,
                           generator: torch.Generator | None = None, known: Tensor | None = None,
                           mask: Tensor | None = None) -> Tensor:
        """As :meth:`Policy.predict_trajectory` (inpainting included), with this backend's step."""
        return self.policy.predict_trajectory(obs, noise, generator, known=known, mask=mask, step=self.step)

    def predict_action_chunk(self, obs, noise=None, generator=None) -> Tensor:
        start = self.config.n_obs_steps - 1
        return self.predict_trajectory(obs, noise, generator)[:, start:start + self.config.n_action_steps]


class TorchBackend(Backend):
    """The step in PyTorch, as the eager policy runs it; ``compile=True`` hands it to torch.compile."""

    name = "torch"

    def __init__(self, policy, compile: bool = False) -> None:
        super().__init__(policy)
        self._step = torch.compile(policy.step, dynamic=False) if compile else policy.step

    def step(self, x: Tensor, cond: Tensor) -> Tensor:
        return self._step(x, cond)


FastSampler = TorchBackend  # the name earlier releases used
