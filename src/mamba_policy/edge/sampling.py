"""The sampling loop of an exported policy in numpy: every family's sampler as the coefficients it exported.

``policies.sampler.LinearForm`` writes each step of a sampler as x̂0 = clip(p·x + q·out), x_next = r·x + s·x̂0
+ u·out + w·z_i; :func:`run` applies it around a denoiser call, with the same inpainting as
``Sampler.run``. LCM's re-noising draws z_i are standard normal draws seeded by a hash of the starting
noise, as in the eager policy, but from numpy's generator (PCG64), not torch's: a chunk is still a function
of (observations, noise), its values differ from the eager policy's in the re-noised steps. Pass
``renoise`` to use given draws (the export does, with the eager policy's, to measure the graphs alone).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

Denoise = Callable[[np.ndarray, int], np.ndarray]  # (sample, step index) -> the denoiser's output


def apply_step(step: Mapping[str, Any], out: np.ndarray, x: np.ndarray, z: np.ndarray | None = None) -> np.ndarray:
    """One step of the linear form (``step``: a StepForm as a dict) from the denoiser's output at x."""
    x0 = step["p"] * x + step["q"] * out
    if step["clip"] is not None:
        x0 = np.clip(x0, -step["clip"], step["clip"])
    nxt = step["r"] * x + step["s"] * x0 + step["u"] * out
    if step["w"]:
        if z is None:
            raise ValueError("this sampler re-noises between steps: a draw z_i is needed")
        nxt = nxt + step["w"] * z
    return nxt.astype(np.float32, copy=False)


def renoise_draws(noise: np.ndarray, steps: int) -> np.ndarray:
    """(steps−1, B, T, Da) standard normal draws, each sample's seeded by the blake2b hash of its noise row
    (the eager policy's seed, numpy's generator)."""
    draws = []
    for row in np.ascontiguousarray(noise, np.float32):
        seed = int.from_bytes(hashlib.blake2b(row.tobytes(), digest_size=8).digest(), "little") >> 1
        draws.append(np.random.default_rng(seed).standard_normal((steps - 1, *row.shape), dtype=np.float32))
    return np.stack(draws, 1)


def run(form: Mapping[str, Any], denoise: Denoise, noise: np.ndarray, known: np.ndarray | None = None,
        mask: np.ndarray | None = None, renoise: Sequence[np.ndarray] | None = None) -> np.ndarray:
    """Noise (B, T, Da) → normalised trajectory in len(form["steps"]) denoiser calls; ``known``/``mask``
    inpaint as ``Sampler.run`` does (the sample replaced before every call, and at the end)."""
    steps = form["steps"]
    if form.get("renoise") and renoise is None:
        renoise = renoise_draws(noise, len(steps))
    m = None if mask is None else np.asarray(mask, bool)[..., None]
    x = np.asarray(noise, np.float32)
    for i, step in enumerate(steps):
        if m is not None:
            x = np.where(m, step["known_a"] * known + step["known_b"] * noise, x).astype(np.float32)
        z = renoise[i] if step["w"] else None
        x = apply_step(step, denoise(x, i), x, z)
    if form.get("final_clip") is not None:
        x = np.clip(x, -form["final_clip"], form["final_clip"])
    if m is not None:
        x = np.where(m, known, x).astype(np.float32)
    return x
