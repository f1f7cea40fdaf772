"""Threads for the independent halves of one pair's work.

The target's KD-tree can be built while the correspondence solver runs, the two clouds'
FPFH descriptors computed at once, the two directions of a large mutual match taken
together: numpy, scipy and BLAS release the GIL there, so on an idle machine they
overlap, and under load they only move work next to the single-threaded solver.

``geometry_pool()`` is the process-wide pool of the in-process drivers (2 threads,
created on first use, dropped in a forked child: threads do not survive a fork); the
service makes its own pool per registrar. ``submitter(pool)`` is the ``submit`` the
stages take: it runs the work inline in the caller's thread once the pool is shut down,
so a pair that reaches its solver during shutdown still gets its pose.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from typing import Any, Callable

__all__ = ["Submit", "geometry_pool", "submitter", "run_inline"]

#: ``submit(fn, *args, **kwargs) -> Future``, an executor's or ``run_inline``
Submit = Callable[..., Future]

_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def geometry_pool() -> ThreadPoolExecutor:
    """The process-wide pool of 2 threads (module docstring)."""
    global _POOL
    with _POOL_LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(2, thread_name_prefix="equigspr-geometry")
        return _POOL


def _forget_pool() -> None:
    global _POOL, _POOL_LOCK
    _POOL, _POOL_LOCK = None, threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


def run_inline(fn: Callable, *args: Any, **kwargs: Any) -> Future:
    """Run ``fn`` now, in this thread; its result or error delivered by the future."""
    done: Future = Future()
    try:
        done.set_result(fn(*args, **kwargs))
    except BaseException as exc:  # noqa: BLE001 - delivered by .result(), as from a pool
        done.set_exception(exc)
    return done


def submitter(pool: Executor) -> Submit:
    """``pool.submit``, falling back to ``run_inline`` once the pool is shut down."""

    def submit(fn: Callable, *args: Any, **kwargs: Any) -> Future:
        try:
            return pool.submit(fn, *args, **kwargs)
        except RuntimeError:  # shut down meanwhile: run it here, in the caller's thread
            return run_inline(fn, *args, **kwargs)

    return submit
