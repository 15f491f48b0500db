"""Keeping freed large buffers in the process heap, so that the particle tracker's per-frame tensors (tens of
megabytes at 10^4 particles per PO) are not handed back to the OS and page-faulted in again every frame.

glibc serves allocations above its mmap threshold with fresh mappings and trims the heap top on free: every
new tensor of tens of megabytes then costs thousands of page faults, several times the cost of copying into
a reused buffer (tests/test_memory.py counts them; docs/benchmark.md times the tracker). `reuse_freed_memory`
raises the mmap threshold to glibc's maximum (32 MiB) and stops trimming, once per process. The cost: the
resident memory stays at its peak. Set the environment variable NEBP_MALLOC_TUNING=0 to leave the allocator
alone.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_MAX = 32 * 2**20  # glibc refuses larger values on 64-bit systems
TRIM_THRESHOLD = 2**31 - 1  # the largest int: never trim

_state: dict[str, bool] = {}


def reuse_freed_memory() -> bool:
    """Tune glibc's allocator as described in the module docstring; returns whether it is in effect.
    A no-op (False) off Linux, without glibc, or with NEBP_MALLOC_TUNING=0."""
    if "done" in _state:
        return _state["done"]
    done = False
    if sys.platform.startswith("linux") and os.environ.get("NEBP_MALLOC_TUNING", "1") != "0":
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            mallopt = libc.mallopt
        except (OSError, AttributeError):
            mallopt = None
        if mallopt is not None:
            mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
            done = bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_MAX)) and bool(
                mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    _state["done"] = done
    return done
