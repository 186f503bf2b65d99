"""glibc malloc settings for CPU training and for honest memory measurement.

A training step allocates and frees hundreds of MB of activations. With glibc's defaults the top of the
heap is handed back to the OS as soon as 128 KiB are free (and after any ``mallopt`` of the mmap threshold
the trim threshold no longer adapts), so every step faults the same memory in again: about 100,000 page
faults per ``mamba_policy`` step on our 2-core CPU, and 683 against 642 ms per step with these settings
(`python benchmarks/allocator.py`).
PyTorch's CPU tuning guide recommends jemalloc or tcmalloc for the same reason; these two settings get most
of it with the allocator every Linux has. Nothing here changes what is computed. Elsewhere than glibc the
functions do nothing and say so.
"""

from __future__ import annotations

import contextlib
import ctypes
from typing import Iterator

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
MMAP_THRESHOLD_MAX = 32 * 1024 * 1024  # glibc's upper limit for the threshold on 64-bit
KEEP_FREE = 1 << 30  # free memory kept in the heap before it is handed back


def _libc():  # noqa: ANN202 - ctypes.CDLL | None
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt  # noqa: B018 - absent outside glibc
        return libc
    except (OSError, AttributeError):
        return None


def keep_freed_memory() -> bool:
    """Serve blocks up to 32 MB from the heap and keep freed memory there for reuse; True if applied."""
    libc = _libc()
    if libc is None:
        return False
    return bool(libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_MAX)) and bool(libc.mallopt(M_TRIM_THRESHOLD, KEEP_FREE))


@contextlib.contextmanager
def honest_rss() -> Iterator[bool]:
    """While active, every block of 128 KiB or more is mmapped and the heap's free memory is handed back
    first, so the peak resident set measures the block's own allocations (otherwise a second policy's step
    reuses the first one's freed memory and shows no growth). Yields whether it could; afterwards the
    training settings of :func:`keep_freed_memory` are back."""
    libc = _libc()
    if libc is not None:
        libc.mallopt(M_MMAP_THRESHOLD, 128 * 1024)
        libc.mallopt(M_TRIM_THRESHOLD, 128 * 1024)
        libc.malloc_trim(0)
    try:
        yield libc is not None
    finally:
        if libc is not None:
            keep_freed_memory()
