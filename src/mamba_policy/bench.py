"""`mamba-policy bench`: parameters, FLOPs, training-step time and memory, action-chunk latency — side by side.

Everything is measured in one process and in interleaved rounds (each round times every policy once,
after one untimed call), and medians are reported, because a shared machine's speed drifts. The same run
measures the machine's limits (fp32 matmul rate; read bandwidth over a buffer the size of the weights),
and each figure gets its floor: the FLOP floor for training, and for batch-1 inference the
weight-streaming floor: the bytes of weights the fast path must read per chunk (the encoder and the FiLM
projections once, each denoiser step's weights ten times, counted by :func:`model_stats.weight_bytes_read`)
over the measured read bandwidth.

Ratios to the floors are paired: each timed training step and each timed chunk follows its own short
probe of the limit (best of two), its ratio is taken against that, and the median of those ratios is
reported (``*_over_floor``), so a minute in which the machine is slow slows the probe with the work.
The limits are also measured at the start, before training and at the end, and the ratios against the
best limit measured anywhere in the run (those three and every probe: the strictest reading) are
reported beside (``*_over_best_floor``).
"""

from __future__ import annotations

import argparse
import gc
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

from .allocator import honest_rss, keep_freed_memory

DEFAULT_POLICIES = ("mamba_policy", "mamba_policy_released", "dp3", "simple_dp3")


# ------------------------------------------------------------------------------------------------ limits


def matmul_gflops(n: int = 2048, repeats: int = 5, device: str = "cpu") -> float:
    a, b = torch.randn(n, n, device=device), torch.randn(n, n, device=device)
    times = []
    for _ in range(repeats + 1):
        _sync(device)
        t0 = time.perf_counter()
        a @ b
        _sync(device)
        times.append(time.perf_counter() - t0)
    return 2 * n**3 / min(times[1:]) / 1e9  # the best repeat: a limit, not a typical speed


def read_bandwidth_gbs(nbytes: int, repeats: int = 5, device: str = "cpu", buf: torch.Tensor | None = None) -> float:
    """Bytes per second of a full read (a sum) over a buffer of ``nbytes`` (or over ``buf``, kept by a
    caller that probes often, since allocating and faulting in the buffer takes longer than reading it)."""
    if buf is None:
        buf = torch.ones(max(1, nbytes // 4), device=device)
    times = []
    for _ in range(repeats + 1):
        _sync(device)
        t0 = time.perf_counter()
        buf.sum()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return buf.numel() * buf.element_size() / min(times[1:]) / 1e9


def _floor_ms(amount: float, giga_per_s: float) -> float:
    """Milliseconds to do ``amount`` (FLOPs or bytes) at ``giga_per_s`` (GFLOP/s or GB/s)."""
    return amount / (giga_per_s * 1e9) * 1e3


def _paired(times_ms: list[float], floors_ms: list[float]) -> tuple[float, float]:
    """The median floor and the median of time ÷ floor over pairs measured side by side."""
    return statistics.median(floors_ms), statistics.median(t / f for t, f in zip(times_ms, floors_ms))


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _sync(device) -> None:
    if str(device).startswith("cuda"):
        torch.cuda.synchronize()


# ------------------------------------------------------------------------------------------------ memory


def _peak_rss_reset() -> bool:
    try:  # Linux: writing 5 to clear_refs resets the peak resident set size (VmHWM)
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _rss_mb(field: str) -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field):
                return int(line.split()[1]) / 1024
    return float("nan")


# ------------------------------------------------------------------------------------------------ policies


def _make(preset: str, task: str, points: int, device: str, overrides=()):
    from .config import load_policy_config
    from .policy import DiffusionPolicy

    cfg = load_policy_config(preset, [f"num_points={points}", *overrides], task=task)
    torch.manual_seed(0)
    policy = DiffusionPolicy(cfg)
    g = torch.Generator().manual_seed(0)
    policy.normalizer.fit({"point_cloud": torch.rand(1000, 3, generator=g), "agent_pos": torch.rand(1000, cfg.state_dim, generator=g),
                           "action": torch.rand(1000, cfg.action_dim, generator=g) * 2 - 1})
    return policy.to(device)


def _batch(cfg, B: int, device: str, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return {"point_cloud": torch.rand(B, cfg.horizon, cfg.num_points, 3, generator=g).to(device),
            "agent_pos": torch.rand(B, cfg.horizon, cfg.state_dim, generator=g).to(device),
            "action": (torch.rand(B, cfg.horizon, cfg.action_dim, generator=g) * 2 - 1).to(device)}


class TrainStep:
    """One optimizer step as in training: forward, backward, AdamW, EMA — each part timed."""

    def __init__(self, policy, batch: int, device: str) -> None:
        from .train import make_ema, make_optimizer

        self.policy, self.device = policy.train(), device
        self.batch = _batch(policy.config, batch, device)
        self.opt = make_optimizer(policy.parameters(), lr=1e-4, betas=(0.95, 0.999), weight_decay=1e-6)
        self.ema = make_ema(policy.parameters(), decay=0.9999, use_ema_warmup=True, power=0.75)

    def __call__(self) -> dict[str, float]:
        d = self.device
        t = [time.perf_counter()]
        loss = self.policy.compute_loss(self.batch)
        _sync(d), t.append(time.perf_counter())
        loss.backward()
        _sync(d), t.append(time.perf_counter())
        self.opt.step()
        self.opt.zero_grad(set_to_none=True)
        _sync(d), t.append(time.perf_counter())
        self.ema.step(self.policy.parameters())
        _sync(d), t.append(time.perf_counter())
        return {"forward": t[1] - t[0], "backward": t[2] - t[1], "optimizer": t[3] - t[2], "ema": t[4] - t[3],
                "total": t[4] - t[0]}

    def encoder_seconds(self) -> float:
        """Forward + backward of the encoder alone on this batch (its share of the step)."""
        c = self.policy.config
        pc = self.policy.normalizer.normalize("point_cloud", self.batch["point_cloud"][:, :c.n_obs_steps]).flatten(0, 1)
        pos = self.policy.normalizer.normalize("agent_pos", self.batch["agent_pos"][:, :c.n_obs_steps]).flatten(0, 1)
        _sync(self.device)
        t0 = time.perf_counter()
        self.policy.encoder(pc, pos).sum().backward()
        _sync(self.device)
        self.policy.zero_grad(set_to_none=True)
        return time.perf_counter() - t0

    def peak_memory_mb(self) -> dict[str, float]:
        """CUDA: torch allocated memory at the peak of loss.backward (the paper's figure). CPU: peak RSS growth."""
        if self.device.startswith("cuda"):
            loss = self.policy.compute_loss(self.batch)
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            before = torch.cuda.memory_allocated()
            loss.backward()
            torch.cuda.synchronize()
            peak = torch.cuda.max_memory_allocated()
            self.opt.zero_grad(set_to_none=True)
            return {"train_peak_mem_mb": peak / 2**20, "backward_extra_mem_mb": (peak - before) / 2**20,
                    "memory_kind": "torch.cuda.max_memory_allocated during loss.backward"}
        self.opt.zero_grad(set_to_none=True)
        with honest_rss():
            base = _rss_mb("VmRSS:")
            ok = _peak_rss_reset()
            self()
            peak = _rss_mb("VmHWM:") if ok else float("nan")
        return {"train_peak_mem_mb": peak - base, "memory_kind": "peak resident-set growth over one training step"}


def _chunk_inputs(c, batch: int, device: str, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    obs = {"point_cloud": torch.rand(batch, c.n_obs_steps, c.num_points, 3, generator=g).to(device),
           "agent_pos": torch.rand(batch, c.n_obs_steps, c.state_dim, generator=g).to(device)}
    return obs, torch.randn(batch, c.horizon, c.action_dim, generator=g).to(device)


def chunk_runner(policy, mode: str):
    """``eager`` (the policy itself), an inference backend (torch, onnx, openvino), or a backend with a
    reduced precision after an underscore (openvino_int8): :meth:`DiffusionPolicy.compile_for_inference`."""
    if mode == "eager":
        return policy
    backend, _, precision = mode.partition("_")
    return policy.compile_for_inference(backend, precision=precision or "fp32")


def chunk_timer(policy, batch: int, mode: str, device: str):
    """A zero-argument timer of one action chunk in ``mode`` (see :func:`chunk_runner`)."""
    obs, noise = _chunk_inputs(policy.config, batch, device)
    runner = chunk_runner(policy, mode)

    def run() -> float:
        _sync(device)
        t0 = time.perf_counter()
        with torch.inference_mode():
            runner.predict_action_chunk(obs, noise=noise)
        _sync(device)
        return time.perf_counter() - t0

    run.runner = runner
    return run


def action_error(policy, runner, draws: int = 8) -> dict[str, float]:
    """How far ``runner``'s batch-1 actions are from the eager policy's for the same observations and noise,
    over ``draws`` random draws, in normalized action units (each action dimension's demo range is [-1, 1])."""
    diffs = []
    with torch.inference_mode():
        for k in range(draws):
            obs, noise = _chunk_inputs(policy.config, 1, policy.device.type, seed=100 + k)
            a, b = (policy.normalizer.normalize("action", r.predict_action_chunk(obs, noise=noise)) for r in (runner, policy))
            diffs.append((a - b).abs().flatten())
    d = torch.cat(diffs)
    return {"max": d.max().item(), "mean": d.mean().item()}


def fast_backends(device: str) -> list[str]:
    """The inference backends this install can time: torch always; on CPU, onnx and openvino when their
    extras are installed."""
    if device != "cpu":
        return ["torch"]
    return ["torch"] + (["onnx"] if _have("onnx", "onnxruntime") else []) + (["openvino"] if _have("onnx", "openvino") else [])


def reduced_precision_modes(device: str) -> list[str]:
    """Reduced-precision samplers to time beside the fp32 ones (never the fast path: their actions differ)."""
    return ["openvino_int8"] if device == "cpu" and _have("onnx", "openvino", "nncf") else []


def _have(*mods) -> bool:
    import importlib.util

    return all(importlib.util.find_spec(m) is not None for m in mods)


# ------------------------------------------------------------------------------------------------ the bench


def run_bench(policies=DEFAULT_POLICIES, task: str = "adroit/pen", points: int = 512, train_batch: int = 128,
              rounds: int = 5, train_rounds: int = 5, device: str | None = None, threads: int | None = None,
              progress: bool = True) -> dict:
    from .model_stats import chunk_weight_bytes, count_flops, count_params

    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    if threads:
        torch.set_num_threads(threads)
    say = (lambda *a: print(*a, file=sys.stderr, flush=True)) if progress else (lambda *a: None)
    t_start = time.perf_counter()
    kept = keep_freed_memory()  # as `train` does, so the step is timed as training runs it
    out: dict = {"task": task, "points": points, "train_batch": train_batch, "device": device,
                 "device_name": torch.cuda.get_device_name() if device.startswith("cuda") else cpu_name(),
                 "threads": torch.get_num_threads(), "torch": torch.__version__,
                 "allocator": "glibc, freed memory kept (allocator.keep_freed_memory)" if kept else "default",
                 "policies": {}}
    built = {}
    for name in policies:
        say(f"building {name}")
        built[name] = _make(name, task, points, device)
    weight_bytes = {n: 4 * sum(p.numel() for p in pol.model.parameters()) for n, pol in built.items()}
    limit_samples: dict[str, list[float]] = {"matmul_gflops_fp32": [], "read_bandwidth_gbs": []}

    def measure_limits(when: str) -> None:
        # at the start, before training and at the end: a shared machine's speed drifts, and the floors use
        # the best of these, so a slow moment at the start cannot lower a ratio
        limit_samples["matmul_gflops_fp32"].append(matmul_gflops(device=device))
        limit_samples["read_bandwidth_gbs"].append(read_bandwidth_gbs(max(weight_bytes.values()), device=device))
        say(f"machine ({when}): {limit_samples['matmul_gflops_fp32'][-1]:.0f} GFLOP/s fp32 matmul, "
            f"{limit_samples['read_bandwidth_gbs'][-1]:.1f} GB/s read")

    measure_limits("start")

    fast = fast_backends(device)
    reduced = reduced_precision_modes(device)
    modes = ["eager", *fast, *reduced]
    for name, pol in built.items():
        entry = out["policies"][name] = {}
        entry["params"] = count_params(pol)
        fl = count_flops(pol, batch=1)
        entry.update(fl)
        # training FLOPs: per sample the encoder over To clouds and one denoiser call, forward ×3 for
        # forward + backward (taps over padding excluded); every counted op is linear in the batch
        entry["flops_per_train_step"] = 3 * train_batch * (fl["flops_encoder"] + fl["flops_computed_per_denoiser_call"])
        entry["weight_bytes"] = chunk_weight_bytes(pol.eval())

    # inference: interleaved rounds over policies × {eager, each backend, int8} × batch sizes (eager only at 8, 32)
    timers = {}
    for name, pol in built.items():
        pol.eval()
        for mode in modes:
            for b in (1, 8, 32):
                if mode != "eager" and b != 1:
                    continue
                say(f"preparing {mode} inference: {name}, batch {b}")
                timers[name, mode, b] = chunk_timer(pol, b, mode, device)
    samples = {k: [] for k in timers}
    paired_bw = {k: [] for k in timers if k[2] == 1}  # GB/s read just before each timed batch-1 chunk
    bw_buf = torch.ones(max(weight_bytes.values()) // 4, device=device)
    say("warming up inference")
    for k, run in timers.items():
        run(), run()
    for r in range(rounds):
        say(f"inference round {r + 1}/{rounds}")
        for k, run in timers.items():
            if k in paired_bw:
                paired_bw[k].append(read_bandwidth_gbs(0, repeats=2, device=device, buf=bw_buf))
            # one untimed call first: the previous timer's runtime may still have threads spinning
            # (onnxruntime, OpenVINO and OpenMP all spin after a call), which a deployed process never sees
            run()
            samples[k].append(run() * 1e3)
    del bw_buf
    for name in built:
        e = out["policies"][name]
        cm = e["chunk_ms"] = {"eager_p50": statistics.median(samples[name, "eager", 1]),
                              "eager_p95": _p95(samples[name, "eager", 1]),
                              "per_env_b8": statistics.median(samples[name, "eager", 8]) / 8,
                              "per_env_b32": statistics.median(samples[name, "eager", 32]) / 32}
        for mode in modes[1:]:
            cm[f"{mode}_p50"], cm[f"{mode}_p95"] = statistics.median(samples[name, mode, 1]), _p95(samples[name, mode, 1])
        best = min(fast, key=lambda m: cm[f"{m}_p50"])  # the fast path is the best of the fp32 backends
        cm["fast_backend"] = best
        cm["fast_p50"], cm["fast_p95"] = cm[f"{best}_p50"], cm[f"{best}_p95"]
        per_chunk = e["weight_bytes"]["per_chunk"]
        e["chunk_floor_ms"], e["chunk_fast_over_floor"] = _paired(
            samples[name, best, 1], [_floor_ms(per_chunk, bw) for bw in paired_bw[name, best, 1]])
        e["chunk_paired_read_gbs"] = paired_bw[name, best, 1]
        e["chunk_fast_samples_ms"] = samples[name, best, 1]
        e["chunk_fast_speedup"] = cm["eager_p50"] / cm["fast_p50"]
        for mode in reduced:
            precision = mode.partition("_")[2]
            err = action_error(built[name], timers[name, mode, 1].runner)
            e[f"{precision}_action_err_max"], e[f"{precision}_action_err_mean"] = err["max"], err["mean"]
            e[f"chunk_{precision}_speedup"] = cm["eager_p50"] / cm[f"{mode}_p50"]

    # training as `train` runs it: in a process that holds no inference runtimes (their sessions keep
    # copies of the weights and idle worker threads); one policy's optimizer state at a time (DP3 alone
    # needs ~3 GB)
    timers.clear()
    gc.collect()
    measure_limits("before training")
    for name, pol in built.items():
        say(f"training step: {name}")
        step = TrainStep(pol, train_batch, device)
        step(), step()  # warm-up: the first steps also grow the heap and the optimizer state
        parts, rates = [], []
        for _ in range(train_rounds):
            rates.append(matmul_gflops(repeats=2, device=device))
            parts.append(step())
        enc = statistics.median(step.encoder_seconds() for _ in range(train_rounds))
        mem = step.peak_memory_mb()
        e = out["policies"][name]
        e["train_step_samples_ms"] = [p["total"] * 1e3 for p in parts]
        e["train_step_ms"] = statistics.median(e["train_step_samples_ms"])
        e["train_step_floor_ms"], e["train_step_over_floor"] = _paired(
            e["train_step_samples_ms"], [_floor_ms(e["flops_per_train_step"], g) for g in rates])
        e["train_paired_gflops"] = rates
        e["train_step_parts_ms"] = {k: statistics.median(p[k] for p in parts) * 1e3
                                    for k in ("forward", "backward", "optimizer", "ema")}
        e["train_encoder_share"] = enc * 1e3 / (e["train_step_parts_ms"]["forward"] + e["train_step_parts_ms"]["backward"])
        e.update(mem)
        del step
        pol.zero_grad(set_to_none=True)
    measure_limits("end")
    # the best limits anywhere in the run: the three samples and every paired probe
    pols = out["policies"].values()
    gflops = max(limit_samples["matmul_gflops_fp32"] + [g for e in pols for g in e["train_paired_gflops"]])
    bandwidth = max(limit_samples["read_bandwidth_gbs"] + [b for e in pols for b in e["chunk_paired_read_gbs"]])
    out["limits"] = {"matmul_gflops_fp32": gflops, "read_bandwidth_gbs": bandwidth,
                     "bandwidth_buffer_mb": max(weight_bytes.values()) / 2**20, "samples": limit_samples}
    for e in out["policies"].values():
        wb = e["weight_bytes"]
        # against the best limits of the whole run: the strictest reading of the same medians
        e["train_step_over_best_floor"] = e["train_step_ms"] / _floor_ms(e["flops_per_train_step"], gflops)
        e["chunk_fast_over_best_floor"] = e["chunk_ms"]["fast_p50"] / _floor_ms(wb["per_chunk"], bandwidth)
        e["chunk_floor_all_weights_ms"] = _floor_ms(wb["per_chunk_all_weights"], bandwidth)
        e["chunk_flop_floor_ms"] = _floor_ms(e["flops_computed_per_chunk"], gflops)
    ref_name = "dp3" if "dp3" in built else next((n for n in built if n.startswith("dp3")), None)
    if ref_name is not None:
        out["reference"] = ref_name
        ref = out["policies"][ref_name]
        for name, e in out["policies"].items():
            e["vs_dp3"] = {"params": _ratio(e["params"]["denoiser"], ref["params"]["denoiser"]),
                           "macs": _ratio(e["macs_per_denoiser_call"], ref["macs_per_denoiser_call"]),
                           "train_step": _ratio(e["train_step_ms"], ref["train_step_ms"]),
                           "train_peak_mem": _ratio(e["train_peak_mem_mb"], ref["train_peak_mem_mb"]),
                           "chunk_eager": _ratio(e["chunk_ms"]["eager_p50"], ref["chunk_ms"]["eager_p50"]),
                           "chunk_fast": _ratio(e["chunk_ms"]["fast_p50"], ref["chunk_ms"]["fast_p50"])}
    out["seconds"] = time.perf_counter() - t_start
    return out


def _ratio(a: float, b: float) -> float | None:
    return a / b if b else None  # e.g. no measurable memory growth at a tiny size


def _p95(values) -> float:
    v = sorted(values)
    return v[min(len(v) - 1, int(round(0.95 * (len(v) - 1))))]


def _times(e: dict, key: str) -> str:
    paired, best = e[f"{key}_over_floor"], e.get(f"{key}_over_best_floor")
    return f"{paired:.2f}×" + (f" / {best:.2f}×" if best is not None else "")


def markdown_table(res: dict) -> str:
    lim = res["limits"]
    int8 = any("int8_action_err_max" in e for e in res["policies"].values())
    lines = [f"Device: {res['device_name']} ({res['device']}), {res['threads']} threads, torch {res['torch']}; "
             f"task {res['task']}, {res['points']} points; fp32 matmul {lim['matmul_gflops_fp32']:.0f} GFLOP/s, "
             f"read bandwidth {lim['read_bandwidth_gbs']:.1f} GB/s"
             + (" (the best measured in the run)." if "samples" in lim else ".")
             + " Floors and ratios in brackets: against a probe of the limit just before each timed step or chunk"
             " (median of the paired ratios); after the slash, against the run's best limits.",
             "",
             "| policy | denoiser params | GMACs / call | train step ms (floor; ×) | encoder share | train peak MB | "
             "chunk ms eager p50 | fast p50 / p95 (floor; ×) | fast backend | per env b8 / b32 |"
             + (" int8 p50 (max action error) |" if int8 else ""),
             "|---|---|---|---|---|---|---|---|---|---|" + ("---|" if int8 else "")]
    for name, e in res["policies"].items():
        c = e["chunk_ms"]
        row = (f"| `{name}` | {e['params']['denoiser'] / 1e6:.2f} M | {e['macs_per_denoiser_call'] / 1e9:.4f} | "
               f"{e['train_step_ms']:.0f} ({e['train_step_floor_ms']:.0f}; {_times(e, 'train_step')}) | "
               f"{e['train_encoder_share']:.0%} | {e['train_peak_mem_mb']:.0f} | {c['eager_p50']:.1f} | "
               f"{c['fast_p50']:.1f} / {c['fast_p95']:.1f} ({e['chunk_floor_ms']:.1f}; {_times(e, 'chunk_fast')}) | "
               f"{c['fast_backend']} | {c['per_env_b8']:.1f} / {c['per_env_b32']:.1f} |")
        if int8:
            row += (f" {c['openvino_int8_p50']:.1f} ({e['int8_action_err_max']:.3f}) |" if "int8_action_err_max" in e
                    else " – |")
        lines.append(row)
    return "\n".join(lines)


def plot(res: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt


    names = list(res["policies"])
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    metrics = [("params (M)", [res["policies"][n]["params"]["denoiser"] / 1e6 for n in names]),
               ("train step (ms, batch %d)" % res["train_batch"], [res["policies"][n]["train_step_ms"] for n in names]),
               ("action chunk (ms, batch 1)", [res["policies"][n]["chunk_ms"]["eager_p50"] for n in names])]
    for ax, (title, vals) in zip(axes, metrics):
        bars = ax.bar(range(len(names)), vals, color=[f"C{i}" for i in range(len(names))])
        if title.startswith("action"):
            ax.bar(range(len(names)), [res["policies"][n]["chunk_ms"]["fast_p50"] for n in names],
                   width=0.4, color="k", alpha=0.5, label="fast path (fp32)")
            if all("openvino_int8_p50" in res["policies"][n]["chunk_ms"] for n in names):
                ax.bar(range(len(names)), [res["policies"][n]["chunk_ms"]["openvino_int8_p50"] for n in names],
                       width=0.2, color="w", edgecolor="k", label="int8 weights")
            ax.scatter(range(len(names)), [res["policies"][n]["chunk_floor_ms"] for n in names], marker="_", s=400,
                       color="r", label="weight-streaming floor", zorder=3)
            ax.set_ylim(top=1.45 * max(vals))  # room for the legend above the bars and their labels
            ax.legend(fontsize=8, loc="upper right")
        ax.set_xticks(range(len(names)), names, rotation=20, fontsize=8)
        ax.set_title(title)
        ax.bar_label(bars, fmt="%.0f", fontsize=8)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(f"{res['device_name']} · {res['threads']} threads · torch {res['torch']}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _run(args: argparse.Namespace) -> int:
    res = run_bench(args.policies, args.task, args.points, args.batch, args.rounds, args.train_rounds,
                    args.device, args.threads)
    text = markdown_table(res)
    print(text)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    if args.markdown:
        Path(args.markdown).write_text(text + "\n")
    if args.plot:
        plot(res, args.plot)
    return 0


def add_cli(sub) -> None:
    p = sub.add_parser(
        "bench", help="parameters, FLOPs, training speed and memory, inference latency",
        description="Measure every preset side by side in one process (interleaved rounds, medians): parameters, "
        "MACs/FLOPs, training-step time and peak memory at batch 128, action-chunk latency (batch 1, eager and "
        "fast path; per env at batch 8 and 32; with the int8 extra also int8 weights and their action error "
        "against eager), and the machine's limits with each figure's floor.",
    )
    p.add_argument("--policies", nargs="+", default=list(DEFAULT_POLICIES), help="presets to compare")
    p.add_argument("--task", default="adroit/pen", help="task whose sizes to use (default adroit/pen, as the paper)")
    p.add_argument("--points", type=int, default=512, help="points per cloud (default 512)")
    p.add_argument("--batch", type=int, default=128, help="training batch (default 128)")
    p.add_argument("--rounds", type=int, default=5, help="interleaved inference rounds (default 5)")
    p.add_argument("--train-rounds", type=int, default=5, help="timed training steps per policy (default 5)")
    p.add_argument("--device", help="cpu or cuda (default: cuda if available)")
    p.add_argument("--threads", type=int, help="torch threads")
    p.add_argument("--json", help="write all figures to this JSON file")
    p.add_argument("--markdown", help="write the table to this Markdown file")
    p.add_argument("--plot", help="write a PNG chart")
    p.set_defaults(func=_run)
