"""glibc malloc tuning for the geometric stages (process-wide).

Why: every request allocates arrays of 1 - 30 MB (a 120k-point scan in float64, its
voxel keys, sort orders). glibc serves each of these with a fresh ``mmap`` and returns
it with ``munmap`` (or trims the heap top) when freed, so the next request page-faults
all of it again: the kernel zeroes every 4 KiB page on first touch. Keeping freed
memory in the heap removes that: preprocessing a 124k-point KITTI scan takes 7 instead
of 14 ms in a fresh process (``benchmarks/preprocess_speed.py --only kitti --malloc
default`` vs ``tuned``; glibc's own dynamic threshold later catches up on a single
thread, but not across the service's worker threads, see the A/B below). The cost
is that the process keeps its peak heap mapped (RSS stays near its high-water mark
instead of shrinking between requests).

Settings (``mallopt``): ``M_MMAP_THRESHOLD`` 32 MiB (the ceiling of glibc's own dynamic
threshold on 64-bit, ``DEFAULT_MMAP_THRESHOLD_MAX``; arrays below it come from the heap,
larger ones are still mapped and unmapped) and ``M_TRIM_THRESHOLD`` 1 GiB (free memory
at a heap's top is kept up to that). The same as ``MALLOC_MMAP_THRESHOLD_=33554432
MALLOC_TRIM_THRESHOLD_=1073741824`` in the environment, but applied from inside the
process, so ``equigspr serve`` needs no wrapper. A no-op where libc is not glibc.

Each worker thread's malloc arena keeps its own freed memory, so the resident size is
the sum of the arenas' peaks. Service A/B (``EQUIGSPR_MALLOC_KEEP_FREED=true`` / ``false``,
``benchmarks/service_bench.py --profile outdoor``, ``docs/service-benchmark.md``): at
concurrency 1, p50 61-62 vs 65-74 ms (preprocess 9.6-10.1 vs 13.8-15.4 ms, decode 4.2
vs 6-10 ms); at concurrency 32, peak RSS 813 vs 668 MiB.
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
    """Apply the mallopt settings above; True when glibc accepted both."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl, macOS, Windows: nothing to tune
        log.info("no glibc mallopt here; malloc left at its defaults")
        return False
    for value in (mmap_threshold, trim_threshold):
        if not 0 <= int(value) < 2**31:  # mallopt takes a C int: larger values would wrap
            raise ValueError(f"mallopt value {value} is outside 0 .. 2**31 - 1")
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    ok = bool(mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold))) and bool(mallopt(_M_TRIM_THRESHOLD, int(trim_threshold)))
    if not ok:
        log.warning("glibc refused the mallopt settings; malloc left (partly) at its defaults")
    return ok
