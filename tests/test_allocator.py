"""glibc settings: in training freed activations stay in the heap for reuse; the honest-RSS mode hands them back."""

from __future__ import annotations

import pytest
import torch

from mamba_policy import allocator
from mamba_policy.bench import _rss_mb

pytestmark = pytest.mark.skipif(allocator._libc() is None, reason="needs glibc")

MB = 16


def _returned_on_free() -> float:
    """MB of resident memory handed back to the OS when a freshly written 16 MB tensor is freed."""
    t = torch.ones(MB * 2**18)
    held = _rss_mb("VmRSS:")
    del t
    return held - _rss_mb("VmRSS:")


def test_kept_memory_stays_resident_and_honest_mode_returns_it():
    with allocator.honest_rss() as ok:
        assert ok
        assert _returned_on_free() > 0.75 * MB  # handed back at once: the next step's peak is its own
    assert _returned_on_free() < 0.25 * MB  # leaving the honest mode restores the training settings
    assert allocator.keep_freed_memory()
    assert _returned_on_free() < 0.25 * MB  # kept for the next step: no page faults to get it back
