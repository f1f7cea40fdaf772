"""Probes and metrics: ``GET /healthz`` (the process is alive), ``GET /readyz`` (models
loaded and warmed: 200, else 503 with Retry-After), ``GET /metrics`` (Prometheus text).
All three stay open when an API key is configured: probes and scrapers carry no key."""

from __future__ import annotations

from fastapi import APIRouter, Depends
from fastapi.responses import JSONResponse, Response

from ..deps import get_metrics, get_registrar
from ..errors import ApiError
from ..metrics import CONTENT_TYPE_LATEST, Metrics
from ..registrar import Registrar
from ..schemas import ErrorResponse

__all__ = ["router"]

router = APIRouter(tags=["health"])


@router.get("/healthz", summary="Liveness: the process answers")
async def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get(
    "/readyz",
    summary="Readiness: models loaded and warmed",
    responses={503: {"model": ErrorResponse, "description": "loading, warming up or failed"}},
)
async def readyz(registrar: Registrar = Depends(get_registrar)) -> JSONResponse:
    if registrar.state != "ready":
        detail = f": {registrar.error}" if registrar.error else ""
        raise ApiError(
            503,
            "not_ready",
            f"models are {registrar.state}{detail}",
            None,
            {"Retry-After": str(registrar.settings.retry_after_s)},
        )
    return JSONResponse({"status": "ready", "models": {p: i.provider for p, i in registrar.infos.items()}})


@router.get(
    "/metrics",
    summary="Prometheus metrics",
    response_class=Response,
    responses={200: {"content": {CONTENT_TYPE_LATEST: {}}, "description": "Prometheus text format"}},
)
async def metrics(m: Metrics = Depends(get_metrics)) -> Response:
    return Response(m.render(), media_type=CONTENT_TYPE_LATEST)
