"""The denoiser step of the fast sampler in OpenVINO's CPU runtime.

A batch-1 denoiser step is ~145 MB of matrix-vector products with a few hundred small elementwise
operators between them. OpenVINO's CPU plugin fuses runs of those operators into single kernels and into
its matmuls, and does reshapes in place, so the same exported graph takes less time per step than in
onnxruntime; its matrix-vector kernels are no
faster than onnxruntime's on the ~1 MB matrices and a little faster on the 4 MB ones
(``python benchmarks/step_runtimes.py`` measures both side by side). Precision is pinned to fp32 (OpenVINO
would otherwise pick bf16 on CPUs that have it), so actions equal the eager policy's within 1e-4.

Needs the ``openvino`` extra (``pip install mamba-policy[openvino]``); the graph comes from
:func:`onnx_sampler.export_onnx`.
"""

from __future__ import annotations

import os
from pathlib import Path

from .onnx_sampler import ExportedStepSampler


def _require_openvino():
    try:
        import openvino
    except ImportError as e:  # pragma: no cover - exercised only without the extra
        raise ImportError("the OpenVINO sampler needs the openvino extra: pip install 'mamba-policy[openvino]'") from e
    return openvino


def infer_request(path: str | os.PathLike, threads: int):
    """An OpenVINO CPU infer request for the graph at ``path``: fp32, latency mode, one stream."""
    compiled = _require_openvino().Core().compile_model(str(path), "CPU", {
        "INFERENCE_PRECISION_HINT": "f32", "PERFORMANCE_HINT": "LATENCY",
        "INFERENCE_NUM_THREADS": str(threads), "NUM_STREAMS": "1"})
    return compiled.create_infer_request()


class OpenVinoSampler(ExportedStepSampler):
    """Denoiser steps in OpenVINO's CPU plugin, fp32, latency mode, ``threads`` inference threads."""

    def __init__(self, policy, threads: int | None = None, cache_dir: str | os.PathLike | None = None) -> None:
        _require_openvino()  # fail before exporting, with the extra's name
        super().__init__(policy, threads, cache_dir)

    def _load(self, path: Path):
        return infer_request(path, self.threads)

    def _run(self, request, x, film):
        request.infer({"x": x, "film": film})
        return request.get_output_tensor(0).data.copy()
