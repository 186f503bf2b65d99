"""Which runtime runs a batch-1 denoiser step fastest: PyTorch, onnxruntime or OpenVINO, and why.

At batch 1 a denoiser step is a chain of matrix-vector products over weights far larger than the cache,
plus a few hundred small elementwise operators between them. Part 1 runs chains of distinct matrices
(~200 MB each, so every product reads from DRAM) and reports the read bandwidth each runtime's kernels
reach per matrix size; part 2 times one ``mamba_policy`` denoiser step (the exported graph of the fast
sampler) in each runtime.
Runtimes are timed one after the other, not interleaved call by call: each runtime's worker threads
spin after a call and would slow whichever runs next on a 2-core machine.

    python benchmarks/step_runtimes.py [--threads 2] [--blocks 6]
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from mamba_policy.bench_measure import read_bandwidth_gbs
from mamba_policy.deploy.onnx_sampler import ort_session
from mamba_policy.deploy.openvino_sampler import compile_cpu, infer_request
from mamba_policy.model_stats import weight_bytes_read

SHAPES = [(512, 128), (1024, 256), (512, 512), (2048, 512), (1024, 1024)]  # (out, in), as nn.Linear


def block_ms(fn, per_block: int = 10) -> list[float]:
    """Times (ms) of ``per_block`` calls after two untimed ones (the previous runtime's threads may still spin)."""
    fn(), fn()
    times = []
    for _ in range(per_block):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return times


def _median_ms(fn, blocks: int, per_block: int = 10) -> float:
    return statistics.median(t for _ in range(blocks) for t in block_ms(fn, per_block))


def _chain_onnx(weights: list[np.ndarray], path: Path) -> None:
    from onnx import TensorProto, helper, numpy_helper, save

    nodes, inits, prev = [], [], "x"
    for i, w in enumerate(weights):  # y = x Wᵀ, as the exporter writes nn.Linear
        inits.append(numpy_helper.from_array(w, f"w{i}"))
        nodes.append(helper.make_node("Gemm", [prev, f"w{i}"], [f"y{i}"], transB=1))
        if w.shape[0] != w.shape[1]:  # keep the next input's width: take the first `in` outputs
            for n, v in (("s", 0), ("e", w.shape[1]), ("a", 1)):
                inits.append(numpy_helper.from_array(np.array([v], np.int64), f"{n}{i}"))
            nodes.append(helper.make_node("Slice", [f"y{i}", f"s{i}", f"e{i}", f"a{i}"], [f"z{i}"]))
            prev = f"z{i}"
        else:
            prev = f"y{i}"
    graph = helper.make_graph(nodes, "chain", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, weights[0].shape[1]])],
                              [helper.make_tensor_value_info(prev, TensorProto.FLOAT, None)], inits)
    save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(path))


def _runners(path: Path, threads: int) -> dict:
    """Zero-argument callables running the graph at ``path`` in each installed runtime."""
    import onnx

    model = onnx.load(str(path), load_external_data=False)
    feeds = {i.name: np.random.default_rng(0).standard_normal(
        [d.dim_value for d in i.type.tensor_type.shape.dim]).astype(np.float32) * 0.5 for i in model.graph.input}
    out = {}
    if importlib.util.find_spec("onnxruntime"):
        sess = ort_session(path, threads)
        out["onnxruntime"] = lambda: sess.run(None, feeds)
    if importlib.util.find_spec("openvino"):
        req = infer_request(path, threads)
        out["openvino"] = lambda: req.infer(feeds)
    return out


def gemv_bandwidth(threads: int, blocks: int, tmp: Path) -> None:
    print("| matrix (out×in) | MB | " + " | ".join(["torch GB/s", "onnxruntime GB/s", "openvino GB/s"]) + " |")
    print("|---|---|---|---|---|")
    for n_out, n_in in SHAPES:
        nbytes = n_out * n_in * 4
        count = max(8, int(200e6 / nbytes))
        g = torch.Generator().manual_seed(0)
        ws = [torch.randn(n_out, n_in, generator=g) * 0.01 for _ in range(count)]
        x = torch.randn(1, n_in, generator=g)

        def torch_chain():
            for w in ws:
                F.linear(x, w)

        row = {"torch": _median_ms(torch_chain, blocks, 3)}
        path = tmp / f"chain_{n_out}x{n_in}.onnx"
        _chain_onnx([w.numpy() for w in ws], path)
        for name, fn in _runners(path, threads).items():
            row[name] = _median_ms(fn, blocks, 3)
        cells = [f"{count * nbytes / (row[k] / 1e3) / 1e9:.1f}" if k in row else "—"
                 for k in ("torch", "onnxruntime", "openvino")]
        print(f"| {n_out}×{n_in} | {nbytes / 1e6:.2f} | " + " | ".join(cells) + " |")


def denoiser_step(threads: int, blocks: int, tmp: Path) -> None:
    from mamba_policy.bench_measure import _make
    from mamba_policy.deploy.onnx_sampler import export_onnx

    policy = _make("mamba_policy", "adroit/pen", 512, "cpu").eval()
    feats = torch.randn(1, policy.encoder.output_dim * policy.config.n_obs_steps)
    films = policy.model.film_table(policy.sampler.timesteps, feats).detach()  # the conditioning precompute makes
    x = torch.randn(1, policy.config.horizon, policy.config.action_dim)
    with torch.inference_mode():
        row = {"torch": _median_ms(lambda: policy.step(x, films[0]), blocks)}
    path = export_onnx(policy, tmp / "step.onnx")
    for name, fn in _runners(path, threads).items():
        row[name] = _median_ms(fn, blocks)
    print("\n| runtime | mamba_policy denoiser step, batch 1 (ms, median) |\n|---|---|")
    for name, ms in row.items():
        print(f"| {name} | {ms:.2f} |")
    if importlib.util.find_spec("openvino"):
        openvino_profile(path, threads, weight_bytes_read(policy, lambda: policy.step(x, films[0])))


def openvino_profile(path: Path, threads: int, step_bytes: int, calls: int = 30) -> None:
    """Where OpenVINO spends one step: its own per-node timing, by node type, and the read speed its fully
    connected nodes reach on the step's weights, beside the bench's read probe measured just before."""
    import openvino as ov

    core = ov.Core()
    req = compile_cpu(core, core.read_model(str(path)), threads, profile=True).create_infer_request()
    feeds = {i.get_any_name(): np.zeros(tuple(i.shape), np.float32) for i in req.model_inputs}
    for _ in range(5):
        req.infer(feeds)
    probe = read_bandwidth_gbs(200 * 2**20)
    by_type: dict[str, float] = {}
    for _ in range(calls):
        req.infer(feeds)
        for node in req.profiling_info:
            by_type[node.node_type] = by_type.get(node.node_type, 0.0) + node.real_time.total_seconds() * 1e3 / calls
    total = sum(by_type.values())
    print(f"\n| OpenVINO node type | ms per step (mean of {calls}) | share |\n|---|---|---|")
    for kind, ms in sorted(by_type.items(), key=lambda kv: -kv[1])[:8]:
        print(f"| {kind} | {ms:.2f} | {ms / total:.0%} |")
    fc = by_type.get("FullyConnected", 0.0)
    print(f"\nnodes {total:.2f} ms per step; the step's weights ({step_bytes / 1e6:.1f} MB) over the fully connected "
          f"nodes' time: {step_bytes / (fc / 1e3) / 1e9:.1f} GB/s (an upper bound: the other nodes read some of them); "
          f"the bench's read probe just before: {probe:.1f} GB/s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--blocks", type=int, default=6, help="timing blocks per runtime (default 6)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"{args.threads} threads, torch {torch.__version__}\n")
    with tempfile.TemporaryDirectory() as tmp:
        gemv_bandwidth(args.threads, args.blocks, Path(tmp))
        denoiser_step(args.threads, args.blocks, Path(tmp))


if __name__ == "__main__":
    main()
