"""Giving the memory of large requests back to the system (glibc's allocator; no-op elsewhere).

glibc keeps freed memory for reuse: a decoded 12 MP image or a detector's feature maps freed by
one request stay resident, and each worker thread's arena keeps its own peak. Two settings undo
that: a fixed mmap threshold (glibc otherwise raises it to 32 MiB after the first large free, so
later images come from arenas that never shrink) and a ``malloc_trim`` after each large request.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys
from functools import cache

#: Requests detecting on more pixels than this give their memory back when they end (ONNX
#: Runtime's arena and glibc's free lists); below it reuse wins (~20 % faster at 640x480).
LARGE_REQUEST_PIXELS = 1_000_000

#: Allocations of at least this many bytes get their own mapping, unmapped again on free.
MMAP_THRESHOLD_BYTES = 1024 * 1024
_M_MMAP_THRESHOLD = -3  # glibc's mallopt parameter numbers (malloc.h)


@cache
def _libc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
    except OSError:
        return None
    # musl and other C libraries have no mallopt/malloc_trim: nothing to tune there.
    return libc if hasattr(libc, "mallopt") and hasattr(libc, "malloc_trim") else None


def tune_allocator() -> bool:
    """Fix glibc's mmap threshold (call once at start); False where there is no glibc."""
    libc = _libc()
    return libc is not None and bool(libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES))


def release_free_memory() -> None:
    """Return the allocator's free memory to the system (a few ms after a large request)."""
    libc = _libc()
    if libc is not None:
        libc.malloc_trim(0)
