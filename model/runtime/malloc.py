"""glibc malloc tuning for the geometric stages (process-wide).

Why: every request allocates arrays of 1 - 30 MB (a scan in float64, its voxel keys,
sort orders). glibc serves each with a fresh ``mmap`` and returns it with ``munmap``
(or trims the heap top) when freed, so the next request page-faults all of it again:
the kernel zeroes every 4 KiB page on first touch. Keeping freed memory in the heap
removes that, at the cost of a resident size that stays near its peak (each worker
thread's arena keeps its own freed memory). Measurements: ``docs/decisions.md``.

Settings (``mallopt``): ``M_MMAP_THRESHOLD`` 32 MiB (the ceiling of glibc's own dynamic
threshold on 64-bit; arrays below it come from the heap, larger ones are still mapped
and unmapped) and ``M_TRIM_THRESHOLD`` 1 GiB (free memory at a heap's top is kept up to
that). The same as ``MALLOC_MMAP_THRESHOLD_=33554432 MALLOC_TRIM_THRESHOLD_=1073741824``
in the environment, applied from inside the process, so ``equigspr serve`` needs no
wrapper. A no-op where libc is not glibc.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging

__all__ = ["keep_freed_memory", "MMAP_THRESHOLD", "TRIM_THRESHOLD"]

log = logging.getLogger("equigspr.allocator")

# mallopt parameter numbers from glibc's malloc.h
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 * 1024 * 1024
TRIM_THRESHOLD = 1024 * 1024 * 1024


def keep_freed_memory(mmap_threshold: int = MMAP_THRESHOLD, trim_threshold: int = TRIM_THRESHOLD) -> bool:
    """Apply the mallopt settings above; True when glibc accepted both.

    Raises:
        ValueError: a value outside a C int's range (mallopt would wrap it).
    """
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl, macOS, Windows: nothing to tune
        log.info("no glibc mallopt here; malloc left at its defaults")
        return False
    for value in (mmap_threshold, trim_threshold):
        if not 0 <= int(value) < 2**31:
            raise ValueError(f"mallopt value {value} is outside 0 .. 2**31 - 1")
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    ok = bool(mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold))) and bool(mallopt(_M_TRIM_THRESHOLD, int(trim_threshold)))
    if not ok:
        log.warning("glibc refused the mallopt settings; malloc left (partly) at its defaults")
    return ok
