"""``POST /register``, ``POST /register/batch`` (and their ``/v1`` aliases).

One route takes two content types (the contract's): ``application/json`` (a
``RegisterRequest``: PointArrays) and ``multipart/form-data`` (files ``source`` and
``target`` plus the JSON request's other fields as text parts, ``multipart_form.py``),
so the body is read and dispatched by hand instead of by FastAPI's body parameter. The
OpenAPI document gives each content type its own operation, so that generated clients
get one body type per function: ``/register`` (JSON) and ``/register/upload``
(multipart only), each also under ``/v1``.

Batch answers: the envelope (JSON, ``pairs`` a list of at most ``max_batch_pairs``) is
validated as a whole (400/413/415/422 for the request); each pair then succeeds or fails
on its own: ``results[i] = {"status": 200, "result": {...}}`` or ``{"status": 4xx,
"error": {"code", "message", "field": "pairs[i]...."}}``, and the answer is 200 as long
as the envelope was valid. A pair that fails never fails the others.
"""

from __future__ import annotations

import asyncio
import logging
import time
from typing import Any

import numpy as np
from fastapi import APIRouter, Depends, Request
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException

from model.geometry.pointio import PointCloudFormatError, TooManyPointsError, detect_format, read_points
from model.geometry.registration import default_solver

from ..codecs import CodecError, decode_point_array
from ..deps import get_registrar, get_settings, in_flight_slot, require_api_key
from ..errors import ApiError, from_validation_error
from ..multipart_form import CLOUD_FIELDS, FormFieldError, form_field_names, max_text_parts, read_form_fields
from ..registrar import PairInput, Registrar
from ..schemas import BatchItem, BatchResponse, ErrorResponse, PointArray, RegisterOptions, RegisterRequest, RegisterResponse
from ..settings import Settings

__all__ = ["router"]

log = logging.getLogger("equigspr.api")
router = APIRouter(tags=["registration"], dependencies=[Depends(require_api_key)])

_ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorResponse, "description": desc} for code, desc in {
        400: "malformed input: JSON, base64, compression, byte length, count, file content",
        401: "API key missing or wrong (only when one is configured)",
        413: "request body over `max_body_bytes`",
        415: "content type other than JSON or multipart, or a file of unknown format",
        422: "invalid field: unknown dtype/profile/solver, NaN/Inf, too few or too many points, ...",
        503: "overloaded (`max_in_flight`) or not ready yet; see Retry-After",
    }.items()
}

# one content type per documented operation, so that generated clients get one body type
# each; /register itself takes both at run time (the contract's curl -F form)
_REGISTER_BODY = {
    "requestBody": {
        "required": True,
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/RegisterRequest"}}},
    }
}
_UPLOAD_BODY = {
    "requestBody": {
        "required": True,
        "content": {"multipart/form-data": {"schema": {"$ref": "#/components/schemas/RegisterUpload"},
                                            "encoding": {"source": {"contentType": "application/octet-stream"},
                                                         "target": {"contentType": "application/octet-stream"}}}},
    }
}
_BATCH_BODY = {
    "requestBody": {
        "required": True,
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/BatchRequest"}}},
    }
}
_FORM_FIELDS = form_field_names()  # the JSON request's fields, by construction (multipart_form.py)


class _Envelope(BaseModel):
    """The batch body before its items are validated one by one."""

    model_config = ConfigDict(extra="forbid")
    pairs: list[Any] = Field()


# ------------------------------------------------------------------------------------
# decoding (blocking helpers, run in worker threads)
# ------------------------------------------------------------------------------------


async def _read_body(request: Request) -> bytes:
    """The whole body (bounded by RequestContextMiddleware's limit). Read from the stream,
    not ``request.body()``, which would keep a cached copy alive for the whole request."""
    return b"".join([chunk async for chunk in request.stream()])


def _media_type(request: Request) -> str:
    return request.headers.get("content-type", "").split(";")[0].strip().lower()


def _is_json(media: str) -> bool:
    return media == "application/json" or (media.startswith("application/") and media.endswith("+json"))


def _decode_array(arr: PointArray, name: str, settings: Settings) -> tuple[np.ndarray, np.ndarray | None]:
    try:
        pts = decode_point_array(arr.data, arr.count, arr.dtype, arr.compression,
                                 max_points=settings.max_points, max_abs=settings.max_abs_coordinate)
    except CodecError as exc:
        raise ApiError(exc.status, exc.code, f"{name}: {exc.message}", f"{name}.{exc.field}" if exc.field else name) from None
    origin = np.asarray(arr.origin, np.float64) if arr.origin is not None else None
    return pts, origin


def _options(req: RegisterRequest) -> RegisterOptions:
    # only the options travel on: the base64 strings are freed as soon as they are decoded
    return RegisterOptions(profile=req.profile, refine=req.refine, solver=req.solver)


def _parse_json_request(body: bytes) -> RegisterRequest:
    try:
        return RegisterRequest.model_validate_json(body)
    except ValidationError as exc:
        raise from_validation_error(exc) from None


async def _decode_pair(registrar: Registrar, req: RegisterRequest, settings: Settings) -> PairInput:
    """Both clouds of a request, decoded at the same time in two worker threads (zstd,
    lz4 and numpy release the GIL); a bad source is reported before a bad target."""
    src, tgt = await asyncio.gather(registrar.run_cpu(_decode_array, req.source, "source", settings),
                                    registrar.run_cpu(_decode_array, req.target, "target", settings),
                                    return_exceptions=True)
    for r in (src, tgt):
        if isinstance(r, BaseException):
            raise r
    return PairInput(src[0], tgt[0], src[1], tgt[1], "source.data", "target.data")


def _read_upload(name: str, filename: str | None, data: bytes, settings: Settings) -> np.ndarray:
    """File bytes -> (n, 3) float32. NaN/Inf rows are allowed here (PCL's organised clouds
    mark missing returns with NaN, as LiDARs do with (0, 0, 0)); preprocessing drops them."""
    if not data:
        raise ApiError(400, "empty_file", f"{name}: the uploaded file is empty", name)
    try:
        fmt = detect_format(filename, data)
    except PointCloudFormatError as exc:
        raise ApiError(415, "unknown_format", f"{name}: {exc}", name) from None
    try:
        # the header's count is checked before a single point is read or decompressed
        pts = read_points(data, fmt, max_points=settings.max_points)
    except TooManyPointsError as exc:
        raise ApiError(422, "too_many_points", f"{name}: {exc}", name) from None
    except PointCloudFormatError as exc:
        raise ApiError(400, "invalid_file", f"{name}: {exc}", name) from None
    if len(pts) > settings.max_points:
        raise ApiError(422, "too_many_points", f"{name}: {len(pts)} points is over the limit of "
                       f"{settings.max_points} points per cloud", name)
    finite = np.isfinite(pts)
    if finite.any():
        big = float(np.abs(pts[finite]).max())
        if big > settings.max_abs_coordinate:
            raise ApiError(422, "coordinate_out_of_range", f"{name}: a coordinate of {big:.4g} m is over the limit "
                           f"of {settings.max_abs_coordinate:g} m; re-centre the cloud before sending", name)
    return pts


async def _parse_multipart(request: Request, settings: Settings, registrar: Registrar) -> tuple[RegisterOptions, PairInput]:
    try:
        # two files, a few small fields; starlette spools files over 1 MiB to disk
        form = await request.form(max_files=2, max_fields=max_text_parts(), max_part_size=64 * 1024)
    except StarletteHTTPException as exc:
        if exc.status_code == 413:
            raise
        raise ApiError(400, "invalid_multipart", f"malformed multipart body: {exc.detail}") from None
    try:
        for key in form.keys():
            if key not in _FORM_FIELDS:
                raise ApiError(422, "unknown_field", f"{key}: unknown form field (expected {', '.join(_FORM_FIELDS)})", key)
        uploads: dict[str, UploadFile] = {}
        for name in ("source", "target"):
            values = form.getlist(name)
            if not values:
                raise ApiError(422, "missing_field", f"{name}: a file is required (e.g. curl -F {name}=@cloud.ply)", name)
            if len(values) > 1:
                raise ApiError(422, "validation_error", f"{name}: give one file, not {len(values)}", name)
            if not isinstance(values[0], UploadFile):
                raise ApiError(422, "validation_error", f"{name}: must be a file upload, not a text field", name)
            uploads[name] = values[0]
        texts: dict[str, list[str]] = {}
        for key in _FORM_FIELDS:
            if key in CLOUD_FIELDS:
                continue
            values = form.getlist(key)
            if not all(isinstance(v, str) for v in values):
                raise ApiError(422, "validation_error", f"{key}: must be a text value, not a file", key)
            texts[key] = values  # type: ignore[assignment]
        try:
            fields = read_form_fields(texts)
        except FormFieldError as exc:
            raise ApiError(422, "validation_error", str(exc), exc.field) from None
        except ValidationError as exc:
            raise from_validation_error(exc) from None
        options = _options(fields)  # type: ignore[arg-type]  # the form has the JSON request's option fields
        datas = {name: await up.read() for name, up in uploads.items()}
    finally:
        await form.close()
    src = await registrar.run_cpu(_read_upload, "source", uploads["source"].filename, datas["source"], settings)
    tgt = await registrar.run_cpu(_read_upload, "target", uploads["target"].filename, datas["target"], settings)
    origins = [None if o is None else np.asarray(o, np.float64)
               for o in (getattr(fields, "source_origin", None), getattr(fields, "target_origin", None))]
    return options, PairInput(src, tgt, origins[0], origins[1], "source", "target")


# ------------------------------------------------------------------------------------
# the pipeline around the registrar
# ------------------------------------------------------------------------------------


async def _register_pair(registrar: Registrar, settings: Settings, options: RegisterOptions, pair: PairInput,
                         decode_ms: float, t_start: float, request_id: str) -> tuple[dict[str, Any], int]:
    profile = options.profile or settings.default_profile
    solver = options.solver or settings.default_solver or default_solver(profile)
    refine = settings.refine_default if options.refine is None else options.refine
    res = await registrar.register(pair, profile, solver, refine)
    batch_size = res.pop("batch_size", 1)
    t = res["timings_ms"]
    timings = {"decode": decode_ms, "preprocess": t["preprocess"], "inference": t["inference"],
               "solve": t["solve"], "refine": t["refine"], "total": (time.perf_counter() - t_start) * 1e3}
    res["timings_ms"] = {k: round(v, 3) for k, v in timings.items()}
    res["request_id"] = request_id
    registrar.metrics.observe_stages(profile, timings)
    return res, batch_size


async def register(
    request: Request,
    settings: Settings = Depends(get_settings),
    registrar: Registrar = Depends(get_registrar),
    _slot: None = Depends(in_flight_slot),
) -> RegisterResponse:
    """Register `source` onto `target`: the rigid `T_target_source` (y = R x + t), with
    fitness and timings. Documented here as JSON with PointArrays; the same path also takes
    the multipart form of `/register/upload` (so `curl -F source=@a.ply -F target=@b.ply`
    works)."""
    media = _media_type(request)
    request_id = request.state.request_id
    registrar.check_ready()  # before reading the body: a warming server answers at once
    if _is_json(media):
        body = await _read_body(request)
        t_start = time.perf_counter()
        req = await registrar.run_cpu(_parse_json_request, body)
        del body  # parsed: free it while the pair is decoded and registered
        options = _options(req)
        pair = await _decode_pair(registrar, req, settings)
        del req  # the base64 strings go as soon as both clouds are decoded
    elif media == "multipart/form-data":
        t_start = time.perf_counter()  # multipart parsing streams the body: it counts as decode
        options, pair = await _parse_multipart(request, settings, registrar)
    else:
        raise ApiError(415, "unsupported_media_type", f"content type {media or '(none)'!r} is not supported; "
                       "send application/json (PointArrays) or multipart/form-data (files source and target)")
    decode_ms = (time.perf_counter() - t_start) * 1e3
    res, batch_size = await _register_pair(registrar, settings, options, pair, decode_ms, t_start, request_id)
    request.state.timings_ms = res["timings_ms"]
    request.state.profile = options.profile or settings.default_profile
    request.state.solver = res["solver"]
    request.state.batch_size = batch_size
    return RegisterResponse.model_validate(res)


async def register_upload(
    request: Request,
    settings: Settings = Depends(get_settings),
    registrar: Registrar = Depends(get_registrar),
    _slot: None = Depends(in_flight_slot),
) -> RegisterResponse:
    """Register two point-cloud files (multipart/form-data: files `source` and `target`, .ply,
    .pcd, .npy, KITTI .bin, .las, .laz), with every option of the JSON request as a text
    part: `profile`, `refine`, `solver`, `source_origin`, `target_origin` ..."""
    media = _media_type(request)
    if media != "multipart/form-data":
        raise ApiError(415, "unsupported_media_type", f"content type {media or '(none)'!r} is not supported here; "
                       "send multipart/form-data (files source and target), or JSON to /register")
    return await register(request, settings, registrar, _slot)


async def register_batch(
    request: Request,
    settings: Settings = Depends(get_settings),
    registrar: Registrar = Depends(get_registrar),
    _slot: None = Depends(in_flight_slot),
) -> BatchResponse:
    """Several registrations in one request (at most `max_batch_pairs`); each pair
    answers on its own: `{"status": 200, "result": ...}` or `{"status": 4xx, "error": ...}`
    with the field named as `pairs[i]....`."""
    media = _media_type(request)
    if not _is_json(media):
        raise ApiError(415, "unsupported_media_type", f"content type {media or '(none)'!r} is not supported; "
                       "a batch is application/json: {\"pairs\": [request, ...]}")
    registrar.check_ready()
    body = await _read_body(request)
    t_start = time.perf_counter()

    def parse(raw: bytes) -> _Envelope:
        try:
            return _Envelope.model_validate_json(raw)
        except ValidationError as exc:
            raise from_validation_error(exc) from None

    env = await registrar.run_cpu(parse, body)
    del body
    if len(env.pairs) > settings.max_batch_pairs:
        raise ApiError(422, "too_many_pairs", f"pairs: {len(env.pairs)} pairs is over the limit of "
                       f"{settings.max_batch_pairs} per batch", "pairs")
    request_id = request.state.request_id
    # bounded concurrency: enough pairs to fill a micro-batch, not so many that every
    # decoded cloud of a large batch sits in memory at once
    gate = asyncio.Semaphore(max(settings.batch_max_size, settings.cpu_threads))

    async def one(i: int, item: Any) -> BatchItem:
        async with gate:
            t_item = time.perf_counter()
            try:
                env.pairs[i] = None  # the item's strings live on only in `req`, and only until decoded
                try:
                    req = RegisterRequest.model_validate(item)
                except ValidationError as exc:
                    raise from_validation_error(exc, ("pairs", i)) from None
                finally:
                    del item
                try:
                    pair = await _decode_pair(registrar, req, settings)
                    options = _options(req)
                    del req
                    decode_ms = (time.perf_counter() - t_item) * 1e3
                    res, _ = await _register_pair(registrar, settings, options, pair, decode_ms, t_item, f"{request_id}:{i}")
                except ApiError as exc:
                    raise exc.prefixed(f"pairs[{i}]") from None
                return BatchItem(status=200, result=RegisterResponse.model_validate(res))
            except ApiError as exc:
                return BatchItem(status=exc.status, error=exc.body()["error"])
            except Exception:
                log.exception("unhandled error in a batch item", extra={"request_id": request_id, "index": i})
                return BatchItem(status=500, error={"code": "internal_error", "field": f"pairs[{i}]",
                                                    "message": f"internal error; quote request id {request_id}"})

    results = await asyncio.gather(*(one(i, item) for i, item in enumerate(env.pairs)))
    request.state.pairs = len(results)
    request.state.timings_ms = {"total": round((time.perf_counter() - t_start) * 1e3, 3)}
    return BatchResponse(results=list(results))


for _path, _op in (("/register", "register"), ("/v1/register", "register_v1")):
    router.add_api_route(_path, register, methods=["POST"], response_model=RegisterResponse, responses=_ERRORS,
                         openapi_extra=_REGISTER_BODY, operation_id=_op, summary="Register two point clouds")
for _path, _op in (("/register/upload", "register_upload"), ("/v1/register/upload", "register_upload_v1")):
    router.add_api_route(_path, register_upload, methods=["POST"], response_model=RegisterResponse, responses=_ERRORS,
                         openapi_extra=_UPLOAD_BODY, operation_id=_op, summary="Register two point-cloud files")
for _path, _op in (("/register/batch", "register_batch"), ("/v1/register/batch", "register_batch_v1")):
    router.add_api_route(_path, register_batch, methods=["POST"], response_model=BatchResponse, responses=_ERRORS,
                         openapi_extra=_BATCH_BODY, operation_id=_op, summary="Register several pairs")
