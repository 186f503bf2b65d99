"""Forward and forward+backward time of each sequence mixer at the UNet's widths and horizons.

    python benchmarks/mixers.py                       # d ∈ {128,256,512}, L ∈ {1,4,16,32}, batch 128
    python benchmarks/mixers.py --d 512 --L 16 --rounds 5
    python benchmarks/mixers.py --smoke --json /tmp/m.json   # d 32, L 1 and 4, batch 2: checks it runs

Every configuration is timed once per round, rounds interleaved, and the median is reported, so slow
phases of a noisy machine hit all mixers alike. ``mamba1_naive`` is Mamba-1 with the textbook ``x[:, t]``
indexing scan (what transformers' and mamba_ssm's reference loops do), as a reference point. Mixers run
with their fast paths (``nn.fast.use_fast_paths``) unless ``--plain``.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import torch

from mamba_policy.nn.fast import use_fast_paths
from mamba_policy.nn.mixers import BiMamba, Hydra, Mamba, Mamba2, naive_selective_scan


def make(kind: str, d: int, fast: bool = True) -> torch.nn.Module:
    if kind == "mamba1_naive":
        m = use_fast_paths(Mamba(d), fast)
        m.scan = naive_selective_scan  # on the instance: wins over the fast scan too
        return m
    return use_fast_paths({"mamba1": Mamba, "mamba2": Mamba2, "bimamba": BiMamba, "hydra": Hydra}[kind](d), fast)


def time_once(m: torch.nn.Module, u: torch.Tensor, backward: bool) -> float:
    if backward:
        m.train()
        x = u.clone().requires_grad_()
        t0 = time.perf_counter()
        m(x).sum().backward()
        dt = time.perf_counter() - t0
        m.zero_grad(set_to_none=True)
    else:
        m.eval()
        with torch.inference_mode():
            t0 = time.perf_counter()
            m(u)
            dt = time.perf_counter() - t0
    return dt * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--d", type=int, nargs="+", default=[128, 256, 512])
    ap.add_argument("--L", type=int, nargs="+", default=[1, 4, 16, 32])
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--mixers", nargs="+", default=["mamba1", "mamba1_naive", "mamba2", "bimamba", "hydra"])
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", help="also write the results to this file")
    ap.add_argument("--plain", action="store_true", help="time the plain modules, without nn.fast's paths")
    ap.add_argument("--smoke", action="store_true",
                    help="d 32 (the narrowest Hydra and Mamba-2 take), L 1 and 4, batch 2, one round, one thread")
    args = ap.parse_args()
    if args.smoke:
        args.d, args.L, args.batch, args.rounds, args.threads = [32], [1, 4], 2, 1, 1
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    configs = [(k, d, L) for d in args.d for L in args.L for k in args.mixers]
    modules = {(k, d): make(k, d, not args.plain) for k, d, _ in configs}
    inputs = {(d, L): torch.randn(args.batch, L, d) for _, d, L in configs}
    times: dict[tuple, dict[str, list[float]]] = {c: {"fwd": [], "fwd_bwd": []} for c in configs}
    for k, d, L in configs:  # warm-up
        time_once(modules[k, d], inputs[d, L], False)
        time_once(modules[k, d], inputs[d, L], True)
    for _ in range(args.rounds):
        for c in configs:
            k, d, L = c
            times[c]["fwd"].append(time_once(modules[k, d], inputs[d, L], False))
            times[c]["fwd_bwd"].append(time_once(modules[k, d], inputs[d, L], True))

    med = {c: {m: statistics.median(v) for m, v in t.items()} for c, t in times.items()}
    print(f"# Mixer times, batch {args.batch}, median of {args.rounds} interleaved rounds, "
          f"{torch.get_num_threads()} threads, torch {torch.__version__}, {platform.processor() or platform.machine()}"
          + (", plain modules" if args.plain else ""))
    print()
    print("| d | L | " + " | ".join(f"{k} fwd / fwd+bwd ms" for k in args.mixers) + " |")
    print("|---|---|" + "---|" * len(args.mixers))
    for d in args.d:
        for L in args.L:
            cells = [f"{med[k, d, L]['fwd']:.1f} / {med[k, d, L]['fwd_bwd']:.1f}" for k in args.mixers]
            print(f"| {d} | {L} | " + " | ".join(cells) + " |")
    if "mamba1" in args.mixers and "mamba1_naive" in args.mixers:
        print()
        print("Mamba-1 fwd+bwd speed-up over the naive indexing scan:")
        for d in args.d:
            ratios = [f"L={L}: {med['mamba1_naive', d, L]['fwd_bwd'] / med['mamba1', d, L]['fwd_bwd']:.2f}x"
                      for L in args.L]
            print(f"  d={d}: " + ", ".join(ratios))
    if args.json:
        rows = [{"mixer": k, "d": d, "L": L, **med[k, d, L]} for k, d, L in configs]
        with open(args.json, "w") as f:
            json.dump({"batch": args.batch, "rounds": args.rounds, "threads": torch.get_num_threads(),
                       "torch": torch.__version__, "results": rows}, f, indent=2)


if __name__ == "__main__":
    main()
