"""A request's time budget and cancel flag, checked between and inside the stages.

The pipeline calls ``deadline.check(stage)`` between stages and inside its long loops
(FPFH grid coarsening and matching blocks, ICP iterations): a request that runs out of
time raises ``DeadlineExceeded`` at the next check instead of holding a worker thread
for minutes, and one whose caller went away (``cancel()``, from any thread) raises
``RequestCancelled``. A check costs a clock read.
"""

from __future__ import annotations

import math
import time
from typing import Callable

from .errors import DeadlineExceeded, RequestCancelled

__all__ = ["Deadline"]


class Deadline:
    """``seconds`` from now (None or inf: no limit), on the monotonic ``clock``."""

    def __init__(self, seconds: float | None = None, clock: Callable[[], float] = time.monotonic):
        self.budget_s = math.inf if seconds is None else float(seconds)
        self._clock = clock
        self._end = clock() + self.budget_s
        self._cancelled = False

    def remaining(self) -> float:
        """Seconds left (negative once passed; inf without a limit)."""
        return self._end - self._clock()

    @property
    def cancelled(self) -> bool:
        return self._cancelled

    def cancel(self) -> None:
        """Make the next ``check`` raise ``RequestCancelled`` (thread-safe: a flag)."""
        self._cancelled = True

    def check(self, stage: str) -> None:
        """Raise if the request was cancelled or its time ran out.

        Raises:
            RequestCancelled: ``cancel()`` was called.
            DeadlineExceeded: the budget is spent.
        """
        if self._cancelled:
            raise RequestCancelled(stage)
        if self._clock() > self._end:
            raise DeadlineExceeded(stage, self.budget_s)

    def checker(self, stage: str) -> Callable[[], None]:
        """``check`` bound to ``stage``, for loops that take a no-argument callback."""
        return lambda: self.check(stage)

    def __repr__(self) -> str:
        return f"Deadline(budget_s={self.budget_s:g}, remaining={self.remaining():.3f}, cancelled={self._cancelled})"
