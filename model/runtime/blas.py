"""Thread count of numpy's BLAS for the geometric stages (process-wide).

Why: numpy's OpenBLAS starts a thread per core for every matrix product, and the
products here are small (1024 x 32 feature similarities, 3 x 3 Kabsch problems). Alone
they are faster with two threads, but in the service they run beside onnxruntime's
threads and the other requests' worker threads, where extra BLAS threads contend; the
service uses one (``EQUIGSPR_BLAS_THREADS``; the A/B is in ``docs/decisions.md``).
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
