"""FastAPI dependencies: what the routes need, injected so tests can replace it
(``app.dependency_overrides[get_registrar] = ...``)."""

from __future__ import annotations

import secrets

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from .errors import ApiError
from .metrics import Metrics
from .registrar import Registrar
from .settings import Settings

__all__ = ["get_settings", "get_registrar", "get_metrics", "require_api_key"]

_bearer = HTTPBearer(
    auto_error=False,
    description="`Authorization: Bearer <EQUIGSPR_API_KEY>`, needed only when the server has an API key configured",
)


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
        raise ApiError(
            401,
            "unauthorized",
            "missing API key" if credentials is None else "wrong API key",
            None,
            {"WWW-Authenticate": "Bearer"},
        )
