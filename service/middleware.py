"""Pure-ASGI middleware (no BaseHTTPMiddleware: it buffers and breaks streaming).

``RequestContextMiddleware``, the outermost of the app's own layers, per HTTP request:
- request id: ``X-Request-ID`` when the client sent a sane one, else a new uuid4 hex;
  stored in ``request.state.request_id`` and echoed in the response header;
- body limit: a ``Content-Length`` over ``max_body_bytes`` is answered 413 before any
  byte is read; otherwise ``receive`` counts the streamed bytes and raises
  ``BodyTooLarge`` (an HTTPException, answered 413) as soon as they pass the limit, so no
  handler ever holds more than the limit in memory;
- connection limit: a request that the HTTP protocol marked as past ``max_connections``
  (``scope["state"]["over_connection_limit"]``, see ``http_protocol``) gets 503 at once;
- client gone: the handler runs as a child task; once it has read its whole body, a
  watcher waits for the client's disconnect and cancels the handler, so work still
  queued for it (a registration slot, a micro-batch) is dropped. A client that leaves,
  mid-body or later, is logged and counted as 499 ``client_closed``, never as a 500;
- shutdown: a request that the server cancels because it outlived the shutdown grace
  gets 503 ``shutting_down`` in the error shape (when its answer had not started), and
  the cancellation ends here instead of reaching uvicorn as a traceback;
- catch-all: an unexpected exception becomes a 500 in the error shape, logged with the
  traceback and the request id (the process never goes down with it);
- metrics (requests, errors, latency by route template, in-flight gauge) and one
  structured access-log line (request_id, method, route, path, status, duration, and
  the stage timings when the handler left them in ``request.state.timings_ms``).
"""

from __future__ import annotations

import asyncio
import json
import logging
import re
import time
import uuid
from typing import Any

from starlette.datastructures import MutableHeaders
from starlette.requests import ClientDisconnect
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .body_reader import ClientClosed
from .errors import BodyTooLarge
from .logs import access_log
from .metrics import Metrics
from .schemas import error_payload

__all__ = ["RequestContextMiddleware", "REQUEST_ID_HEADER"]

log = logging.getLogger("equigspr.app")
REQUEST_ID_HEADER = "X-Request-ID"
_SAFE_ID = re.compile(r"^[A-Za-z0-9._:\-]{1,128}$")
_CLOSE = (b"connection", b"close")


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
        status = {"code": 0, "started": False, "complete": False}

        async def send_wrapper(message: Message) -> None:
            if message["type"] == "http.response.start":
                MutableHeaders(scope=message)[REQUEST_ID_HEADER] = rid
                status["code"] = message["status"]
                status["started"] = True
            elif message["type"] == "http.response.body" and not message.get("more_body", False):
                status["complete"] = True
            await send(message)

        self.metrics.in_flight.inc()
        try:
            refusal = self._refusal(scope)
            if refusal is not None:
                state["error_code"] = refusal[1]
                # past the connection limit, shed the connection; a body over the limit is
                # drained (and discarded) by the protocol, so the client reads its 413
                await self._send_error(
                    send_wrapper, *refusal, headers=[_CLOSE] if refusal[1] == "too_many_connections" else None
                )
                return
            await self._run(scope, receive, send_wrapper, status)
        except (ClientDisconnect, ClientClosed) as exc:
            state["error_code"] = "client_closed"
            log.info(
                "client closed the connection",
                extra={"request_id": rid, "path": scope.get("path"), "reason": str(exc) or type(exc).__name__},
            )
            if not status["started"]:
                status["code"] = 499
        except asyncio.CancelledError:
            task = asyncio.current_task()
            if task is not None:
                task.uncancel()  # answered below: the cancellation ends here
            state["error_code"] = "shutting_down"
            log.warning(
                "request cancelled by the server (shutdown grace over)",
                extra={"request_id": rid, "path": scope.get("path")},
            )
            if not status["started"]:
                await self._send_error(
                    send_wrapper,
                    503,
                    "shutting_down",
                    "the server is shutting down; retry on another replica",
                    headers=[_CLOSE, (b"retry-after", b"1")],
                )
        except Exception:
            log.exception("unhandled error", extra={"request_id": rid, "path": scope.get("path")})
            state["error_code"] = "internal_error"
            if not status["started"]:
                await self._send_error(
                    send_wrapper, 500, "internal_error", f"internal error; quote request id {rid} when reporting it"
                )
            else:  # the response is half sent: nothing valid can follow, let the server close it
                raise
        finally:
            self.metrics.in_flight.dec()
            # 499 (nginx's "client closed request"): the app returned without answering
            self._record(scope, state, status["code"] or 499, time.perf_counter() - start)

    def _refusal(self, scope: Scope) -> tuple[int, str, str] | None:
        """(status, code, message) of a request refused before the app sees it, else None."""
        if scope.get("state", {}).get("over_connection_limit"):
            return 503, "too_many_connections", "the server has too many open connections; retry later"
        length = _header(scope, b"content-length")
        if length is not None:
            try:
                too_long = int(length) > self.max_body_bytes
            except ValueError:
                too_long = False  # the server's HTTP parser rejects a malformed length
            if too_long:
                return (
                    413,
                    "body_too_large",
                    (f"request body of {length} bytes is over the limit of {self.max_body_bytes} bytes"),
                )
        return None

    async def _run(self, scope: Scope, receive: Receive, send: Send, status: dict[str, Any]) -> None:
        """The app as a child task, with a counting ``receive``; the task is cancelled when
        the client disconnects after its body was read (raises ``ClientClosed`` then)."""
        limit = self.max_body_bytes
        seen = 0
        body_done = False
        gone = asyncio.Event()
        watcher: asyncio.Task | None = None
        child: asyncio.Task | None = None

        async def watch() -> None:
            message = await receive()  # after the whole body, only the disconnect can come
            if message["type"] == "http.disconnect" and not status["complete"]:
                gone.set()
                if child is not None and not child.done():
                    child.cancel()

        async def app_receive() -> Message:
            nonlocal seen, body_done, watcher
            if body_done:
                await gone.wait()
                return {"type": "http.disconnect"}
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    raise BodyTooLarge(limit)
                if not message.get("more_body", False):
                    body_done = True
                    watcher = asyncio.get_running_loop().create_task(watch())
            elif message["type"] == "http.disconnect":
                body_done = True
                gone.set()
            return message

        child = asyncio.get_running_loop().create_task(self.app(scope, app_receive, send))
        try:
            try:
                await asyncio.shield(child)
            except asyncio.CancelledError:
                current = asyncio.current_task()
                if current is None or not current.cancelling():
                    pass  # only the handler was cancelled (its client left): answered below
                else:
                    # this request itself is cancelled (the server's shutdown): stop the handler first
                    child.cancel()
                    await asyncio.wait([child])
                    raise
            if gone.is_set() and child.cancelled():
                raise ClientClosed("the client closed the connection while its request was being served")
            child.result()  # re-raises the handler's own exception, if any
        finally:
            if watcher is not None:
                watcher.cancel()

    @staticmethod
    async def _send_error(
        send: Send, status: int, code: str, message: str, headers: list[tuple[bytes, bytes]] | None = None
    ) -> None:
        body = json.dumps(error_payload(code, message, None)).encode()
        await send(
            {
                "type": "http.response.start",
                "status": status,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                    *(headers or []),
                ],
            }
        )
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
            "request_id": state.get("request_id"),
            "method": method,
            "route": route,
            "path": scope.get("path"),
            "status": code,
            "duration_ms": round(seconds * 1e3, 2),
        }
        if err:
            extra["error_code"] = err
        for key in ("timings_ms", "profile", "solver", "pairs", "batch_size"):
            if key in state:
                extra[key] = state[key]
        access_log.info("request", extra=extra)
