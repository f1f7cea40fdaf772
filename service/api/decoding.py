"""From a registration request's body to decoded clouds, within the request's limits.

JSON: the body's structure is capped (``service.json_limits``) before pydantic parses
it; the declared point counts are checked (422) and paid for (``service.budget``) before
the base64 is decoded. Multipart: the form is parsed as the body streams in
(``service.uploads``), each file's header is probed (``pointio.probe_points``) and its
points and decode buffers paid for before the file is read. Blocking work runs in the
registrar's worker threads.
"""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np
from pydantic import BaseModel, ValidationError

from model.geometry.pointio import (
    CloudHeader,
    DecodeTooLargeError,
    PointCloudFormatError,
    TooManyPointsError,
    detect_format,
    probe_points,
    read_points,
)

from ..admission import over_capacity
from ..budget import Reservation, body_cost, points_cost
from ..codecs import CodecError, decode_point_array
from ..errors import ApiError, from_validation_error
from ..json_limits import bounded, check_json_structure
from ..multipart_form import CLOUD_FIELDS, REGISTER_FORM, FormFieldError
from ..registrar import PairInput, Registrar
from ..schemas import PointArray, RegisterOptions, RegisterRequest
from ..settings import Settings
from ..uploads import Form, Upload

__all__ = [
    "parse_json",
    "declared_points",
    "reserve_points",
    "decode_json_pair",
    "form_options",
    "probe_uploads",
    "read_uploads",
    "options_of",
    "FORM_TEXT_FIELDS",
    "FORM_MAX_PARTS",
]

#: the form's text parts (every JSON request field but the clouds: service.multipart_form)
FORM_TEXT_FIELDS: tuple[str, ...] = tuple(n for n in REGISTER_FORM.field_names if n not in CLOUD_FIELDS)
FORM_MAX_PARTS: int = len(CLOUD_FIELDS) + REGISTER_FORM.max_text_parts


def parse_json(body: bytes, model: type[BaseModel], pairs: int = 1) -> Any:
    """``model`` from a JSON body whose structure fits ``pairs`` requests (blocking).

    Raises:
        ApiError: 400 ``json_too_complex`` / ``invalid_json``; 422 naming the first bad field.
    """
    check_json_structure(body, pairs)
    try:
        return model.model_validate_json(body)
    except ValidationError as exc:
        raise bounded(from_validation_error(exc)) from None


def options_of(req: Any) -> RegisterOptions:
    # only the options travel on: the base64 strings are freed as soon as they are decoded
    return RegisterOptions(**{name: getattr(req, name) for name in RegisterOptions.model_fields})


def declared_points(req: RegisterRequest, settings: Settings, prefix: str = "") -> int:
    """Both clouds' declared counts, each checked against ``max_points`` (422)."""
    for name in CLOUD_FIELDS:
        count = getattr(req, name).count
        if count > settings.max_points:
            raise ApiError(
                422,
                "too_many_points",
                f"{prefix}{name}: count {count} is over the limit of {settings.max_points} points per cloud",
                f"{prefix}{name}.count",
            )
    return req.source.count + req.target.count


def reserve_points(
    reservation: Reservation, body_bytes: int, points: int, extra: int, settings: Settings, registrar: Registrar
) -> None:
    """Grow the request's reservation to its body, ``points`` input points and ``extra``
    decode bytes (when that is more than admission took), or 503."""
    if not reservation.grow_to(body_cost(body_bytes) + points_cost(points) + extra):
        registrar.metrics.rejected.labels("over_capacity").inc()
        raise over_capacity(f"a pair of {points} points", settings.retry_after_s)


def _decode_array(arr: PointArray, name: str, settings: Settings) -> tuple[np.ndarray, np.ndarray | None]:
    try:
        pts = decode_point_array(
            arr.data,
            arr.count,
            arr.dtype,
            arr.compression,
            max_points=settings.max_points,
            max_abs=settings.max_abs_coordinate,
        )
    except CodecError as exc:
        raise ApiError(
            exc.status, exc.code, f"{name}: {exc.message}", f"{name}.{exc.field}" if exc.field else name
        ) from None
    origin = None
    if arr.origin is not None:
        origin = np.asarray(arr.origin, np.float64)
        if np.abs(origin).max() > settings.max_abs_coordinate:
            raise ApiError(
                422,
                "coordinate_out_of_range",
                f"{name}: an origin coordinate of "
                f"{float(np.abs(origin).max()):.4g} m is over the limit of {settings.max_abs_coordinate:g} m",
                f"{name}.origin",
            )
    return pts, origin


async def decode_json_pair(registrar: Registrar, req: RegisterRequest, settings: Settings) -> PairInput:
    """Both clouds of a request, decoded at the same time in two worker threads (zstd,
    lz4 and numpy release the GIL); a bad source is reported before a bad target."""
    src, tgt = await asyncio.gather(
        registrar.run_cpu(_decode_array, req.source, "source", settings),
        registrar.run_cpu(_decode_array, req.target, "target", settings),
        return_exceptions=True,
    )
    for r in (src, tgt):
        if isinstance(r, BaseException):
            raise r
    return PairInput(src[0], tgt[0], src[1], tgt[1], "source.data", "target.data")


def form_options(form: Form) -> tuple[RegisterOptions, list[np.ndarray | None]]:
    """The form's options and the two clouds' origins (422 naming a bad field)."""
    for name in CLOUD_FIELDS:
        if name not in form.files:
            raise ApiError(422, "missing_field", f"{name}: a file is required (e.g. curl -F {name}=@cloud.ply)", name)
    try:
        fields = REGISTER_FORM.read(form.texts)
    except FormFieldError as exc:
        raise ApiError(422, "validation_error", str(exc), exc.field) from None
    except ValidationError as exc:
        raise bounded(from_validation_error(exc)) from None
    origins = [
        None if o is None else np.asarray(o, np.float64)
        for o in (getattr(fields, "source_origin", None), getattr(fields, "target_origin", None))
    ]
    return options_of(fields), origins


def _probe(name: str, upload: Upload, settings: Settings) -> CloudHeader:
    if not upload.data:
        raise ApiError(400, "empty_file", f"{name}: the uploaded file is empty", name)
    try:
        fmt = detect_format(upload.filename, upload.data)
    except PointCloudFormatError as exc:
        raise ApiError(415, "unknown_format", f"{name}: {exc}", name) from None
    try:
        header = probe_points(upload.data, fmt)
    except PointCloudFormatError as exc:
        raise ApiError(400, "invalid_file", f"{name}: {exc}", name) from None
    if header.points > settings.max_points:
        raise ApiError(
            422, "too_many_points", f"{name}: {TooManyPointsError(fmt, header.points, settings.max_points)}", name
        )
    return header


async def probe_uploads(registrar: Registrar, form: Form, settings: Settings) -> dict[str, CloudHeader]:
    """Each file's header (format, points, decode bytes), checked: 400 / 415 / 422."""
    return {name: await registrar.run_cpu(_probe, name, form.files[name], settings) for name in CLOUD_FIELDS}


def _read(name: str, upload: Upload, header: CloudHeader, settings: Settings) -> np.ndarray:
    """File bytes -> (n, 3) float32. NaN/Inf rows are allowed here (PCL's organised clouds
    mark missing returns with NaN, as LiDARs do with (0, 0, 0)); preprocessing drops them."""
    try:
        pts = read_points(upload.data, header.fmt, max_points=settings.max_points, max_bytes=header.decode_bytes)
    except TooManyPointsError as exc:
        raise ApiError(422, "too_many_points", f"{name}: {exc}", name) from None
    except DecodeTooLargeError as exc:
        raise ApiError(413, "decoded_too_large", f"{name}: {exc}", name) from None
    except PointCloudFormatError as exc:
        raise ApiError(400, "invalid_file", f"{name}: {exc}", name) from None
    finite = np.isfinite(pts)
    if finite.any():
        big = float(np.abs(pts[finite]).max())
        if big > settings.max_abs_coordinate:
            raise ApiError(
                422,
                "coordinate_out_of_range",
                f"{name}: a coordinate of {big:.4g} m is over the limit "
                f"of {settings.max_abs_coordinate:g} m; re-centre the cloud before sending",
                name,
            )
    return pts


async def read_uploads(
    registrar: Registrar,
    form: Form,
    headers: dict[str, CloudHeader],
    settings: Settings,
    origins: list[np.ndarray | None],
) -> PairInput:
    """Both files read (one after the other: one decode buffer at a time), each file's bytes
    dropped as soon as it is read."""
    clouds = []
    for name in CLOUD_FIELDS:
        clouds.append(await registrar.run_cpu(_read, name, form.files[name], headers[name], settings))
        form.files[name].data = bytearray()
    for name, origin in zip(CLOUD_FIELDS, origins):
        if origin is not None and np.abs(origin).max() > settings.max_abs_coordinate:
            raise ApiError(
                422,
                "coordinate_out_of_range",
                f"{name}_origin: a coordinate of "
                f"{float(np.abs(origin).max()):.4g} m is over the limit of {settings.max_abs_coordinate:g} m",
                f"{name}_origin",
            )
    return PairInput(clouds[0], clouds[1], origins[0], origins[1], "source", "target")
