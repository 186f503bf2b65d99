"""Deployment backends: where a policy's denoiser step runs.

Every backend samples with the policy's own loop (:meth:`Policy.predict_trajectory`, the family's
:class:`~mamba_policy.policies.sampler.Sampler`) through the denoiser interface (``precompute`` once per
chunk, ``step`` per call) and replaces only the step: ``"torch"`` (:class:`TorchBackend`, always available),
``"onnx"`` (the step in ONNX Runtime; the ``onnx`` extra) or ``"openvino"`` (the same graph in OpenVINO; the
``openvino`` extra, fastest on Intel CPUs; int8 weights with the ``int8`` extra). The policy never imports
this package, so training does not load it; the optional runtimes load only when their backend is made. In
fp32 each returns the eager policy's actions within 1e-4.
"""

from __future__ import annotations

from .backend import (INFERENCE_BACKENDS, INFERENCE_PRECISIONS, Backend, FastSampler, TorchBackend,  # noqa: F401
                      action_error, check_precision, sample_inputs)
from .onnx_sampler import OnnxSampler
from .openvino_sampler import OpenVinoSampler


def make_sampler(policy, backend: str = "torch", precision: str = "fp32", threads: int | None = None) -> Backend:
    """The backend ``backend`` for ``policy``; in fp32 each returns the eager policy's actions within 1e-4.
    ``precision="bf16"`` (torch or OpenVINO) runs the networks' matmuls and convs in bf16, fast where the CPU
    has ``avx512_bf16`` or AMX; ``precision="int8"`` (OpenVINO only, the ``int8`` extra) stores the weights as
    int8: faster at batch 1. Both give actions that differ from the eager policy's (:func:`action_error`,
    and ``mamba-policy bench``, report by how much)."""
    check_precision(precision, backend)
    if backend == "torch":
        return TorchBackend(policy, precision=precision)
    if backend == "onnx":
        return OnnxSampler(policy, threads=threads)
    if backend == "openvino":
        return OpenVinoSampler(policy, threads=threads, precision=precision)
    raise ValueError(f"unknown inference backend {backend!r}; choose one of {INFERENCE_BACKENDS}")
