"""Deployment backends: where a policy's denoiser step runs.

Every backend samples with the policy's own loop (:meth:`Policy.predict_trajectory`, the family's
:class:`~mamba_policy.policies.sampler.Sampler`) through the denoiser interface (``precompute`` once per
chunk, ``step`` per call) and replaces only the step: ``"torch"`` (:class:`TorchBackend`, always available),
``"onnx"`` (the step in ONNX Runtime; the ``onnx`` extra) or ``"openvino"`` (the same graph in OpenVINO; the
``openvino`` extra, fastest on Intel CPUs; int8 weights with the ``int8`` extra). The policy never imports
this package, so training does not load it. In fp32 each returns the eager policy's actions within 1e-4.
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


def make_sampler(policy, backend: str = "torch", precision: str = "fp32", threads: int | None = None) -> Backend:
    """The backend ``backend`` for ``policy``; in fp32 each returns the eager policy's actions within 1e-4.
    ``precision="int8"`` (OpenVINO only, the ``int8`` extra) stores the weights as int8: faster at batch 1,
    with actions that differ from the eager policy's (``mamba-policy bench`` reports by how much)."""
    if check_precision(precision) != "fp32" and backend != "openvino":
        raise ValueError(f"precision {precision!r} needs the openvino backend, not {backend!r}")
    if backend == "torch":
        return TorchBackend(policy)
    if backend == "onnx":
        from .onnx_sampler import OnnxSampler  # the optional runtimes load only when asked for

        return OnnxSampler(policy, threads=threads)
    if backend == "openvino":
        from .openvino_sampler import OpenVinoSampler

        return OpenVinoSampler(policy, threads=threads, precision=precision)
    raise ValueError(f"unknown inference backend {backend!r}; choose one of {INFERENCE_BACKENDS}")
