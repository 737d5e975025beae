"""Allocator settings for a process that allocates and frees the same large buffers every step.

A gradient step of the default bridge DBMM (batch 50 × 100 steps, hidden 100) allocates
``[steps, batch, hidden]`` buffers of ~2 MB each, frees them and allocates them again at the next
step. glibc's ``malloc`` serves blocks above its mmap threshold (128 KiB at start) with a fresh
``mmap`` and returns them to the system on ``free``, so every step touches new pages and pays
a page fault per 4 KiB page: about a third of the step on the machines this project is measured
on (BENCHMARKS.md, "Profile findings"). :func:`keep_freed_memory` raises the mmap threshold and the
trim threshold with ``mallopt``, so freed blocks stay in the heap and the next step reuses
them. The numbers computed do not change (only where the buffers live); the price is that the
process keeps the memory of its largest step until it ends.

Every ``dbmm-*`` command calls it at start (:func:`dbmm_rl.common.app.hydra_app`); a Python
program that trains in a loop can call it once. It does nothing outside Linux with glibc, and
nothing when the environment already sets glibc's malloc tunables (``MALLOC_*`` variables or
``GLIBC_TUNABLES``): the user's own settings win.

>>> keep_freed_memory() in (True, False)
True
"""
from __future__ import annotations

import ctypes
import os
import sys

__all__ = ["keep_freed_memory"]

# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_THRESHOLD = -3

_MIB = 1 << 20


def _user_tunables() -> list[str]:
    return sorted(k for k in os.environ if k.startswith("MALLOC_") or k == "GLIBC_TUNABLES")


def keep_freed_memory(mmap_threshold: int = 256 * _MIB, trim_threshold: int = 1024 * _MIB,
                      top_pad: int = 64 * _MIB) -> bool:
    """Let glibc's ``malloc`` keep freed memory for reuse instead of unmapping it (module docstring).

    Args:
        mmap_threshold: blocks at least this large are still mapped on their own (bytes).
        trim_threshold: free memory at the top of the heap beyond this is returned to the system.
        top_pad: extra bytes requested whenever the heap grows.

    Returns:
        True if all three settings were applied; False where they do not apply (not Linux, a C
        library without ``mallopt``, or ``MALLOC_*`` / ``GLIBC_TUNABLES`` set in the environment).
    """
    for name, value in (("mmap_threshold", mmap_threshold), ("trim_threshold", trim_threshold),
                        ("top_pad", top_pad)):
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
            raise ValueError(f"{name}: expected a non-negative number of bytes, got {value!r}")
    if not sys.platform.startswith("linux") or _user_tunables():
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    limit = 2**31 - 1
    settings = ((_M_MMAP_THRESHOLD, min(mmap_threshold, limit)), (_M_TRIM_THRESHOLD, min(trim_threshold, limit)),
                (_M_TOP_PAD, min(top_pad, limit)))
    return all(mallopt(param, value) == 1 for param, value in settings)
