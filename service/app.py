"""The FastAPI application: ``create_app(settings=None, engines=None)``.

- ``settings``: a ``Settings`` (default: read from the ``EQUIGSPR_*`` environment).
- ``engines``: ``{profile: engine}`` to serve instead of loading the ONNX models (tests
  inject oracle or slow fakes here); an engine is any callable
  ``(source (B, N, 3), target (B, N, 3)) -> EngineOutput``, with an optional ``.info``.

Lifespan: the models are loaded synchronously (a bad path, a model of the wrong
profile, or ``require_cuda`` without CUDA refuse to start, with the reason in the log),
then the micro-batchers start and the warm-up runs in the background; ``/readyz`` and
the registration routes answer 503 until it is done.

No torch anywhere under ``service/`` (a test imports this module and checks).
"""

from __future__ import annotations

import logging
from contextlib import asynccontextmanager
from typing import Any, AsyncIterator, Callable, Mapping

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic import TypeAdapter

from .api import health, models, registration
from .deps import InFlightLimiter
from .errors import install_error_handlers
from .logs import configure_logging
from .metrics import Metrics
from .middleware import RequestContextMiddleware
from .registrar import Registrar
from .schemas import BatchRequest, RegisterRequest, RegisterUpload
from .settings import Settings

__all__ = ["create_app"]

log = logging.getLogger("equigspr.app")
API_VERSION = "1"


def _openapi(app: FastAPI) -> Callable[[], dict[str, Any]]:
    """The generated document plus the request-body schemas of the hand-parsed routes."""

    def build() -> dict[str, Any]:
        if app.openapi_schema:
            return app.openapi_schema
        doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        comps = doc.setdefault("components", {}).setdefault("schemas", {})
        for model in (RegisterRequest, RegisterUpload, BatchRequest):
            schema = TypeAdapter(model).json_schema(ref_template="#/components/schemas/{model}")
            for name, sub in schema.pop("$defs", {}).items():
                comps.setdefault(name, sub)
            comps[model.__name__] = schema
        app.openapi_schema = doc
        return doc

    return build


def create_app(settings: Settings | None = None, engines: Mapping[str, Callable] | None = None) -> FastAPI:
    settings = settings or Settings()
    configure_logging(settings.log_format, settings.log_level)
    metrics = Metrics()
    registrar = Registrar(settings, engines, metrics)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        try:
            await registrar.start()
        except Exception as exc:
            log.error("startup failed: %s", exc, extra={"error": type(exc).__name__})
            raise
        try:
            yield
        finally:
            await registrar.stop()

    app = FastAPI(
        title="Equi-GSPR registration service",
        version=API_VERSION,
        description="Rigid registration of two point clouds (Equi-GSPR network + correspondence solver + ICP). "
        "Poses are `T_target_source` (maps source points into the target frame, metres). "
        "Errors are `{\"error\": {\"code\", \"message\", \"field\"}}`.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.metrics = metrics
    app.state.registrar = registrar
    app.state.in_flight = InFlightLimiter(settings.max_in_flight)
    install_error_handlers(app)
    app.add_middleware(RequestContextMiddleware, metrics=metrics, max_body_bytes=settings.max_body_bytes)
    app.include_router(registration.router)
    app.include_router(models.router)
    app.include_router(health.router)
    app.openapi = _openapi(app)  # type: ignore[method-assign]
    return app
