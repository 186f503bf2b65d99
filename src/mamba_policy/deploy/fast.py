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
                      check_precision)
from .onnx_sampler import OnnxSampler
from .openvino_sampler import OpenVinoSampler


def make_sampler(policy, backend: str = "torch", precision: str = "fp32", threads: int | None = None) -> Backend:
    """The backend ``backend`` for ``policy``; in fp32 each returns the eager policy's actions within 1e-4.
    ``precision="int8"`` (OpenVINO only, the ``int8`` extra) stores the weights as int8: faster at batch 1,
    with actions that differ from the eager policy's (``mamba-policy bench`` reports by how much)."""
    if check_precision(precision) != "fp32" and backend != "openvino":
        raise ValueError(f"precision {precision!r} needs the openvino backend, not {backend!r}")
    if backend == "torch":
        return TorchBackend(policy)
    if backend == "onnx":
        return OnnxSampler(policy, threads=threads)
    if backend == "openvino":
        return OpenVinoSampler(policy, threads=threads, precision=precision)
    raise ValueError(f"unknown inference backend {backend!r}; choose one of {INFERENCE_BACKENDS}")
