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

Admission (``service.admission``): a request is priced by its declared body and refused
(503) before its body is read when the memory budget or the registration queue is full;
its body is read within a deadline and a minimum rate (``service.body_reader``); only
then does it wait for a registration slot, and from then on ``request_timeout_s`` runs
(504 past it; in a batch, for each unfinished pair). Decoding is ``decoding.py``.
"""

from __future__ import annotations

import asyncio
import logging
import time
from typing import Any

from fastapi import APIRouter, Depends, Request
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from model.registration import Deadline, default_solver

from ..admission import RegistrationSlots, admit, within
from ..body_reader import body_chunks, read_body
from ..budget import MemoryBudget, Reservation, points_cost
from ..deps import get_registrar, get_settings, require_api_key
from ..errors import ApiError, from_validation_error
from ..multipart_form import CLOUD_FIELDS
from ..registrar import PairInput, Registrar
from ..schemas import BatchItem, BatchResponse, ErrorResponse, RegisterOptions, RegisterRequest, RegisterResponse
from ..settings import Settings
from ..uploads import read_form
from .decoding import (
    FORM_MAX_PARTS,
    FORM_TEXT_FIELDS,
    declared_points,
    decode_json_pair,
    form_options,
    options_of,
    parse_json,
    probe_uploads,
    read_uploads,
    reserve_points,
)

__all__ = ["router"]

log = logging.getLogger("equigspr.api")
router = APIRouter(tags=["registration"], dependencies=[Depends(require_api_key)])

_ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorResponse, "description": desc}
    for code, desc in {
        400: "malformed input: JSON (or JSON too complex: keys, items, nesting), base64, compression, byte "
        "length, count, file content, multipart",
        401: "API key missing or wrong (only when one is configured)",
        408: "the body did not arrive within `body_timeout_s`, or slower than `body_min_rate_bytes_s`",
        413: "request body over `max_body_bytes`, or a file that decodes to more than it may",
        415: "content type other than JSON or multipart, or a file of unknown format",
        422: "invalid field: unknown dtype/profile/solver, NaN/Inf, too few or too many points, ...",
        503: "overloaded (`max_in_flight` and as many waiting), over the memory budget, or not ready yet; see "
        "Retry-After",
        504: "the registration did not finish within `request_timeout_s`",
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
        "content": {
            "multipart/form-data": {
                "schema": {"$ref": "#/components/schemas/RegisterUpload"},
                "encoding": {
                    "source": {"contentType": "application/octet-stream"},
                    "target": {"contentType": "application/octet-stream"},
                },
            }
        },
    }
}
_BATCH_BODY = {
    "requestBody": {
        "required": True,
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/BatchRequest"}}},
    }
}


class _Envelope(BaseModel):
    """The batch body before its items are validated one by one."""

    model_config = ConfigDict(extra="forbid")
    pairs: list[Any] = Field()


def _media_type(request: Request) -> str:
    return request.headers.get("content-type", "").split(";")[0].strip().lower()


def _is_json(media: str) -> bool:
    return media == "application/json" or (media.startswith("application/") and media.endswith("+json"))


def _admission(request: Request) -> tuple[MemoryBudget, RegistrationSlots]:
    return request.app.state.budget, request.app.state.slots


# ------------------------------------------------------------------------------------
# the pipeline around the registrar
# ------------------------------------------------------------------------------------


async def _register_pair(
    registrar: Registrar,
    settings: Settings,
    options: RegisterOptions,
    pair: PairInput,
    decode_ms: float,
    t_start: float,
    request_id: str,
    deadline: Deadline,
) -> tuple[dict[str, Any], int]:
    profile = options.profile or settings.default_profile
    solver = options.solver or settings.default_solver or default_solver(profile)
    refine = settings.refine_default if options.refine is None else options.refine
    res = await registrar.register(
        pair,
        profile,
        solver,
        refine,
        deadline=deadline,
        initial_guess=options.initial_guess,
        max_deviation_deg=options.max_deviation_deg,
        max_deviation_m=options.max_deviation_m,
        global_search=bool(options.global_search),
    )
    batch_size = res.pop("batch_size", 1)
    t = res["timings_ms"]
    timings = {
        "decode": decode_ms,
        "preprocess": t["preprocess"],
        "inference": t["inference"],
        "solve": t["solve"],
        "refine": t["refine"],
        "total": (time.perf_counter() - t_start) * 1e3,
    }
    res["timings_ms"] = {k: round(v, 3) for k, v in timings.items()}
    res["request_id"] = request_id
    registrar.metrics.observe_stages(res.get("profile") or profile or "unknown", timings)
    return res, batch_size


async def _register_json(
    request: Request, settings: Settings, registrar: Registrar, res: Reservation
) -> tuple[RegisterOptions, dict[str, Any], int]:
    _, slots = _admission(request)
    body = await read_body(request, settings, res, settings.retry_after_s)
    t_start = time.perf_counter()
    deadline = Deadline(settings.request_timeout_s)  # runs from the body's arrival
    req = await registrar.run_cpu(parse_json, body, RegisterRequest)
    body_bytes = len(body)
    del body  # parsed: free it while the pair is decoded and registered
    points = declared_points(req, settings)
    reserve_points(res, body_bytes, points, 0, settings, registrar)
    async with within(deadline.remaining(), settings.request_timeout_s), slots.hold():
        options = options_of(req)
        pair = await decode_json_pair(registrar, req, settings)
        del req  # the base64 strings go as soon as both clouds are decoded
        res.shrink_to(points_cost(points))
        decode_ms = (time.perf_counter() - t_start) * 1e3
        result, batch_size = await _register_pair(
            registrar, settings, options, pair, decode_ms, t_start, request.state.request_id, deadline
        )
    return options, result, batch_size


async def _register_form(
    request: Request, settings: Settings, registrar: Registrar, res: Reservation
) -> tuple[RegisterOptions, dict[str, Any], int]:
    _, slots = _admission(request)
    form = await read_form(
        body_chunks(request, settings, res, settings.retry_after_s),
        request.headers.get("content-type", ""),
        CLOUD_FIELDS,
        FORM_TEXT_FIELDS,
        FORM_MAX_PARTS,
    )
    t_start = time.perf_counter()
    deadline = Deadline(settings.request_timeout_s)
    options, origins = form_options(form)
    body_bytes = sum(len(f.data) for f in form.files.values())
    async with within(deadline.remaining(), settings.request_timeout_s), slots.hold():
        headers = await probe_uploads(registrar, form, settings)
        points = sum(h.points for h in headers.values())
        reserve_points(res, body_bytes, points, max(h.decode_bytes for h in headers.values()), settings, registrar)
        pair = await read_uploads(registrar, form, headers, settings, origins)
        del form
        res.shrink_to(points_cost(points))
        decode_ms = (time.perf_counter() - t_start) * 1e3
        result, batch_size = await _register_pair(
            registrar, settings, options, pair, decode_ms, t_start, request.state.request_id, deadline
        )
    return options, result, batch_size


async def register(
    request: Request,
    settings: Settings = Depends(get_settings),
    registrar: Registrar = Depends(get_registrar),
) -> RegisterResponse:
    """Register `source` onto `target`: the rigid `T_target_source` (y = R x + t), with
    fitness and timings. Documented here as JSON with PointArrays; the same path also takes
    the multipart form of `/register/upload` (so `curl -F source=@a.ply -F target=@b.ply`
    works)."""
    media = _media_type(request)
    registrar.check_ready()  # before reading the body: a warming server answers at once
    if not (_is_json(media) or media == "multipart/form-data"):
        raise ApiError(
            415,
            "unsupported_media_type",
            f"content type {media or '(none)'!r} is not supported; "
            "send application/json (PointArrays) or multipart/form-data (files source and target)",
        )
    budget, slots = _admission(request)
    reservation = admit(request, budget, slots, registrar.metrics, settings.retry_after_s)
    try:
        run = _register_json if _is_json(media) else _register_form
        options, res, batch_size = await run(request, settings, registrar, reservation)
    finally:
        reservation.release()
    request.state.timings_ms = res["timings_ms"]
    request.state.profile = options.profile or settings.default_profile
    request.state.solver = res["solver"]
    request.state.batch_size = batch_size
    return RegisterResponse.model_validate(res)


async def register_upload(
    request: Request,
    settings: Settings = Depends(get_settings),
    registrar: Registrar = Depends(get_registrar),
) -> RegisterResponse:
    """Register two point-cloud files (multipart/form-data: files `source` and `target`, .ply,
    .pcd, .npy, KITTI .bin, .las, .laz), with every option of the JSON request as a text
    part: `profile`, `refine`, `solver`, `source_origin`, `target_origin` ..."""
    media = _media_type(request)
    if media != "multipart/form-data":
        raise ApiError(
            415,
            "unsupported_media_type",
            f"content type {media or '(none)'!r} is not supported here; "
            "send multipart/form-data (files source and target), or JSON to /register",
        )
    return await register(request, settings, registrar)


async def register_batch(
    request: Request,
    settings: Settings = Depends(get_settings),
    registrar: Registrar = Depends(get_registrar),
) -> BatchResponse:
    """Several registrations in one request (at most `max_batch_pairs`); each pair
    answers on its own: `{"status": 200, "result": ...}` or `{"status": 4xx, "error": ...}`
    with the field named as `pairs[i]....`."""
    media = _media_type(request)
    if not _is_json(media):
        raise ApiError(
            415,
            "unsupported_media_type",
            f"content type {media or '(none)'!r} is not supported; "
            'a batch is application/json: {"pairs": [request, ...]}',
        )
    registrar.check_ready()
    budget, slots = _admission(request)
    reservation = admit(request, budget, slots, registrar.metrics, settings.retry_after_s)
    try:
        body = await read_body(request, settings, reservation, settings.retry_after_s)
        t_start = time.perf_counter()
        deadline = Deadline(settings.request_timeout_s)
        env = await registrar.run_cpu(parse_json, body, _Envelope, settings.max_batch_pairs)
        body_bytes = len(body)
        del body
        if len(env.pairs) > settings.max_batch_pairs:
            raise ApiError(
                422,
                "too_many_pairs",
                f"pairs: {len(env.pairs)} pairs is over the limit of {settings.max_batch_pairs} per batch",
                "pairs",
            )
        gate = max(settings.batch_max_size, settings.cpu_threads)
        # at most `gate` pairs are decoded and registered at once: the largest of them are the price
        counts = sorted((_declared(item, settings.max_points) for item in env.pairs), reverse=True)
        reserve_points(reservation, body_bytes, sum(counts[:gate]), 0, settings, registrar)
        # the deadline bounds the wait for the slot; then each pair has it on its own
        async with slots.hold(deadline.remaining(), settings.request_timeout_s):
            results = await _batch_items(request, settings, registrar, env, deadline, gate)
    finally:
        reservation.release()
    request.state.pairs = len(results)
    request.state.timings_ms = {"total": round((time.perf_counter() - t_start) * 1e3, 3)}
    return BatchResponse(results=list(results))


def _declared(item: Any, max_points: int) -> int:
    """An unvalidated batch item's declared point count, each cloud's clipped to ``max_points``
    (0 where there is none: the item fails validation, or the limit, alone)."""
    total = 0
    for name in CLOUD_FIELDS:
        cloud = item.get(name) if isinstance(item, dict) else None
        count = cloud.get("count") if isinstance(cloud, dict) else None
        if isinstance(count, int) and not isinstance(count, bool) and count > 0:
            total += min(count, max_points)
    return total


async def _batch_items(
    request: Request, settings: Settings, registrar: Registrar, env: _Envelope, deadline: Deadline, gate_size: int
) -> list[BatchItem]:
    """Each pair on its own, at most ``gate_size`` at once (the reservation's price), with
    its share of the deadline (an unfinished pair is 504 alone)."""
    request_id = request.state.request_id
    gate = asyncio.Semaphore(gate_size)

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
                    declared_points(req, settings)  # 422 over max_points, before decoding
                    async with within(deadline.remaining(), settings.request_timeout_s):
                        pair = await decode_json_pair(registrar, req, settings)
                        options = options_of(req)
                        del req
                        decode_ms = (time.perf_counter() - t_item) * 1e3
                        res, _ = await _register_pair(
                            registrar, settings, options, pair, decode_ms, t_item, f"{request_id}:{i}", deadline
                        )
                except ApiError as exc:
                    raise exc.prefixed(f"pairs[{i}]") from None
                return BatchItem(status=200, result=RegisterResponse.model_validate(res))
            except ApiError as exc:
                return BatchItem(status=exc.status, error=exc.body()["error"])
            except Exception:
                log.exception("unhandled error in a batch item", extra={"request_id": request_id, "index": i})
                return BatchItem(
                    status=500,
                    error={
                        "code": "internal_error",
                        "field": f"pairs[{i}]",
                        "message": f"internal error; quote request id {request_id}",
                    },
                )

    return list(await asyncio.gather(*(one(i, item) for i, item in enumerate(env.pairs))))


for _path, _op in (("/register", "register"), ("/v1/register", "register_v1")):
    router.add_api_route(
        _path,
        register,
        methods=["POST"],
        response_model=RegisterResponse,
        responses=_ERRORS,
        openapi_extra=_REGISTER_BODY,
        operation_id=_op,
        summary="Register two point clouds",
    )
for _path, _op in (("/register/upload", "register_upload"), ("/v1/register/upload", "register_upload_v1")):
    router.add_api_route(
        _path,
        register_upload,
        methods=["POST"],
        response_model=RegisterResponse,
        responses=_ERRORS,
        openapi_extra=_UPLOAD_BODY,
        operation_id=_op,
        summary="Register two point-cloud files",
    )
for _path, _op in (("/register/batch", "register_batch"), ("/v1/register/batch", "register_batch_v1")):
    router.add_api_route(
        _path,
        register_batch,
        methods=["POST"],
        response_model=BatchResponse,
        responses=_ERRORS,
        openapi_extra=_BATCH_BODY,
        operation_id=_op,
        summary="Register several pairs",
    )
