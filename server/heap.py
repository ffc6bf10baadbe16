"""Giving the memory of large requests back to the system (glibc's allocator; no-op elsewhere).

glibc keeps freed memory for reuse: a decoded 12 MP image or a detector's feature maps freed by
one request stay resident, and each worker thread's arena keeps its own peak. A ``malloc_trim``
after each large request gives back what every arena holds free.

glibc's mmap threshold stays its own (dynamic): fixed at 1 MiB, every larger buffer of every
request was a fresh mapping faulted in anew, 800-3,200 page faults per 640x480 identify and up
to 7 % of its latency, while the trims alone bring a 12 MP burst back under its bound
(docs/benchmarks.md, "The identify regression (#33)").
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys
from functools import cache

#: Requests detecting on more pixels than this give their memory back when they end (ONNX
#: Runtime's arena and glibc's free lists); below it reuse wins (~20 % faster at 640x480).
LARGE_REQUEST_PIXELS = 1_000_000


@cache
def _libc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
    except OSError:
        return None
    # musl and other C libraries have no malloc_trim: nothing to give back there.
    return libc if hasattr(libc, "malloc_trim") else None


def release_free_memory() -> None:
    """Return the allocator's free memory to the system (a few ms after a large request)."""
    libc = _libc()
    if libc is not None:
        libc.malloc_trim(0)
