"""``GET /v1/models``: per profile, the served model's metadata (name, version, voxel
size, N, k, export metadata) and the execution provider its session really got."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends

from ..deps import get_registrar, require_api_key
from ..registrar import Registrar
from ..schemas import ErrorResponse

__all__ = ["router"]

router = APIRouter(tags=["models"], dependencies=[Depends(require_api_key)])


@router.get(
    "/v1/models", summary="Served models and their execution providers", responses={401: {"model": ErrorResponse}}
)
async def list_models(registrar: Registrar = Depends(get_registrar)) -> dict[str, Any]:
    return {"models": registrar.models(), "state": registrar.state}
