"""FastAPI dependencies: what the routes need, injected so tests can replace it
(``app.dependency_overrides[get_registrar] = ...``)."""

from __future__ import annotations

import secrets
from typing import AsyncIterator

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from .errors import ApiError
from .metrics import Metrics
from .registrar import Registrar
from .settings import Settings

__all__ = ["get_settings", "get_registrar", "get_metrics", "require_api_key", "in_flight_slot", "InFlightLimiter"]

_bearer = HTTPBearer(auto_error=False, description="`Authorization: Bearer <EQUIGSPR_API_KEY>`, "
                     "needed only when the server has an API key configured")


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_registrar(request: Request) -> Registrar:
    return request.app.state.registrar


def get_metrics(request: Request) -> Metrics:
    return request.app.state.metrics


async def require_api_key(
    settings: Settings = Depends(get_settings),
    credentials: HTTPAuthorizationCredentials | None = Depends(_bearer),
) -> None:
    """401 unless the configured key is presented as a Bearer token (no key: open)."""
    if settings.api_key is None:
        return
    expected = settings.api_key.get_secret_value().encode()
    given = credentials.credentials.encode() if credentials is not None else b""
    # constant-time comparison: no timing oracle on the key
    if credentials is None or not secrets.compare_digest(given, expected):
        raise ApiError(401, "unauthorized", "missing API key" if credentials is None else "wrong API key",
                       None, {"WWW-Authenticate": "Bearer"})


class InFlightLimiter:
    """Counts registration requests being served; refuses past the limit (no queueing:
    under overload a fast 503 lets the load balancer or client go elsewhere)."""

    def __init__(self, limit: int):
        self.limit = limit
        self.current = 0

    def try_acquire(self) -> bool:
        # single-threaded event loop: no lock needed
        if self.current >= self.limit:
            return False
        self.current += 1
        return True

    def release(self) -> None:
        self.current -= 1


async def in_flight_slot(request: Request, settings: Settings = Depends(get_settings)) -> AsyncIterator[None]:
    limiter: InFlightLimiter = request.app.state.in_flight
    if not limiter.try_acquire():
        request.app.state.metrics.rejected.labels("overloaded").inc()
        raise ApiError(503, "overloaded", f"too many requests in flight (limit {limiter.limit}); retry later",
                       None, {"Retry-After": str(settings.retry_after_s)})
    try:
        yield
    finally:
        limiter.release()
