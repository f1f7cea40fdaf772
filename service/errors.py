"""One error shape everywhere: ``{"error": {"code", "message", "field"}}``.

``ApiError`` is raised by the service's own code (``from_registration_error`` makes one
from a pipeline error, with the status of ``service.error_table``); the handlers installed by
``install_error_handlers`` turn it, FastAPI's validation errors and Starlette's HTTP
errors (404, 405, ...) into that shape. Unexpected exceptions are caught one level out,
by ``middleware.RequestContextMiddleware``, which answers 500 in the same shape and logs
the traceback with the request id.
"""

from __future__ import annotations

import logging
from typing import Any, Iterable, Sequence

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

from model.registration.errors import RegistrationError

from .error_table import status_of
from .schemas import error_payload

__all__ = [
    "ApiError",
    "BodyTooLarge",
    "field_path",
    "from_registration_error",
    "from_validation_error",
    "install_error_handlers",
    "error_response",
]

log = logging.getLogger("equigspr.errors")

_HTTP_CODES = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    406: "not_acceptable",
    413: "body_too_large",
    415: "unsupported_media_type",
    422: "validation_error",
    429: "too_many_requests",
    500: "internal_error",
    503: "unavailable",
}


class ApiError(Exception):
    """An error answer: HTTP status, stable code, message, offending field, extra headers."""

    def __init__(
        self, status: int, code: str, message: str, field: str | None = None, headers: dict[str, str] | None = None
    ):
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.field = field
        self.headers = headers or {}

    def body(self) -> dict[str, Any]:
        return error_payload(self.code, self.message, self.field)

    def prefixed(self, prefix: str) -> "ApiError":
        """The same error with ``field`` under ``prefix`` (``pairs[3]`` + ``source.data``)."""
        field = prefix if not self.field else (f"{prefix}.{self.field}" if prefix else self.field)
        return ApiError(self.status, self.code, self.message, field, self.headers)


def from_registration_error(exc: RegistrationError) -> ApiError:
    """The answer to a pipeline error: its table status, code, message and field."""
    return ApiError(status_of(exc), exc.code, exc.message, exc.field)


class BodyTooLarge(StarletteHTTPException):
    """Raised from the counting ``receive`` when a streamed body passes the limit.

    An ``HTTPException`` on purpose: FastAPI and Starlette re-raise those from body
    and form parsing unchanged (other exceptions there become a generic 400).
    """

    def __init__(self, limit: int):
        super().__init__(413, f"request body is over the limit of {limit} bytes")
        self.limit = limit


def field_path(loc: Iterable[Any]) -> str | None:
    """A pydantic ``loc`` -> ``pairs[3].source.data`` (the leading "body" dropped)."""
    out = ""
    for part in loc:
        if part == "body" and not out:
            continue
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out or None


def from_validation_errors(errors: Sequence[dict[str, Any]], prefix: Sequence[Any] = ()) -> ApiError:
    """The first pydantic error as an ``ApiError`` (422), naming the field; the message
    says how many more there are."""
    if not errors:
        return ApiError(422, "validation_error", "invalid request")
    # a wrong or missing field is the main news; an unknown extra one comes after it
    errors = sorted(errors, key=lambda x: x.get("type") == "extra_forbidden")
    e = errors[0]
    loc = tuple(prefix) + tuple(e.get("loc", ()))
    field = field_path(loc)
    kind = str(e.get("type", ""))
    msg = str(e.get("msg", "invalid value"))
    if kind == "json_invalid":
        ctx = e.get("ctx") or {}
        return ApiError(400, "invalid_json", f"body is not valid JSON: {ctx.get('error', msg)}", None)
    code = {
        "missing": "missing_field",
        "extra_forbidden": "unknown_field",
        "literal_error": "invalid_choice",
        "enum": "invalid_choice",
    }.get(kind, "validation_error")
    if kind == "extra_forbidden":
        msg = "unknown field (not part of the API)"
    more = f" (and {len(errors) - 1} more error{'s' if len(errors) > 2 else ''})" if len(errors) > 1 else ""
    where = f"{field}: " if field else ""
    return ApiError(422, code, f"{where}{msg}{more}", field)


def from_validation_error(exc: ValidationError | RequestValidationError, prefix: Sequence[Any] = ()) -> ApiError:
    return from_validation_errors(exc.errors(), prefix)


def error_response(err: ApiError) -> JSONResponse:
    return JSONResponse(err.body(), status_code=err.status, headers=err.headers)


def _remember(request: Request, code: str) -> None:
    # the access log and the error metric read the code from the request state
    request.state.error_code = code


async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
    _remember(request, exc.code)
    return error_response(exc)


async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    err = from_validation_error(exc)
    _remember(request, err.code)
    return error_response(err)


async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    code = _HTTP_CODES.get(exc.status_code, f"http_{exc.status_code}")
    message = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
    if exc.status_code == 404 and message == "Not Found":
        message = f"no route {request.method} {request.url.path}"
    elif exc.status_code == 405:
        message = f"method {request.method} is not allowed on {request.url.path}"
    _remember(request, code)
    headers = dict(exc.headers or {})
    return JSONResponse(error_payload(code, message, None), status_code=exc.status_code, headers=headers)


def install_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(ApiError, _api_error)  # type: ignore[arg-type]
    app.add_exception_handler(RequestValidationError, _validation_error)  # type: ignore[arg-type]
    app.add_exception_handler(StarletteHTTPException, _http_error)  # type: ignore[arg-type]
