"""glibc settings: a step's freed activations are reused without page faults; the honest-RSS mode hands them back."""

from __future__ import annotations

import resource

import pytest
import torch

from mamba_policy import allocator

pytestmark = pytest.mark.skipif(allocator._libc() is None, reason="needs glibc")

BLOCK_MB, BLOCKS = 4, 8
PAGES = BLOCKS * BLOCK_MB * 2**20 // 4096  # pages one "step" touches


def _faults_per_step(steps: int = 3) -> float:
    """Minor page faults of a step that allocates, fills and frees a few activation-sized tensors."""
    def step():
        held = [torch.ones(BLOCK_MB * 2**18) for _ in range(BLOCKS)]
        del held

    step(), step()  # warm-up: the heap grows once
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(steps):
        step()
    return (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / steps


def test_kept_memory_is_reused_and_honest_mode_returns_it():
    with allocator.honest_rss() as ok:
        assert ok
        assert _faults_per_step() > PAGES // 2  # handed back every time, so faulted in again
    assert _faults_per_step() < PAGES // 10  # leaving the honest mode restores the training settings
    assert allocator.keep_freed_memory()
    assert _faults_per_step() < PAGES // 10
