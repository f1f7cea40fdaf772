"""Thread count of numpy's BLAS for the geometric stages (process-wide).

Why: numpy's OpenBLAS starts a thread per core for every matrix product, and the
products here are small (1024 x 32 feature similarities, 3 x 3 Kabsch problems). On
their own they are faster with two threads (``benchmarks/blas_threads.py``: 0.6 vs
1.0 ms, also next to busy Python loops). In the service, however, they run beside
onnxruntime's threads and the other requests' worker threads, and there the extra
BLAS threads contend. A/B of the whole service (``EQUIGSPR_BLAS_THREADS=0`` vs ``1``
with ``benchmarks/service_bench.py --profile outdoor``, ``docs/service-benchmark.md``):
one thread gives p50 90 vs 113 ms at concurrency 1 and 14.7 vs 10.6 pairs/s at
concurrency 32.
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
