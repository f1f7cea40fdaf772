"""Bounded retries of the HTTP client: ``RetryPolicy`` and ``parse_retry_after``.

A registration is a pure function of its input, so re-sending a POST is safe; what is
retried, and for how long, is decided here (see ``RetryPolicy``).
"""

from __future__ import annotations

import email.utils
import math
import random
import time
from dataclasses import dataclass
from datetime import timezone

import httpx

__all__ = ["RetryPolicy", "parse_retry_after", "as_policy"]


def parse_retry_after(value: str | None, now: float | None = None) -> float | None:
    """Seconds from a ``Retry-After`` header: delta-seconds (also fractional) or an HTTP
    date; None when absent or unreadable. Negative values become 0."""
    if value is None:
        return None
    value = value.strip()
    try:
        seconds = float(value)
    except ValueError:
        try:
            when = email.utils.parsedate_to_datetime(value)
        except (TypeError, ValueError):
            return None
        if when.tzinfo is None:
            when = when.replace(tzinfo=timezone.utc)
        seconds = when.timestamp() - (time.time() if now is None else now)
    if not math.isfinite(seconds):
        return None
    return max(0.0, seconds)


# Transport failures where the request certainly did not complete on the server, or
# where repeating it is harmless (registration is idempotent).
_RETRIED_EXCEPTIONS: tuple[type[Exception], ...] = (
    httpx.ConnectError,
    httpx.ConnectTimeout,
    httpx.PoolTimeout,
    httpx.WriteTimeout,
    httpx.WriteError,
    httpx.ReadError,
    httpx.RemoteProtocolError,
)


@dataclass(frozen=True)
class RetryPolicy:
    """Bounded retries with exponential backoff and jitter.

    Attempt k (1-based) that failed waits ``b = min(backoff_max, backoff_base * 2**(k-1))``
    scaled by a random factor in ``[1 - jitter, 1]`` (so clients that failed together do
    not come back together). When the answer carried ``Retry-After: r``, the wait is
    ``min(r, max_retry_after) + U(0, jitter * b)``: never earlier than the server asked,
    and never longer than ``max_retry_after`` plus the jitter, so a bogus header cannot
    stall the caller. ``max_attempts`` counts the first request (1 disables retries).
    """

    max_attempts: int = 4
    backoff_base: float = 0.25  # s
    backoff_max: float = 8.0  # s
    jitter: float = 0.5  # fraction of the backoff that is randomised
    max_retry_after: float = 30.0  # s, cap on a server's Retry-After
    retry_statuses: frozenset[int] = frozenset({502, 503, 504})
    retry_read_timeouts: bool = False

    def __post_init__(self) -> None:
        if self.max_attempts < 1:
            raise ValueError("max_attempts must be at least 1")
        if not 0.0 <= self.jitter <= 1.0:
            raise ValueError("jitter must be in [0, 1]")

    def backoff(self, attempt: int) -> float:
        """The un-jittered backoff after failed attempt ``attempt`` (1-based)."""
        return min(self.backoff_max, self.backoff_base * 2.0 ** (attempt - 1))

    def delay(self, attempt: int, retry_after: float | None = None, rng: random.Random | None = None) -> float:
        """Seconds to wait after failed attempt ``attempt`` (see the class doc)."""
        u = (rng or random).random()
        b = self.backoff(attempt)
        if retry_after is not None:
            return min(retry_after, self.max_retry_after) + self.jitter * b * u
        return b * (1.0 - self.jitter * u)

    def retries_exception(self, exc: Exception) -> bool:
        if isinstance(exc, httpx.ReadTimeout):
            return self.retry_read_timeouts
        return isinstance(exc, _RETRIED_EXCEPTIONS)


def as_policy(retry: RetryPolicy | int | None) -> RetryPolicy:
    """A ``RetryPolicy`` from None (the default policy), a policy, or a max attempt count."""
    if retry is None:
        return RetryPolicy()
    if isinstance(retry, RetryPolicy):
        return retry
    return RetryPolicy(max_attempts=max(1, int(retry)))
