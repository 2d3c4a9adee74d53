"""Process-wide runtime tuning for CPU inference and training."""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_done = False


def tune_allocator(threshold_bytes: int = 1 << 30) -> bool:
    """Keep freed large tensors in glibc's heap instead of unmapping them.

    By default glibc serves allocations above ~128 KB-32 MB with fresh mmap pages and returns
    them on free, so every batched forward pays page faults for its big activations (measured
    here: batch-64 inference 121 ms -> 72 ms). Returns True when the setting took effect.
    """
    global _done
    if _done or not sys.platform.startswith("linux"):
        return _done
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        ok = bool(libc.mallopt(_M_MMAP_THRESHOLD, ctypes.c_int(min(threshold_bytes, 2**31 - 1))))
        ok = bool(libc.mallopt(_M_TRIM_THRESHOLD, ctypes.c_int(min(threshold_bytes, 2**31 - 1)))) and ok
    except (OSError, AttributeError):
        return False
    _done = ok
    return ok
