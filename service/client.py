"""Python HTTP client of the Equi-GSPR registration service (httpx, no torch).

    >>> from service.client import Client
    >>> with Client("http://127.0.0.1:8000") as c:
    ...     r = c.register("scan_1.ply", "scan_0.ply", profile="indoor")
    >>> r.T_target_source            # (4, 4) float64, maps source points into the target frame

``AsyncClient`` has the same methods as coroutines, for many requests in flight.

Design, and why:

- **Timeouts are explicit.** Every request runs under an ``httpx.Timeout`` with separate
  connect / read / write / pool limits (``DEFAULT_TIMEOUT``); none is infinite, so a
  dead service never hangs a batch job.
- **Retries are bounded.** ``RetryPolicy`` retries connection errors, connect / write /
  pool timeouts and the "come back later" statuses (502, 503, 504) with exponential
  backoff and jitter, and honours ``Retry-After``. A registration is a pure function of
  its input, so re-sending a POST is safe. 4xx answers are never retried: the same
  request would fail the same way. Read timeouts are not retried by default: the
  service may still be working on the request, and repeating it doubles the load on a
  service that is already slow.
- **Payloads are compact.** Clouds go as little-endian row-major float32 (float16 on
  request), zstd-compressed by default (lz4 or none selectable), base64 in JSON, exactly
  the ``PointArray`` of the HTTP contract (docs/client.md, ../shared/DESIGN.md). Rows
  with NaN / Inf and exact (0, 0, 0) rows are dropped before sending: the contract
  rejects non-finite values, and the service's preprocessing (``clean_points``) drops
  both kinds anyway, so the result is the same and the payload smaller.
- **Map coordinates are re-centred.** A pair more than 10 km from the origin (UTM,
  state plane: LAS / LAZ surveys) is shifted near it in float64 before it becomes
  float32, and the pose is shifted back (``client_points.shared_offset``), so such a
  pair keeps its millimetres and stays inside the service's coordinate limit.
- **Results are typed.** ``RegistrationResponse`` holds numpy arrays and plain fields;
  errors are the small tree of ``service.client_errors``.

Beside this module: ``client_points`` (loading and the ``PointArray`` codec),
``client_retry`` (``RetryPolicy``), ``client_response`` (``RegistrationResponse``),
``client_errors``; the command-line tools are ``client_cli`` and the modules it names.
"""

from __future__ import annotations

import asyncio
import logging
import random
import time
import uuid
from typing import Any, Awaitable, Callable, Iterable, Mapping, Sequence

import httpx
import numpy as np

from .client_errors import (
    AuthenticationError,
    EquiGSPRError,
    OverloadedError,
    RequestError,
    ServerError,
    TransportError,
)
from .client_points import (
    COMPRESSIONS,
    DTYPES,
    Compression,
    DType,
    PointsLike,
    decode_points,
    encode_points,
    load_points,
)
from .client_response import RegistrationResponse
from .client_retry import RetryPolicy, as_policy, parse_retry_after
from .client_wire import (
    Encoding,
    batch_moved_back,
    dumps,
    error_from_response,
    moved_back,
    ok_json,
    pair_bodies,
    parse_batch,
    parse_register,
    read_body,
    register_body,
)

__all__ = [
    "Client",
    "AsyncClient",
    "RegistrationResponse",
    "RetryPolicy",
    "DEFAULT_TIMEOUT",
    "DEFAULT_URL",
    "encode_points",
    "decode_points",
    "load_points",
    "parse_retry_after",
    "EquiGSPRError",
    "TransportError",
    "ServerError",
    "OverloadedError",
    "RequestError",
    "AuthenticationError",
]

log = logging.getLogger("equigspr.client")

__version__ = "0.1.0"
DEFAULT_URL = "http://127.0.0.1:8000"
#: connect: a healthy service accepts in milliseconds, so 5 s means it is down or
#: unreachable; read: one registration takes about a second on CPU, a batch request
#: or a queue behind a busy replica can take tens of seconds; write: a 300k-point cloud
#: is about 3 MB before compression; pool: waiting for a free connection of our own pool.
DEFAULT_TIMEOUT = httpx.Timeout(connect=5.0, read=60.0, write=30.0, pool=30.0)


def _headers(api_key: str | None, extra: Mapping[str, str] | None) -> dict[str, str]:
    h = {"User-Agent": f"equigspr-client/{__version__}", "Accept": "application/json"}
    if api_key:
        h["Authorization"] = f"Bearer {api_key}"
    h.update(extra or {})
    return h


class _Config:
    """What both clients share: the encoding, the retry policy and the route names."""

    def __init__(
        self,
        url: str,
        api_key: str | None,
        timeout: httpx.Timeout | float,
        retry: RetryPolicy | int | None,
        compression: str,
        dtype: str,
        api_prefix: str,
        seed: int | None,
    ) -> None:
        if compression not in COMPRESSIONS:
            raise ValueError(f"unknown compression {compression!r}; expected one of {list(COMPRESSIONS)}")
        if dtype not in DTYPES:
            raise ValueError(f"unknown dtype {dtype!r}; expected one of {list(DTYPES)}")
        self.url = url.rstrip("/")
        self.timeout = timeout if isinstance(timeout, httpx.Timeout) else httpx.Timeout(timeout)
        self.retry = as_policy(retry)
        self.encoding = Encoding(dtype, compression)
        self.prefix = "/" + api_prefix.strip("/") if api_prefix.strip("/") else ""
        self._api_key = api_key
        self._rng = random.Random(seed)

    def _route(self, name: str) -> str:
        return f"{self.prefix}/{name}"

    def _retry_decision(self, attempt: int, resp: httpx.Response | None, exc: Exception | None) -> float | None:
        """Seconds to wait before the next attempt, or None to stop retrying."""
        if attempt >= self.retry.max_attempts:
            return None
        if exc is not None:
            if not self.retry.retries_exception(exc):
                return None
            delay = self.retry.delay(attempt, None, self._rng)
            log.info(
                "%s; retrying in %.2f s (attempt %d of %d)",
                type(exc).__name__,
                delay,
                attempt + 1,
                self.retry.max_attempts,
            )
            return delay
        assert resp is not None
        if resp.status_code not in self.retry.retry_statuses:
            return None
        delay = self.retry.delay(attempt, parse_retry_after(resp.headers.get("retry-after")), self._rng)
        log.info(
            "HTTP %d; retrying in %.2f s (attempt %d of %d)",
            resp.status_code,
            delay,
            attempt + 1,
            self.retry.max_attempts,
        )
        return delay

    def _transport_error(self, exc: Exception, attempts: int, request_id: str) -> TransportError:
        what = "timed out" if isinstance(exc, httpx.TimeoutException) else "failed"
        return TransportError(
            f"request to {self.url} {what}: {type(exc).__name__}: {exc}",
            code=type(exc).__name__,
            attempts=attempts,
            request_id=request_id,
        )

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}({self.url!r}, compression={self.encoding.compression}, dtype={self.encoding.dtype})"
        )


# ----------------------------------------------------------------------------------
# Clients
# ----------------------------------------------------------------------------------


class Client(_Config):
    """Synchronous client. Use as a context manager (or call ``close()``).

    ``url``: the service's base URL. ``api_key``: sent as ``Authorization: Bearer``.
    ``timeout``: an ``httpx.Timeout`` or one number for all four limits.
    ``retry``: a ``RetryPolicy``, or an int (max attempts; 1 disables retries).
    ``compression`` / ``dtype``: the wire encoding of the clouds. ``transport``: an httpx
    transport (``httpx.MockTransport``, ``httpx.WSGITransport``; tests use these).
    ``seed`` fixes the jitter's random numbers (tests).
    """

    def __init__(
        self,
        url: str = DEFAULT_URL,
        *,
        api_key: str | None = None,
        timeout: httpx.Timeout | float = DEFAULT_TIMEOUT,
        retry: RetryPolicy | int | None = None,
        compression: Compression = "zstd",
        dtype: DType = "float32",
        transport: httpx.BaseTransport | None = None,
        limits: httpx.Limits | None = None,
        headers: Mapping[str, str] | None = None,
        verify: bool | str = True,
        api_prefix: str = "/v1",
        seed: int | None = None,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        super().__init__(url, api_key, timeout, retry, compression, dtype, api_prefix, seed)
        self._sleep = sleep
        self._http = httpx.Client(
            base_url=self.url,
            timeout=self.timeout,
            transport=transport,
            headers=_headers(api_key, headers),
            limits=limits or httpx.Limits(max_connections=10, max_keepalive_connections=10),
            verify=verify,
        )

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _send(
        self, method: str, path: str, content: bytes | None = None, retry: bool = True
    ) -> tuple[httpx.Response, int, str]:
        """Send with retries; returns (final response, attempts, request id); raises
        TransportError when no answer came back, the mapped error for a non-2xx answer."""
        rid = uuid.uuid4().hex  # one id for all attempts, so the service's logs show the retries
        headers = {"X-Request-ID": rid}
        if content is not None:
            headers["Content-Type"] = "application/json"
        attempt = 0
        while True:
            attempt += 1
            try:
                resp = self._http.request(method, path, content=content, headers=headers)
            except httpx.TransportError as exc:
                delay = self._retry_decision(attempt, None, exc) if retry else None
                if delay is None:
                    raise self._transport_error(exc, attempt, rid) from exc
                self._sleep(delay)
                continue
            if resp.is_success:
                return resp, attempt, rid
            delay = self._retry_decision(attempt, resp, None) if retry else None
            if delay is None:
                raise error_from_response(resp, attempt, rid, parse_retry_after(resp.headers.get("retry-after")))
            resp.close()
            self._sleep(delay)

    def register(
        self,
        source: PointsLike,
        target: PointsLike,
        profile: str | None = None,
        refine: bool = True,
        solver: str | None = None,
        source_origin: Sequence[float] | np.ndarray | None = None,
        target_origin: Sequence[float] | np.ndarray | None = None,
        initial_guess: Sequence[Sequence[float]] | np.ndarray | None = None,
        max_deviation_deg: float | None = None,
        max_deviation_m: float | None = None,
        global_search: bool = False,
    ) -> RegistrationResponse:
        """Register ``source`` to ``target`` (arrays (n, 3), file paths or file bytes).

        ``profile`` None: the service infers it from the clouds (the response says which).

        ``initial_guess`` (4x4 ``T_target_source``) and its gate (``max_deviation_deg``,
        ``max_deviation_m``, ``global_search``): the HTTP contract's fields of those names.
        """
        guess = dict(
            initial_guess=initial_guess,
            max_deviation_deg=max_deviation_deg,
            max_deviation_m=max_deviation_m,
            global_search=global_search,
        )
        body, offset = register_body(
            source, target, profile, refine, solver, source_origin, target_origin, self.encoding, guess
        )
        resp, attempts, rid = self._send("POST", self._route("register"), dumps(body))
        return moved_back(parse_register(resp, attempts, rid), offset)

    def register_batch(
        self,
        pairs: Iterable[Any],
        profile: str | None = None,
        refine: bool = True,
        solver: str | None = None,
    ) -> list[RegistrationResponse | EquiGSPRError]:
        """Register several pairs in one request (``/register/batch``).

        ``pairs``: (source, target) tuples or dicts with ``register()``'s argument names;
        ``profile`` / ``refine`` / ``solver`` are the defaults for pairs that do not say.
        Returns one entry per pair, in order: a ``RegistrationResponse``, or for a pair
        the service rejected, its error as an exception instance (not raised). A failure
        of the whole request raises as ``register()`` does.
        """
        bodies, offsets = pair_bodies(pairs, profile, refine, solver, self.encoding)
        resp, attempts, rid = self._send("POST", self._route("register/batch"), dumps({"pairs": bodies}))
        return batch_moved_back(parse_batch(resp, attempts, rid, len(bodies)), offsets)

    def health(self) -> dict[str, Any]:
        """``GET /healthz``: the service is alive (raises if it is not reachable)."""
        resp, attempts, rid = self._send("GET", "/healthz")
        body = read_body(resp)
        return body if isinstance(body, dict) else {"status": str(body)}

    def ready(self) -> bool:
        """``GET /readyz``: True when the models are loaded and warmed, False while the
        service answers 5xx (loading, warming up). Not retried; a service that cannot be
        reached at all raises ``TransportError`` (that is not "not ready yet")."""
        try:
            self._send("GET", "/readyz", retry=False)
            return True
        except ServerError:
            return False

    def models(self) -> Any:
        """``GET /v1/models``: model metadata and the active execution provider."""
        resp, attempts, rid = self._send("GET", self._route("models"))
        return ok_json(resp, attempts, rid)


class AsyncClient(_Config):
    """The asynchronous twin of ``Client`` (same arguments, coroutine methods).

    Encoding a large cloud (reading the file, compressing) runs in a worker thread so
    that many requests in flight do not stall the event loop.
    """

    def __init__(
        self,
        url: str = DEFAULT_URL,
        *,
        api_key: str | None = None,
        timeout: httpx.Timeout | float = DEFAULT_TIMEOUT,
        retry: RetryPolicy | int | None = None,
        compression: Compression = "zstd",
        dtype: DType = "float32",
        transport: httpx.AsyncBaseTransport | None = None,
        limits: httpx.Limits | None = None,
        headers: Mapping[str, str] | None = None,
        verify: bool | str = True,
        api_prefix: str = "/v1",
        seed: int | None = None,
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
    ) -> None:
        super().__init__(url, api_key, timeout, retry, compression, dtype, api_prefix, seed)
        self._sleep = sleep
        self._http = httpx.AsyncClient(
            base_url=self.url,
            timeout=self.timeout,
            transport=transport,
            headers=_headers(api_key, headers),
            limits=limits or httpx.Limits(max_connections=100, max_keepalive_connections=20),
            verify=verify,
        )

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def _send(
        self, method: str, path: str, content: bytes | None = None, retry: bool = True
    ) -> tuple[httpx.Response, int, str]:
        rid = uuid.uuid4().hex
        headers = {"X-Request-ID": rid}
        if content is not None:
            headers["Content-Type"] = "application/json"
        attempt = 0
        while True:
            attempt += 1
            try:
                resp = await self._http.request(method, path, content=content, headers=headers)
            except httpx.TransportError as exc:
                delay = self._retry_decision(attempt, None, exc) if retry else None
                if delay is None:
                    raise self._transport_error(exc, attempt, rid) from exc
                await self._sleep(delay)
                continue
            if resp.is_success:
                return resp, attempt, rid
            delay = self._retry_decision(attempt, resp, None) if retry else None
            if delay is None:
                raise error_from_response(resp, attempt, rid, parse_retry_after(resp.headers.get("retry-after")))
            await resp.aclose()
            await self._sleep(delay)

    async def register(
        self,
        source: PointsLike,
        target: PointsLike,
        profile: str | None = None,
        refine: bool = True,
        solver: str | None = None,
        source_origin: Sequence[float] | np.ndarray | None = None,
        target_origin: Sequence[float] | np.ndarray | None = None,
        initial_guess: Sequence[Sequence[float]] | np.ndarray | None = None,
        max_deviation_deg: float | None = None,
        max_deviation_m: float | None = None,
        global_search: bool = False,
    ) -> RegistrationResponse:
        """See ``Client.register``."""
        guess = dict(
            initial_guess=initial_guess,
            max_deviation_deg=max_deviation_deg,
            max_deviation_m=max_deviation_m,
            global_search=global_search,
        )

        def encode() -> tuple[bytes, np.ndarray | None]:
            body, offset = register_body(
                source, target, profile, refine, solver, source_origin, target_origin, self.encoding, guess
            )
            return dumps(body), offset

        content, offset = await asyncio.to_thread(encode)
        resp, attempts, rid = await self._send("POST", self._route("register"), content)
        return moved_back(parse_register(resp, attempts, rid), offset)

    async def register_batch(
        self,
        pairs: Iterable[Any],
        profile: str | None = None,
        refine: bool = True,
        solver: str | None = None,
    ) -> list[RegistrationResponse | EquiGSPRError]:
        """See ``Client.register_batch``."""
        items = list(pairs)

        def encode() -> tuple[bytes, list[np.ndarray | None]]:
            bodies, offsets = pair_bodies(items, profile, refine, solver, self.encoding)
            return dumps({"pairs": bodies}), offsets

        content, offsets = await asyncio.to_thread(encode)
        resp, attempts, rid = await self._send("POST", self._route("register/batch"), content)
        return batch_moved_back(parse_batch(resp, attempts, rid, len(items)), offsets)

    async def health(self) -> dict[str, Any]:
        resp, attempts, rid = await self._send("GET", "/healthz")
        body = read_body(resp)
        return body if isinstance(body, dict) else {"status": str(body)}

    async def ready(self) -> bool:
        try:
            await self._send("GET", "/readyz", retry=False)
            return True
        except ServerError:
            return False

    async def models(self) -> Any:
        resp, attempts, rid = await self._send("GET", self._route("models"))
        return ok_json(resp, attempts, rid)
