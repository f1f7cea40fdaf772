"""The exceptions of the Equi-GSPR HTTP client (``service.client``).

One small tree, so that a caller can catch exactly what it can act on::

    EquiGSPRError                 anything the client raises on purpose
    +-- TransportError            no HTTP answer: connection refused/reset, DNS, timeouts
    |                             (raised after the retries are spent)
    +-- ServerError               a 5xx answer (after the retries, for the retried codes)
    |   +-- OverloadedError       503 (or another "come back later" code) after the retries;
    |                             ``retry_after`` holds the server's last hint in seconds
    +-- RequestError              a 4xx answer: the request is wrong and is never retried;
        |                         ``status``, ``code``, ``message``, ``field`` come from the
        |                         service's ``{"error": {...}}`` body
        +-- AuthenticationError   401 / 403: missing or wrong API key

Every error carries ``status`` (None for TransportError), ``code``, ``message``,
``field``, ``attempts`` (how many requests were sent) and ``request_id`` (the
``X-Request-ID`` of the last attempt) where known. Arguments a caller passes wrongly
(an array of the wrong shape, an unknown compression) are plain ``ValueError`` /
``TypeError``: those are bugs in the calling code, not conditions to handle.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "EquiGSPRError",
    "TransportError",
    "ServerError",
    "OverloadedError",
    "RequestError",
    "AuthenticationError",
]


class EquiGSPRError(Exception):
    """Base class of every error the client raises on purpose."""

    def __init__(
        self,
        message: str,
        *,
        status: int | None = None,
        code: str | None = None,
        field: str | None = None,
        attempts: int = 1,
        request_id: str | None = None,
        body: Any = None,
    ) -> None:
        super().__init__(message)
        self.message = message
        self.status = status
        self.code = code
        self.field = field
        self.attempts = attempts
        self.request_id = request_id
        self.body = body  # the decoded JSON (or text) of the answer, for debugging

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready summary (what the batch command writes for a failed pair)."""
        return {
            "type": type(self).__name__,
            "status": self.status,
            "code": self.code,
            "message": self.message,
            "field": self.field,
            "attempts": self.attempts,
            "request_id": self.request_id,
        }

    def __str__(self) -> str:
        parts = [self.message]
        if self.status is not None:
            parts.append(f"status={self.status}")
        if self.code:
            parts.append(f"code={self.code}")
        if self.field:
            parts.append(f"field={self.field}")
        if self.attempts > 1:
            parts.append(f"attempts={self.attempts}")
        return parts[0] + (f" ({', '.join(parts[1:])})" if len(parts) > 1 else "")


class TransportError(EquiGSPRError):
    """No HTTP answer came back (connection error or timeout), after the retries."""


class ServerError(EquiGSPRError):
    """The service answered 5xx (after the retries, where the code is retried)."""


class OverloadedError(ServerError):
    """The service kept answering 503 (overloaded) until the retries were spent."""

    def __init__(self, message: str, *, retry_after: float | None = None, **kw: Any) -> None:
        super().__init__(message, **kw)
        self.retry_after = retry_after


class RequestError(EquiGSPRError):
    """The service rejected the request (4xx). Not retried: the same request fails again."""


class AuthenticationError(RequestError):
    """401 / 403: the service needs an API key (``api_key=``) or refused the one sent."""
