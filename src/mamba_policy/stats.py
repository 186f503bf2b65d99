"""The statistics the evaluation, the sweep report and the bench share: a leaf (numpy and math only), so any
module can use them without pulling in another job's imports."""

from __future__ import annotations

import math
from typing import Iterable, Optional

import numpy as np


def wilson_interval(successes: float, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate (sound at 0% and 100%, unlike the normal one)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (max(0.0, centre - half), min(1.0, centre + half))


def mean_std(values: Iterable[float]) -> tuple[float, float]:
    """Mean and population std (ddof 0) over seeds, as the paper reports SR_K (docs/reference.md §7.2)."""
    v = list(values)
    return float(np.mean(v)), float(np.std(v))


def p95(values: Iterable[float]) -> float:
    """The nearest-rank 95th percentile: one of the measured values, never an interpolation between two."""
    v = sorted(values)
    return v[min(len(v) - 1, int(round(0.95 * (len(v) - 1))))]


def ratio(a: float, b: float) -> Optional[float]:
    """``a / b``, or None where ``b`` is 0 (e.g. no measurable memory growth at a tiny size)."""
    return a / b if b else None
