"""Matching streams recorded at their own times to one control timeline."""

from __future__ import annotations

import numpy as np

from .errors import UnalignedTimestampsError


def control_ticks(frame_times: np.ndarray, rate: float | None) -> np.ndarray:
    """The control timeline: the depth frames' own times, or a regular `rate` Hz grid over them."""
    t = np.asarray(frame_times, dtype=np.float64)
    if rate is None:
        return t
    if rate <= 0:
        raise ValueError(f"the control rate must be positive, got {rate}")
    return t[0] + np.arange(int(np.floor((t[-1] - t[0]) * rate + 1e-9)) + 1) / rate


def nearest(times: np.ndarray, ticks: np.ndarray, tolerance: float, what: str) -> np.ndarray:
    """Index of the sample of `times` (sorted) nearest to each tick; none within `tolerance` s is an error."""
    times = np.asarray(times, dtype=np.float64)
    if len(times) == 0:
        raise UnalignedTimestampsError(f"{what}: no samples to align")
    if np.any(np.diff(times) < 0):
        raise UnalignedTimestampsError(f"{what}: timestamps go backwards")
    right = np.clip(np.searchsorted(times, ticks), 0, len(times) - 1)
    left = np.clip(right - 1, 0, len(times) - 1)
    pick = np.where(np.abs(times[left] - ticks) <= np.abs(times[right] - ticks), left, right)
    gap = np.abs(times[pick] - ticks)
    if np.any(gap > tolerance):
        k = int(np.argmax(gap))
        raise UnalignedTimestampsError(
            f"{what}: no sample within {tolerance * 1e3:.0f} ms of control tick {k} (t = {ticks[k]:.3f} s; "
            f"nearest {gap[k] * 1e3:.0f} ms away)")
    return pick
