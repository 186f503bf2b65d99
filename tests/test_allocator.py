"""glibc settings of allocator.py: which malloc parameters training and the honest-RSS mode set.

Their effect (page faults per training step, resident memory) is measured with the bench; it is not asserted
here: on our VM (which runs the kernel's DAMON memory monitor) the fault and resident-memory counts of a
freed-and-reused block of a few MB were not repeatable from run to run (about half the runs re-faulted it).
"""

from __future__ import annotations

import pytest

from mamba_policy import allocator


class RecordingLibc:
    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def mallopt(self, param: int, value: int) -> int:
        self.calls.append(("mallopt", param, value))
        return 1

    def malloc_trim(self, pad: int) -> int:
        self.calls.append(("malloc_trim", pad))
        return 1


KEEP = [("mallopt", allocator.M_MMAP_THRESHOLD, 32 * 2**20), ("mallopt", allocator.M_TRIM_THRESHOLD, 2**30)]


def test_training_keeps_freed_memory_and_honest_mode_hands_it_back_then_restores(monkeypatch):
    libc = RecordingLibc()
    monkeypatch.setattr(allocator, "_libc", lambda: libc)
    assert allocator.keep_freed_memory()
    assert libc.calls == KEEP
    libc.calls.clear()
    with pytest.raises(RuntimeError):
        with allocator.honest_rss() as ok:
            assert ok
            assert libc.calls == [("mallopt", allocator.M_MMAP_THRESHOLD, 128 * 1024),
                                  ("mallopt", allocator.M_TRIM_THRESHOLD, 128 * 1024), ("malloc_trim", 0)]
            libc.calls.clear()
            raise RuntimeError("a failing measurement still restores the training settings")
    assert libc.calls == KEEP


def test_without_glibc_nothing_is_set(monkeypatch):
    monkeypatch.setattr(allocator, "_libc", lambda: None)
    assert allocator.keep_freed_memory() is False
    with allocator.honest_rss() as ok:
        assert ok is False


@pytest.mark.skipif(allocator._libc() is None, reason="needs glibc")
def test_glibc_accepts_the_settings():
    assert allocator.keep_freed_memory()  # mallopt returns 0 for a value outside its range
