"""Admission of registration requests: who may send a body, and who may register now.

Two resources, taken at different times so that a slow client holds neither for long:

- memory (``service.budget``): a request reserves the price of its declared body
  *before* the body is read (``admit``), and the price of its points once they are
  known; either refusal is a 503 ``over_capacity``;
- registration slots (``RegistrationSlots``, ``max_in_flight`` of them): taken only
  once the body is in, for the registration itself (decode, pipeline), in arrival
  order. When as many requests are already waiting for a slot as there are slots, a
  new request is refused (503 ``overloaded``) before its body is read: the queue is
  short, so a refusal is fast and the client can go to another replica.

Both 503s carry ``Retry-After``.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
from typing import AsyncIterator

from starlette.requests import Request

from .budget import MemoryBudget, Reservation, admission_cost
from .errors import ApiError
from .metrics import Metrics

__all__ = ["RegistrationSlots", "admit", "over_capacity", "declared_length", "within", "deadline_exceeded"]


class RegistrationSlots:
    """``limit`` slots, handed out first come first served; ``waiting`` counts the queue."""

    def __init__(self, limit: int):
        self.limit = limit
        self.busy = 0
        self._waiters: collections.deque[asyncio.Future] = collections.deque()

    @property
    def waiting(self) -> int:
        return len(self._waiters)

    def queue_full(self) -> bool:
        """True when a new request would find every slot busy and a full queue before it."""
        return self.busy >= self.limit and self.waiting >= self.limit

    @contextlib.asynccontextmanager
    async def hold(self, wait_s: float | None = None, timeout_s: float | None = None) -> AsyncIterator[None]:
        """Wait for a slot (cancellable: a cancelled waiter leaves the queue) and hold it.

        Raises:
            ApiError: 504 ``deadline_exceeded`` when no slot came within ``wait_s``
                (``timeout_s``: the setting to name).
        """
        if self.busy < self.limit and not self._waiters:
            self.busy += 1
        else:
            fut = asyncio.get_running_loop().create_future()
            self._waiters.append(fut)
            try:
                # the releaser hands its slot over: busy stays counted
                async with within(wait_s if wait_s is not None else float("inf"), timeout_s or 0.0):
                    await fut
            except BaseException:
                if fut.done() and not fut.cancelled():
                    self._release()  # the slot arrived together with the cancellation: pass it on
                else:
                    with contextlib.suppress(ValueError):  # a release may have dropped it already
                        self._waiters.remove(fut)
                raise
        try:
            yield
        finally:
            self._release()

    def _release(self) -> None:
        while self._waiters:
            fut = self._waiters.popleft()
            if not fut.done():
                fut.set_result(None)
                return
        self.busy -= 1


def deadline_exceeded(timeout_s: float) -> ApiError:
    return ApiError(
        504,
        "deadline_exceeded",
        f"the registration did not finish within {timeout_s:g} s "
        "(EQUIGSPR_REQUEST_TIMEOUT_S); the work was stopped. Send smaller or denser clouds, or retry",
    )


@contextlib.asynccontextmanager
async def within(seconds: float, timeout_s: float) -> AsyncIterator[None]:
    """Run the block for at most ``seconds``; past them it is cancelled and 504 raised.

    A safety net around the stages: the pipeline checks its own deadline between and
    inside them (``model.registration.Deadline``), and this stops the awaits in between
    (a queue for a slot, a decode) at the same time.
    """
    try:
        async with asyncio.timeout(max(seconds, 0.0) if seconds != float("inf") else None):
            yield
    except TimeoutError:
        raise deadline_exceeded(timeout_s) from None


def declared_length(request: Request) -> int | None:
    """The body's Content-Length, or None (chunked; uvicorn refuses a malformed one)."""
    value = request.headers.get("content-length")
    try:
        return int(value) if value is not None else None
    except ValueError:
        return None


def over_capacity(what: str, retry_after_s: int) -> ApiError:
    return ApiError(
        503,
        "over_capacity",
        f"the server's memory budget cannot take {what} now; retry later",
        None,
        {"Retry-After": str(retry_after_s)},
    )


def admit(
    request: Request, budget: MemoryBudget, slots: RegistrationSlots, metrics: Metrics, retry_after_s: int
) -> Reservation:
    """Admit a registration request before reading its body, or raise a 503.

    Returns the request's memory reservation (``admission_cost`` of its declared body;
    empty for a chunked body, which ``body_reader`` charges as it arrives). The caller
    releases it.

    Raises:
        ApiError: 503 ``overloaded`` (registration queue full) or ``over_capacity``
            (the budget cannot take the declared body), with ``Retry-After``.
    """
    if slots.queue_full():
        metrics.rejected.labels("overloaded").inc()
        raise ApiError(
            503,
            "overloaded",
            f"too many requests in flight (limit {slots.limit}, and as many waiting); retry later",
            None,
            {"Retry-After": str(retry_after_s)},
        )
    length = declared_length(request)
    reservation = budget.try_reserve(admission_cost(length or 0))
    if reservation is None:
        metrics.rejected.labels("over_capacity").inc()
        raise over_capacity(f"a body of {length} bytes", retry_after_s)
    return reservation
