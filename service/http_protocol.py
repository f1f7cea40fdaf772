"""The HTTP/1.1 protocol ``equigspr serve`` runs: uvicorn's httptools protocol, guarded.

uvicorn bounds neither how long a client may take to send its headers nor how large
they may be, and answers protocol errors in plain text. ``guarded_protocol(settings)``
returns a subclass of ``HttpToolsProtocol`` that adds, per connection:

- a header deadline (``header_timeout_s``): from the connection's start, and from the
  first byte of each later request, to the end of its headers; past it a request that
  has begun gets 408 and the connection is closed (an idle new connection is closed);
- a header size limit (``max_header_bytes``): 431, then close;
- a connection limit (``max_connections``): a request on a connection past it is
  marked (``scope["state"]["over_connection_limit"]``) and answered 503 by
  ``RequestContextMiddleware``, which closes the connection;
- a drain deadline: when the app answered before reading a body (a refusal), uvicorn
  reads and discards the rest to keep the connection; it may take ``body_timeout_s``,
  then the connection is closed. uvicorn's keep-alive timeout waits until the body is
  discarded (armed at the answer, it reset clients that paused while still sending);
- uvicorn's plain-text 400 for a malformed request in the service's JSON error shape.

``server_options(settings)`` is everything ``equigspr serve`` passes to ``uvicorn.run``.
"""

from __future__ import annotations

import asyncio
import json
from typing import Any

from uvicorn.protocols.http.httptools_impl import STATUS_LINE, HttpToolsProtocol

from .schemas import error_payload
from .settings import Settings

__all__ = ["guarded_protocol", "server_options", "raw_error"]


def raw_error(status: int, code: str, message: str) -> bytes:
    """A complete HTTP/1.1 error response in the JSON error shape that closes the connection."""
    body = json.dumps(error_payload(code, message, None)).encode()
    return b"".join(
        [
            STATUS_LINE[status],
            b"content-type: application/json\r\n",
            b"content-length: %d\r\n" % len(body),
            b"connection: close\r\n\r\n",
            body,
        ]
    )


class _GuardedProtocol(HttpToolsProtocol):
    header_timeout_s: float = 10.0
    max_header_bytes: int = 65536
    max_connections: int = 1024
    drain_timeout_s: float = 60.0

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._header_timer: asyncio.TimerHandle | None = None
        self._drain_timer: asyncio.TimerHandle | None = None
        self._in_headers = False
        self._request_begun = False
        self._header_bytes = 0  # bytes received while the headers are not complete
        self._header_size = 0  # the request line's and the headers' own bytes
        self._message_complete = True

    # -- connection ----------------------------------------------------------------
    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._in_headers = True
        self._arm_header_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_timers()
        super().connection_lost(exc)

    def _cancel_timers(self) -> None:
        for timer in (self._header_timer, self._drain_timer):
            if timer is not None:
                timer.cancel()
        self._header_timer = self._drain_timer = None

    # -- headers -------------------------------------------------------------------
    def _arm_header_timer(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
        self._header_timer = self.loop.call_later(self.header_timeout_s, self._headers_too_slow)

    def _headers_too_slow(self) -> None:
        self._header_timer = None
        if self.transport.is_closing():
            return
        if self._request_begun:
            self._refuse(
                408, "header_timeout", f"the request's headers did not arrive within {self.header_timeout_s:g} s"
            )
        else:
            self.transport.close()

    def _refuse(self, status: int, code: str, message: str) -> None:
        self.logger.info("refused at the protocol level: %s", message)
        self.transport.write(raw_error(status, code, message))
        self.transport.close()

    def data_received(self, data: bytes) -> None:
        if self._in_headers:
            self._header_bytes += len(data)
        super().data_received(data)
        if self._in_headers and self._header_bytes > self.max_header_bytes and not self.transport.is_closing():
            self._refuse(
                431, "headers_too_large", f"the request line and headers are over {self.max_header_bytes} bytes"
            )

    def send_400_response(self, msg: str) -> None:
        if self._header_bytes > self.max_header_bytes:  # (on_headers_complete raised for it)
            self._refuse(
                431, "headers_too_large", f"the request line and headers are over {self.max_header_bytes} bytes"
            )
            return
        self.transport.write(raw_error(400, "bad_request", f"malformed HTTP request: {msg}"))
        self.transport.close()

    def on_message_begin(self) -> None:
        super().on_message_begin()
        if self._drain_timer is not None:
            self._drain_timer.cancel()
            self._drain_timer = None
        self._in_headers = True
        self._request_begun = True
        self._message_complete = False
        self._header_bytes = 0
        self._header_size = 0
        self._arm_header_timer()

    def on_url(self, url: bytes) -> None:
        self._header_size += len(url)
        super().on_url(url)

    def on_header(self, name: bytes, value: bytes) -> None:
        self._header_size += len(name) + len(value) + 4
        super().on_header(name, value)

    def on_headers_complete(self) -> None:
        self._in_headers = False
        if self._header_size > self.max_header_bytes:
            # headers that came in one read: stop the parser, send_400_response answers 431
            self._header_bytes = self._header_size
            raise ValueError("request headers over the limit")
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None
        if len(self.connections) > self.max_connections:
            self.scope["state"]["over_connection_limit"] = True
        super().on_headers_complete()

    # -- bodies nobody reads -------------------------------------------------------
    def on_message_complete(self) -> None:
        drained = self._drain_timer is not None
        self._message_complete = True
        self._request_begun = False
        if self._drain_timer is not None:
            self._drain_timer.cancel()
            self._drain_timer = None
        super().on_message_complete()
        if drained and not self.transport.is_closing() and not self.pipeline:
            # the refused body is discarded: the connection is idle now, so it gets the
            # keep-alive timeout that uvicorn armed (too early) when the answer went out
            self._unset_keepalive_if_required()
            self.timeout_keep_alive_task = self.loop.call_later(
                self.timeout_keep_alive, self.timeout_keep_alive_handler
            )

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self._message_complete and not self.transport.is_closing():
            # answered before its body was read: uvicorn discards the rest, for a while.
            # Not its keep-alive timeout meanwhile: a client that pauses longer while
            # still sending would see its connection reset and lose the answer
            self._unset_keepalive_if_required()
            self._drain_timer = self.loop.call_later(self.drain_timeout_s, self._drain_too_slow)

    def _drain_too_slow(self) -> None:
        self._drain_timer = None
        if not self.transport.is_closing():
            self.transport.close()


def guarded_protocol(settings: Settings) -> type[HttpToolsProtocol]:
    """The protocol class for ``uvicorn.Config(http=...)`` with ``settings``' limits."""
    return type(
        "GuardedHttpToolsProtocol",
        (_GuardedProtocol,),
        {
            "header_timeout_s": settings.header_timeout_s,
            "max_header_bytes": settings.max_header_bytes,
            "max_connections": settings.max_connections,
            "drain_timeout_s": settings.body_timeout_s,
        },
    )


def server_options(settings: Settings) -> dict[str, Any]:
    """Keyword arguments of ``uvicorn.run`` / ``uvicorn.Config`` for ``equigspr serve``."""
    return {
        "host": settings.host,
        "port": settings.port,
        "http": guarded_protocol(settings),
        "log_config": None,
        "access_log": False,
        "log_level": settings.log_level.lower(),
        "timeout_graceful_shutdown": settings.shutdown_grace_s,
        # the backlog of connections the kernel holds before accept: past max_connections
        # new ones wait there instead of being refused
        "backlog": min(2048, max(128, settings.max_connections)),
    }
