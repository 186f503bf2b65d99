"""What the training step's short-horizon shortcuts buy: the `mamba_policy` step with and without them.

Two exact shortcuts act at the UNet's 1–2-step levels (see README, "What made it faster"):

* ``short_conv``: convolutions, the down/upsampling convs and the 1×1 residual projections as one matmul
  over the flattened input (``nn.blocks.conv_matrix``) instead of oneDNN's convolution;
* the two-step closed form of the Mamba-1 scan (``nn.mixers._TwoStepScan``) instead of the general loop.

Each variant switches one of them off in this process (the general code paths stay in the library, so
switching is a matter of which function runs) and all variants take turns step by step, in alternating
order, so a drifting machine slows them alike. Reported: median step time per variant and the median of
the paired ratios to the default.

    python benchmarks/training_shortcuts.py [--rounds 12]   # writes benchmarks/results/training_shortcuts_cpu.md
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
from pathlib import Path

import torch

from mamba_policy.allocator import keep_freed_memory
from mamba_policy.bench import TrainStep, _make
from mamba_policy.nn import blocks, mixers

OUT = Path(__file__).parent / "results" / "training_shortcuts_cpu.md"


@contextlib.contextmanager
def without_short_convs():
    """Only the length-1 centre-tap matmul of a 'same' conv stays (the shortcut the code had before)."""
    full = blocks.short_conv

    def centre_tap_only(conv, x):
        if type(conv) is blocks.SameConv1d and conv.kernel_size[0] > 1 and x.shape[-1] == 1:
            return full(conv, x)
        return None

    blocks.short_conv = centre_tap_only
    try:
        yield
    finally:
        blocks.short_conv = full


@contextlib.contextmanager
def without_two_step_scan():
    two = mixers._TwoStepScan
    mixers._TwoStepScan = mixers._ZeroStateScan  # same signature: the loop with its hand-written backward
    try:
        yield
    finally:
        mixers._TwoStepScan = two


VARIANTS = {"default": contextlib.nullcontext, "without short-conv matmuls": without_short_convs,
            "without the two-step scan": without_two_step_scan}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=12, help="timed steps per variant (default 12)")
    args = ap.parse_args()
    keep_freed_memory()  # as `train` does
    policy = _make("mamba_policy", "adroit/pen", 512, "cpu")
    step = TrainStep(policy, 128, "cpu")
    names = list(VARIANTS)
    for name in names:  # warm-up, and each variant's first step grows the heap for it
        with VARIANTS[name]():
            step(), step()
    times = {n: [] for n in names}
    for r in range(args.rounds):
        for name in (names if r % 2 == 0 else names[::-1]):
            with VARIANTS[name]():
                times[name].append(step()["total"] * 1e3)
    lines = [f"`mamba_policy` training step (batch 128, 512 points, Adroit Pen sizes), {torch.get_num_threads()} "
             f"threads, torch {torch.__version__}; {args.rounds} interleaved rounds.", "",
             "| variant | step ms (median) | ÷ default (median of paired ratios) |", "|---|---|---|"]
    for name in names:
        ratio = statistics.median(a / b for a, b in zip(times[name], times["default"]))
        lines.append(f"| {name} | {statistics.median(times[name]):.0f} | {ratio:.3f} |")
    text = "\n".join(lines)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
