"""Thread count of numpy's BLAS for the geometric stages (process-wide).

Why: numpy's OpenBLAS starts a thread per core for every matrix product, and the
products here are small (1024 x 32 feature similarities, 3 x 3 Kabsch problems). In the
service they run next to onnxruntime's threads and other requests, and there the extra
BLAS threads only contend. On the 2-core development machine, with another job on one
core, one 1024 x 32 x 1024 product took 16 ms with OpenBLAS's default threads and 1.1 ms
with one thread. On the idle machine the two settings are within noise of each other
(``benchmarks/geometry_speed.py --blas-threads 0`` against ``1``, ``docs/benchmarks.md``).
Concurrency comes from running requests in parallel worker threads instead.
"""

from __future__ import annotations

from threadpoolctl import threadpool_info, threadpool_limits

__all__ = ["limit_blas_threads", "blas_threads"]

_limits: list[threadpool_limits] = []  # keep the limiter alive for the process's life


def limit_blas_threads(n: int | None = 1) -> None:
    """Use at most ``n`` BLAS threads from now on (``None`` or 0: leave the library's default)."""
    if not n:
        return
    _limits.append(threadpool_limits(limits=int(n), user_api="blas"))


def blas_threads() -> int | None:
    """The current BLAS thread count (the smallest over loaded BLAS libraries), if any is loaded."""
    counts = [p["num_threads"] for p in threadpool_info() if p.get("user_api") == "blas"]
    return min(counts) if counts else None
