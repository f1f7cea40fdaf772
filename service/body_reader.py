"""Reading a request body on the service's terms: a deadline, a minimum rate, a price.

``body_chunks`` yields the body as it arrives from the ASGI ``receive`` and stops it:

- with 408 ``body_timeout`` when the whole body has not arrived ``body_timeout_s``
  after reading began, or when it arrives slower than ``body_min_rate_bytes_s`` on
  average after a ``GRACE_S`` start (a client that trickles a body one byte a second
  is cut after about two seconds). The answer closes the connection: the rest of the
  body is never read;
- with 503 ``over_capacity`` when a body without Content-Length (chunked) no longer
  fits the memory budget (a declared body was paid for at admission);
- with ``ClientClosed`` when the client disconnects mid-body (logged and counted as a
  client close, 499, not as a server error).

The byte limit (413) is enforced one level out, by ``RequestContextMiddleware``.
"""

from __future__ import annotations

import asyncio
from typing import AsyncIterator

from starlette.requests import Request

from .admission import declared_length, over_capacity
from .budget import Reservation, body_cost
from .errors import ApiError
from .settings import Settings

__all__ = ["ClientClosed", "GRACE_S", "body_chunks", "read_body"]

#: seconds a body may take to start flowing before the minimum rate applies
GRACE_S = 2.0


class ClientClosed(Exception):
    """The client closed the connection before its answer was ready (HTTP 499 in the logs)."""


def _too_slow(message: str) -> ApiError:
    return ApiError(408, "body_timeout", message, None, {"Connection": "close"})


async def body_chunks(
    request: Request, settings: Settings, reservation: Reservation, retry_after_s: int = 1
) -> AsyncIterator[bytes]:
    """The body's chunks as they arrive, within the deadline and the rate (see module).

    Raises:
        ApiError: 408 ``body_timeout``; 503 ``over_capacity`` (chunked body over budget).
        ClientClosed: the client disconnected mid-body.
    """
    loop = asyncio.get_running_loop()
    start = loop.time()
    deadline = start + settings.body_timeout_s
    rate = settings.body_min_rate_bytes_s
    charge = declared_length(request) is None
    got = 0
    while True:
        limit = deadline
        if rate > 0:
            limit = min(limit, start + GRACE_S + (got + 1) / rate)
        try:
            async with asyncio.timeout_at(limit):
                message = await request.receive()
        except TimeoutError:
            elapsed = loop.time() - start
            if limit >= deadline:
                raise _too_slow(
                    f"the request body did not arrive within {settings.body_timeout_s:g} s "
                    f"({got} bytes came); send it in one go"
                ) from None
            raise _too_slow(
                f"the request body arrives too slowly: {got} bytes in {elapsed:.1f} s, under the "
                f"minimum of {rate} bytes/s"
            ) from None
        if message["type"] == "http.disconnect":
            raise ClientClosed(f"the client closed the connection after {got} bytes of its body")
        chunk = message.get("body", b"")
        got += len(chunk)
        if charge and not reservation.grow_to(body_cost(got)):
            raise over_capacity(f"a body of more than {got} bytes", retry_after_s)
        if chunk:
            yield chunk
        if not message.get("more_body", False):
            return


async def read_body(request: Request, settings: Settings, reservation: Reservation, retry_after_s: int = 1) -> bytes:
    """The whole body (as ``body_chunks``), joined once."""
    return b"".join([chunk async for chunk in body_chunks(request, settings, reservation, retry_after_s)])
