"""Pure-ASGI middleware (no BaseHTTPMiddleware: it buffers and breaks streaming).

``RequestContextMiddleware``, the outermost of the app's own layers, per HTTP request:
- request id: ``X-Request-ID`` when the client sent a sane one, else a new uuid4 hex;
  stored in ``request.state.request_id`` and echoed in the response header;
- body limit: a ``Content-Length`` over ``max_body_bytes`` is answered 413 before any
  byte is read; otherwise ``receive`` counts the streamed bytes and raises
  ``BodyTooLarge`` (an HTTPException, answered 413) as soon as they pass the limit, so no
  handler ever holds more than the limit in memory;
- catch-all: an unexpected exception becomes a 500 in the error shape, logged with the
  traceback and the request id (the process never goes down with it);
- metrics (requests, errors, latency by route template, in-flight gauge) and one
  structured access-log line (request_id, method, route, path, status, duration, and
  the stage timings when the handler left them in ``request.state.timings_ms``).
"""

from __future__ import annotations

import json
import logging
import re
import time
import uuid
from typing import Any

from starlette.datastructures import MutableHeaders
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .errors import BodyTooLarge
from .logs import access_log
from .metrics import Metrics
from .schemas import error_payload

__all__ = ["RequestContextMiddleware", "REQUEST_ID_HEADER"]

log = logging.getLogger("equigspr.app")
REQUEST_ID_HEADER = "X-Request-ID"
_SAFE_ID = re.compile(r"^[A-Za-z0-9._:\-]{1,128}$")


def _header(scope: Scope, name: bytes) -> str | None:
    for k, v in scope.get("headers", ()):
        if k.lower() == name:
            return v.decode("latin-1")
    return None


class RequestContextMiddleware:
    def __init__(self, app: ASGIApp, metrics: Metrics, max_body_bytes: int):
        self.app = app
        self.metrics = metrics
        self.max_body_bytes = max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        given = _header(scope, b"x-request-id")
        rid = given if given and _SAFE_ID.match(given) else uuid.uuid4().hex
        state: dict[str, Any] = scope.setdefault("state", {})
        state["request_id"] = rid
        status = {"code": 0, "started": False}

        async def send_wrapper(message: Message) -> None:
            if message["type"] == "http.response.start":
                MutableHeaders(scope=message)[REQUEST_ID_HEADER] = rid
                status["code"] = message["status"]
                status["started"] = True
            await send(message)

        self.metrics.in_flight.inc()
        try:
            length = _header(scope, b"content-length")
            too_long = False
            if length is not None:
                try:
                    too_long = int(length) > self.max_body_bytes
                except ValueError:
                    too_long = False  # the server's HTTP parser rejects a malformed length
            if too_long:
                state["error_code"] = "body_too_large"
                await self._send_error(send_wrapper, 413, "body_too_large",
                                       f"request body of {length} bytes is over the limit of {self.max_body_bytes} bytes")
                return
            await self.app(scope, self._counting(receive), send_wrapper)
        except Exception:
            log.exception("unhandled error", extra={"request_id": rid, "path": scope.get("path")})
            state["error_code"] = "internal_error"
            if not status["started"]:
                await self._send_error(send_wrapper, 500, "internal_error",
                                       f"internal error; quote request id {rid} when reporting it")
            else:  # the response is half sent: nothing valid can follow, let the server close it
                raise
        finally:
            self.metrics.in_flight.dec()
            # 499 (nginx's "client closed request"): the app returned without answering
            self._record(scope, state, status["code"] or 499, time.perf_counter() - start)

    def _counting(self, receive: Receive) -> Receive:
        limit = self.max_body_bytes
        seen = 0

        async def counted() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    raise BodyTooLarge(limit)
            return message

        return counted

    @staticmethod
    async def _send_error(send: Send, status: int, code: str, message: str) -> None:
        body = json.dumps(error_payload(code, message, None)).encode()
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})

    def _record(self, scope: Scope, state: dict[str, Any], code: int, seconds: float) -> None:
        route = getattr(scope.get("route"), "path", None)
        if route is None and code != 404:
            # plain Starlette routes (/openapi.json, /docs) do not set scope["route"]
            paths = {getattr(r, "path", None) for r in getattr(scope.get("app"), "routes", ())}
            route = scope.get("path") if scope.get("path") in paths else None
        route = route or "unmatched"  # never a raw unknown path: bounded label values
        method = scope.get("method", "")
        self.metrics.requests.labels(route, method, str(code)).inc()
        self.metrics.latency.labels(route).observe(seconds)
        err = state.get("error_code")
        if code >= 400:
            self.metrics.errors.labels(route, str(code), err or f"http_{code}").inc()
        extra: dict[str, Any] = {
            "request_id": state.get("request_id"), "method": method, "route": route, "path": scope.get("path"),
            "status": code, "duration_ms": round(seconds * 1e3, 2),
        }
        if err:
            extra["error_code"] = err
        for key in ("timings_ms", "profile", "solver", "pairs", "batch_size"):
            if key in state:
                extra[key] = state[key]
        access_log.info("request", extra=extra)
