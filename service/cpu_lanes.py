"""The worker threads' limiter, lent past its size while stages overrun.

Why: the CPU stages of every request (decode, preprocess, solve, refine) share
``cpu_threads`` worker threads, handed out first come first served. A few pairs whose
stages run for seconds (huge clouds, or scattered points made to be slow) would hold all
of them, and every other request's stages of a few milliseconds would queue behind them
for as long: a normal request waited 18 s behind two such pairs (issue 15).

``OverrunLimiter`` keeps ``tokens`` threads for normal work and lends one more thread per
stage that has held its own for longer than ``overrun_s`` (at most ``max_extra`` such
loans, three per token by default: two slow pairs preparing both clouds at once are four
overrunning stages). The long stages keep running; the short stages of other requests no longer wait
for them, and the operating system shares the cores among all of them. Once the long
stages end, the limit returns to ``tokens``.
"""

from __future__ import annotations

import asyncio
import itertools
import threading
import time
from concurrent.futures import Future
from typing import Any, Callable

import anyio
import anyio.to_thread

from model.registration.worker_pool import Submit, run_inline

__all__ = ["OverrunLimiter", "inline_when_busy"]


class OverrunLimiter:
    """``run_sync(fn, *args)``: ``fn`` in a worker thread, at most ``tokens`` at once plus
    one per stage running longer than ``overrun_s`` (at most ``max_extra``, default
    ``3 * tokens``)."""

    def __init__(self, tokens: int, overrun_s: float = 0.5, max_extra: int | None = None):
        self.tokens = int(tokens)
        self.overrun_s = float(overrun_s)
        self.max_extra = 3 * self.tokens if max_extra is None else int(max_extra)
        self.limiter = anyio.CapacityLimiter(self.tokens)
        self._started: dict[int, float] = {}  # stage id -> when its thread began it
        self._ids = itertools.count()
        self._lock = threading.Lock()
        self._watch: asyncio.TimerHandle | None = None

    @property
    def lent(self) -> int:
        """Threads lent past ``tokens`` now."""
        return int(self.limiter.total_tokens) - self.tokens

    async def run_sync(self, fn: Callable, *args: Any) -> Any:
        stage = next(self._ids)

        def timed() -> Any:
            with self._lock:
                self._started[stage] = time.monotonic()
            try:
                return fn(*args)
            finally:
                with self._lock:
                    self._started.pop(stage, None)

        self._arm()
        return await anyio.to_thread.run_sync(timed, limiter=self.limiter)

    def _arm(self) -> None:
        if self._watch is None:
            self._watch = asyncio.get_running_loop().call_later(self.overrun_s / 2, self._tick)

    def _tick(self) -> None:
        """Lend a thread per overrunning stage; take the loans back as the stages end."""
        self._watch = None
        now = time.monotonic()
        with self._lock:
            running = list(self._started.values())
        overrun = sum(1 for t in running if now - t > self.overrun_s)
        target = self.tokens + min(overrun, self.max_extra)
        if target != self.limiter.total_tokens:
            self.limiter.total_tokens = target  # raising it wakes waiters at once
        if running or self.limiter.borrowed_tokens or self.limiter.statistics().tasks_waiting:
            self._arm()


def inline_when_busy(submit: Submit, threads: int) -> Submit:
    """``submit``, except that work arriving while ``threads`` submitted tasks are still
    pending or running runs inline, in the caller's thread."""
    pending = 0
    lock = threading.Lock()

    def done(_: Future) -> None:
        nonlocal pending
        with lock:
            pending -= 1

    def fair_submit(fn: Callable, *args: Any, **kwargs: Any) -> Future:
        nonlocal pending
        with lock:
            busy = pending >= threads
            if not busy:
                pending += 1
        if busy:
            return run_inline(fn, *args, **kwargs)
        try:
            fut = submit(fn, *args, **kwargs)
        except BaseException:
            done(None)  # type: ignore[arg-type]
            raise
        fut.add_done_callback(done)
        return fut

    return fair_submit
