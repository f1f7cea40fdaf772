"""The FastAPI application: ``create_app(settings=None, engines=None)``.

- ``settings``: a ``Settings`` (default: read from the ``EQUIGSPR_*`` environment).
- ``engines``: ``{profile: engine}`` to serve instead of loading the ONNX models (tests
  inject oracle or slow fakes here); an engine is any callable
  ``(source (B, N, 3), target (B, N, 3)) -> EngineOutput``, with an optional ``.info``.

Lifespan: the models are loaded synchronously (a bad path, a model of the wrong
profile, or ``require_cuda`` without CUDA refuse to start, with the reason in the log),
then the micro-batchers start and the warm-up runs in the background; ``/readyz`` and
the registration routes answer 503 until it is done.

``/docs`` (Swagger UI) and ``/redoc`` load their scripts and styles from this server
(fastapi-offline's assets), never from a CDN: they work in an air-gapped deployment.

No torch anywhere under ``service/`` (a test imports this module and checks).
"""

from __future__ import annotations

import logging
from contextlib import asynccontextmanager
from typing import Any, AsyncIterator, Callable, Mapping

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from fastapi_offline import FastAPIOffline
from pydantic import TypeAdapter

from model.geometry.preprocess import MIN_POINTS

from .admission import RegistrationSlots
from .api import health, models, registration
from .budget import MemoryBudget
from .errors import install_error_handlers
from .logs import configure_logging
from .metrics import Metrics
from .middleware import RequestContextMiddleware
from .multipart_form import RegisterUpload
from .registrar import Registrar
from .schemas import BatchRequest, RegisterRequest
from .settings import Settings

__all__ = ["create_app"]

log = logging.getLogger("equigspr.app")
API_VERSION = "1"


def _openapi(app: FastAPI, settings: Settings) -> Callable[[], dict[str, Any]]:
    """The generated document plus the request-body schemas of the hand-parsed routes,
    with this server's real bounds and its real authentication (``_honest``)."""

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
        _honest(doc, settings)
        app.openapi_schema = doc
        return doc

    return build


#: padded standard base64 of at least one byte (RFC 4648, section 4)
_BASE64 = r"^(?:[A-Za-z0-9+/]{4})*(?:[A-Za-z0-9+/]{2}==|[A-Za-z0-9+/]{3}=|[A-Za-z0-9+/]{4})$"


def _honest(doc: dict[str, Any], settings: Settings) -> None:
    """What the models cannot say by themselves: the limits of this server, and whether
    it needs a key.

    - A cloud has at least ``MIN_POINTS`` points (fewer cannot fill the voxels the
      pipeline needs: 422) and at most ``max_points``; ``data`` is non-empty base64; an
      origin coordinate is at most ``max_abs_coordinate``; a batch holds at most
      ``max_batch_pairs`` pairs.
    - Bearer authentication is required only when ``EQUIGSPR_API_KEY`` is set; without
      one, the document offers it as optional (an empty alternative), so that generated
      clients do not demand a token that the server ignores.
    """
    comps = doc["components"]["schemas"]
    props = comps["PointArray"]["properties"]
    props["count"].update(minimum=MIN_POINTS, maximum=settings.max_points)
    props["data"].update(minLength=4, pattern=_BASE64)
    origins = [props["origin"]] + [comps["RegisterUpload"]["properties"][f"{c}_origin"] for c in ("source", "target")]
    for origin in origins:
        for option in origin.get("anyOf", [origin]):
            if option.get("type") == "array":
                option["items"].update(minimum=-settings.max_abs_coordinate, maximum=settings.max_abs_coordinate)
    comps["BatchRequest"]["properties"]["pairs"]["maxItems"] = settings.max_batch_pairs
    comps["BatchRequest"]["additionalProperties"] = False  # the envelope refuses other keys (422 unknown_field)
    for item in doc.get("paths", {}).values():
        for op in item.values():
            if isinstance(op, dict) and op.get("security") and settings.api_key is None:
                op["security"] = [{}, *op["security"]]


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

    # FastAPIOffline: FastAPI with /docs (Swagger UI) and /redoc served from the assets that
    # the fastapi-offline package ships, so the pages work without the internet
    app = FastAPIOffline(
        title="Equi-GSPR registration service",
        version=API_VERSION,
        description="Rigid registration of two point clouds (Equi-GSPR network + correspondence solver + ICP). "
        "Poses are `T_target_source` (maps source points into the target frame, metres). "
        'Errors are `{"error": {"code", "message", "field"}}`.',
        lifespan=lifespan,
        swagger_ui_parameters={"validatorUrl": None},  # Swagger UI would call validator.swagger.io
    )
    app.state.settings = settings
    app.state.metrics = metrics
    app.state.registrar = registrar
    # admission (service/admission.py): memory by declared size, slots for the registration itself
    app.state.budget = MemoryBudget(settings.memory_budget())
    app.state.slots = RegistrationSlots(settings.max_in_flight)
    metrics.watch_admission(app.state.budget, app.state.slots)
    install_error_handlers(app)
    app.add_middleware(RequestContextMiddleware, metrics=metrics, max_body_bytes=settings.max_body_bytes)
    app.include_router(registration.router)
    app.include_router(models.router)
    app.include_router(health.router)
    app.openapi = _openapi(app, settings)  # type: ignore[method-assign]
    return app
