"""What the training step's short-horizon shortcuts buy: the `mamba_policy` step with and without them.

Two exact shortcuts act at the UNet's 1–2-step levels (see README, "What made it faster"):

* ``conv_matrix``: convolutions, the down/upsampling convs and the 1×1 residual projections as one matmul
  over the flattened input (``nn.fast.conv.conv_matrix``) instead of oneDNN's convolution (a 'same' conv
  then runs over the taps that meet data, ``conv_taps``);
* ``scan_two_step``: the two-step closed form of the Mamba-1 scan (``nn.fast.scan._TwoStepScan``) instead
  of the general loop with its hand-written backward.

Each variant switches one fast path off (``use_fast_paths(policy, skip=...)``, any name of
``nn.fast.FAST_PATHS`` with ``--off``) and all variants take turns step by step, in alternating order, so a
drifting machine slows them alike. Reported: median step time per variant and the median of the paired
ratios to the default.

    python benchmarks/training_shortcuts.py [--rounds 12] [--off conv_matrix scan_two_step]
    # writes benchmarks/results/training_shortcuts_cpu.md
    python benchmarks/training_shortcuts.py --smoke --out /tmp/ts.md   # a tiny policy, 2 rounds: checks it runs
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

import torch

from mamba_policy.allocator import keep_freed_memory
from mamba_policy.bench_measure import TrainStep, _make
from mamba_policy.nn.fast import FAST_PATHS, use_fast_paths

OUT = Path(__file__).parent / "results" / "training_shortcuts_cpu.md"


LABELS = {"conv_matrix": "without short-conv matmuls", "scan_two_step": "without the two-step scan"}


def variants(off: list[str]) -> dict[str, tuple[str, ...]]:
    """Variant label → the fast paths it leaves off."""
    return {"default": (), **{LABELS.get(name, f"without {name}"): (name,) for name in off}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=12, help="timed steps per variant (default 12)")
    ap.add_argument("--off", nargs="+", default=list(LABELS), choices=sorted(FAST_PATHS),
                    help="fast paths to switch off, one variant each (default: %(default)s)")
    ap.add_argument("--out", type=Path, default=OUT, help="the markdown table (default: %(default)s)")
    ap.add_argument("--smoke", action="store_true",
                    help="a tiny policy at batch 4, 2 rounds, one thread; needs --out")
    args = ap.parse_args()
    if args.smoke and args.out == OUT:
        ap.error("--smoke needs --out (it must not overwrite the numbers the docs quote)")
    skips = variants(args.off)
    keep_freed_memory()  # as `train` does
    if args.smoke:
        from smoke import TINY, one_thread

        one_thread()
        args.rounds = 2
        policy, batch = _make("mamba_policy_small", "adroit/pen", 32, "cpu", TINY), 4
    else:
        policy, batch = _make("mamba_policy", "adroit/pen", 512, "cpu"), 128
    step = TrainStep(policy, batch, "cpu")
    names = list(skips)
    for name in names:  # warm-up, and each variant's first step grows the heap for it
        use_fast_paths(policy, skip=skips[name])
        step(), step()
    times = {n: [] for n in names}
    for r in range(args.rounds):
        for name in (names if r % 2 == 0 else names[::-1]):
            use_fast_paths(policy, skip=skips[name])
            times[name].append(step()["total"] * 1e3)
    use_fast_paths(policy)
    lines = [f"`{policy.config.name}` training step (batch {batch}, {policy.config.num_points} points, Adroit Pen "
             f"sizes), {torch.get_num_threads()} "
             f"threads, torch {torch.__version__}; {args.rounds} interleaved rounds.", "",
             "| variant | step ms (median) | ÷ default (median of paired ratios) |", "|---|---|---|"]
    for name in names:
        ratio = statistics.median(a / b for a, b in zip(times[name], times["default"]))
        lines.append(f"| {name} | {statistics.median(times[name]):.0f} | {ratio:.3f} |")
    text = "\n".join(lines)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
