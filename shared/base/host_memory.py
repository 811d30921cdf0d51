"""Freed host memory kept for reuse instead of handed back to the kernel after every tensor.

The policy, the field and the readout allocate and free tensors of 8 to 70 MB on every step
(512 candidates x 42 support poses x 3 views x the field's width). glibc's allocator serves a
block above its mmap threshold (128 KiB at start) with fresh pages from the kernel and unmaps
them on free, so every step faults in every page of every large temporary again (the policy
step's profile before this: `aten::fill_` on new zero tensors 18 % of a step, a third of the
process's time in the kernel). Raising the mmap threshold to glibc's maximum (32 MiB on 64-bit)
and the trim threshold to 1 GiB keeps such blocks in the heap for the next step. Results do not
change (the same kernels on the same numbers); `make bench` times a policy step with and
without it side by side (`tests/bench/bench_policy.py`).

Blocks above 32 MiB are still mapped and unmapped per use: glibc rejects a larger threshold.
Only glibc is told anything: on other C libraries (macOS, musl) this does nothing.
"""

from __future__ import annotations

import ctypes
import os

M_TRIM_THRESHOLD = -1  # glibc's mallopt parameter numbers (malloc.h)
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 * 1024 * 1024  # glibc's largest accepted value on 64-bit (HEAP_MAX_SIZE / 2)
TRIM_THRESHOLD = 1 << 30
ENV_OFF = "FEDGRASP_MALLOC_DEFAULT"  # set to 1: leave glibc's allocator settings alone


def keep_freed_memory() -> bool:
    """Tell glibc to keep freed blocks up to 32 MiB (and 1 GiB of free heap) for reuse.

    True when the settings took effect; False on a C library without `mallopt` or when
    $FEDGRASP_MALLOC_DEFAULT=1 asks for the allocator's defaults."""
    if os.environ.get(ENV_OFF) == "1":
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt  # the process's own C library (no ldconfig lookup)
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
