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
- **Results are typed.** ``RegistrationResponse`` holds numpy arrays and plain fields;
  errors are the small tree of ``service.client_errors``.

The module imports ``zstandard`` / ``lz4`` only when that compression is used.
"""

from __future__ import annotations

import asyncio
import email.utils
import json
import logging
import math
import os
import random
import time
import uuid
from dataclasses import dataclass, field
from datetime import timezone
from typing import Any, Awaitable, Callable, Iterable, Literal, Mapping, Sequence, Union

import httpx
import numpy as np

from model.geometry.pointio import read_points
from model.geometry.preprocess import as_points, clean_points
from model.geometry.transforms import matrix_to_quaternion, rotation_angle_deg, transform_points

from .codecs import decode_point_array, encode_point_array
from .client_errors import (
    AuthenticationError,
    EquiGSPRError,
    OverloadedError,
    RequestError,
    ServerError,
    TransportError,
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

Compression = Literal["zstd", "lz4", "none"]
DType = Literal["float32", "float16"]
COMPRESSIONS: tuple[str, ...] = ("zstd", "lz4", "none")
DTYPES: dict[str, str] = {"float32": "<f4", "float16": "<f2"}
#: A cloud: an (n, 3) array (or nested lists), a file path (.ply, .pcd, .npy, KITTI .bin)
#: or the bytes of such a file.
PointsLike = Union[np.ndarray, str, os.PathLike, bytes, bytearray, memoryview, Sequence[Sequence[float]]]


# ----------------------------------------------------------------------------------
# Point arrays (the contract's PointArray)
# ----------------------------------------------------------------------------------


def load_points(points: PointsLike) -> np.ndarray:
    """An (n, 3) float32 array from an array, a file path or a file's bytes (``read_points``)."""
    if isinstance(points, (str, os.PathLike, bytes, bytearray, memoryview)):
        return read_points(points)
    return as_points(points)


def encode_points(
    points: PointsLike,
    *,
    dtype: DType = "float32",
    compression: Compression = "zstd",
    origin: Sequence[float] | np.ndarray | None = None,
    drop_invalid: bool = True,
    level: int | None = None,
) -> dict[str, Any]:
    """A cloud as the contract's ``PointArray`` dict (ready for ``json.dumps``).

    ``float16`` halves the payload; its rounding error is up to ``|x| * 2**-11`` (0.5 mm
    at 1 m, 3 cm at 64 m), and a coordinate beyond +-65504 m is a ValueError rather than
    a silent Inf. ``drop_invalid`` removes NaN / Inf rows and exact (0, 0, 0) rows (see
    the module doc). ``origin`` is the sensor position in the cloud's frame.
    """
    if dtype not in DTYPES:
        raise ValueError(f"unknown dtype {dtype!r}; expected one of {list(DTYPES)}")
    if compression not in COMPRESSIONS:
        raise ValueError(f"unknown compression {compression!r}; expected one of {list(COMPRESSIONS)}")
    arr = load_points(points)
    if drop_invalid:
        arr = clean_points(arr)
    with np.errstate(over="ignore"):  # checked just below, with a message that says what to do
        wire = np.ascontiguousarray(arr, dtype=DTYPES[dtype])
    if dtype == "float16" and not np.isfinite(wire).all() and np.isfinite(arr).all():
        raise ValueError("coordinates beyond the float16 range (|x| > 65504); send float32")
    o = None
    if origin is not None:
        o = np.asarray(origin, dtype=np.float64).reshape(-1)
        if o.shape != (3,) or not np.isfinite(o).all():
            raise ValueError(f"origin must be three finite numbers, got {origin!r}")
    return encode_point_array(wire, dtype, compression, None if o is None else o.tolist(), level)


def decode_points(obj: Mapping[str, Any]) -> np.ndarray:
    """The (n, 3) float32 array of a ``PointArray`` dict (inverse of ``encode_points``).

    The service's own bounded decoder (``service.codecs.decode_point_array``); raises
    ``CodecError`` (a ValueError).
    """
    return decode_point_array(obj["data"], int(obj["count"]), obj.get("dtype", "float32"),
                              obj.get("compression", "none"))


# ----------------------------------------------------------------------------------
# Retries
# ----------------------------------------------------------------------------------


def parse_retry_after(value: str | None, now: float | None = None) -> float | None:
    """Seconds from a ``Retry-After`` header: delta-seconds (also fractional) or an HTTP
    date; None when absent or unreadable. Negative values become 0."""
    if value is None:
        return None
    value = value.strip()
    try:
        seconds = float(value)
    except ValueError:
        try:
            when = email.utils.parsedate_to_datetime(value)
        except (TypeError, ValueError):
            return None
        if when.tzinfo is None:
            when = when.replace(tzinfo=timezone.utc)
        seconds = when.timestamp() - (time.time() if now is None else now)
    if not math.isfinite(seconds):
        return None
    return max(0.0, seconds)


# Transport failures where the request certainly did not complete on the server, or
# where repeating it is harmless (registration is idempotent).
_RETRIED_EXCEPTIONS: tuple[type[Exception], ...] = (
    httpx.ConnectError, httpx.ConnectTimeout, httpx.PoolTimeout, httpx.WriteTimeout,
    httpx.WriteError, httpx.ReadError, httpx.RemoteProtocolError,
)


@dataclass(frozen=True)
class RetryPolicy:
    """Bounded retries with exponential backoff and jitter.

    Attempt k (1-based) that failed waits ``b = min(backoff_max, backoff_base * 2**(k-1))``
    scaled by a random factor in ``[1 - jitter, 1]`` (so clients that failed together do
    not come back together). When the answer carried ``Retry-After: r``, the wait is
    ``min(r, max_retry_after) + U(0, jitter * b)``: never earlier than the server asked,
    and never longer than ``max_retry_after`` plus the jitter, so a bogus header cannot
    stall the caller. ``max_attempts`` counts the first request (1 disables retries).
    """

    max_attempts: int = 4
    backoff_base: float = 0.25  # s
    backoff_max: float = 8.0  # s
    jitter: float = 0.5  # fraction of the backoff that is randomised
    max_retry_after: float = 30.0  # s, cap on a server's Retry-After
    retry_statuses: frozenset[int] = frozenset({502, 503, 504})
    retry_read_timeouts: bool = False

    def __post_init__(self) -> None:
        if self.max_attempts < 1:
            raise ValueError("max_attempts must be at least 1")
        if not 0.0 <= self.jitter <= 1.0:
            raise ValueError("jitter must be in [0, 1]")

    def backoff(self, attempt: int) -> float:
        """The un-jittered backoff after failed attempt ``attempt`` (1-based)."""
        return min(self.backoff_max, self.backoff_base * 2.0 ** (attempt - 1))

    def delay(self, attempt: int, retry_after: float | None = None, rng: random.Random | None = None) -> float:
        """Seconds to wait after failed attempt ``attempt`` (see the class doc)."""
        u = (rng or random).random()
        b = self.backoff(attempt)
        if retry_after is not None:
            return min(retry_after, self.max_retry_after) + self.jitter * b * u
        return b * (1.0 - self.jitter * u)

    def retries_exception(self, exc: Exception) -> bool:
        if isinstance(exc, httpx.ReadTimeout):
            return self.retry_read_timeouts
        return isinstance(exc, _RETRIED_EXCEPTIONS)


def _as_policy(retry: RetryPolicy | int | None) -> RetryPolicy:
    if retry is None:
        return RetryPolicy()
    if isinstance(retry, RetryPolicy):
        return retry
    return RetryPolicy(max_attempts=max(1, int(retry)))


# ----------------------------------------------------------------------------------
# The typed result
# ----------------------------------------------------------------------------------

_KNOWN_FIELDS = {
    "T_target_source", "rotation_wxyz", "translation", "fitness", "inlier_rmse", "solver",
    "refined", "model", "timings_ms", "profile", "request_id",
}


def _float(v: Any) -> float:
    return float("nan") if v is None else float(v)


def _json_float(v: float) -> float | None:
    return v if math.isfinite(v) else None


@dataclass(eq=False, repr=False)
class RegistrationResponse:
    """One registration result, as the service (or ``LocalRegistrar``) returns it.

    ``T_target_source`` (4, 4) float64 maps source points into the target frame
    (``y = R x + t``); ``rotation_wxyz`` is its unit quaternion (Hamilton, w >= 0) and
    ``translation`` its t. ``fitness`` is the share of source points with a target point
    within the profile's tau after alignment, ``inlier_rmse`` their RMSE in metres: the
    confidence to reject a bad match with. ``model`` names the network and the execution
    provider; ``timings_ms`` are the service's stage times. ``extra`` keeps any response
    field this client does not know, so a newer service loses nothing.
    """

    T_target_source: np.ndarray
    rotation_wxyz: np.ndarray
    translation: np.ndarray
    fitness: float
    inlier_rmse: float
    solver: str
    refined: bool
    model: dict[str, Any] = field(default_factory=dict)
    timings_ms: dict[str, float] = field(default_factory=dict)
    request_id: str | None = None
    profile: str | None = None
    attempts: int = 1
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_json(cls, body: Mapping[str, Any], request_id: str | None = None, attempts: int = 1) -> RegistrationResponse:
        """Parse a response body; ValueError if it is not a registration result."""
        if not isinstance(body, Mapping) or "T_target_source" not in body:
            raise ValueError("response has no T_target_source")
        T = np.asarray(body["T_target_source"], dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"T_target_source must be a finite 4x4 matrix, got shape {T.shape}")
        q = body.get("rotation_wxyz")
        q = matrix_to_quaternion(T[:3, :3]) if q is None else np.asarray(q, dtype=np.float64)
        t = body.get("translation")
        t = T[:3, 3].copy() if t is None else np.asarray(t, dtype=np.float64)
        return cls(
            T_target_source=T, rotation_wxyz=q, translation=t,
            fitness=_float(body.get("fitness")),
            # null when no source point had a target point within tau
            inlier_rmse=_float(body.get("inlier_rmse")),
            solver=str(body.get("solver", "")), refined=bool(body.get("refined", False)),
            model=dict(body.get("model") or {}),
            timings_ms={str(k): float(v) for k, v in (body.get("timings_ms") or {}).items()},
            request_id=body.get("request_id") or request_id, profile=body.get("profile"),
            attempts=attempts,
            extra={k: v for k, v in body.items() if k not in _KNOWN_FIELDS},
        )

    @property
    def rotation_deg(self) -> float:
        """Rotation angle of the transform, degrees."""
        return float(rotation_angle_deg(self.T_target_source[:3, :3]))

    def transform(self, source_points: np.ndarray) -> np.ndarray:
        """Source points mapped into the target frame."""
        return transform_points(self.T_target_source, source_points)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict with the response's field names (what ``--json`` prints)."""
        out: dict[str, Any] = {
            "T_target_source": self.T_target_source.tolist(),
            "rotation_wxyz": np.asarray(self.rotation_wxyz).tolist(),
            "translation": np.asarray(self.translation).tolist(),
            # NaN is not JSON: an unknown value goes out as null, as the service sends it
            "fitness": _json_float(self.fitness), "inlier_rmse": _json_float(self.inlier_rmse), "solver": self.solver,
            "refined": self.refined, "model": self.model, "timings_ms": self.timings_ms,
            "request_id": self.request_id,
        }
        if self.profile is not None:
            out["profile"] = self.profile
        out.update(self.extra)
        return out

    def __repr__(self) -> str:
        t = np.asarray(self.translation)
        total = self.timings_ms.get("total", float("nan"))
        model = self.model.get("version") or self.model.get("name") or "?"
        return (
            f"RegistrationResponse(solver={self.solver}{'+icp' if self.refined else ''}, "
            f"fitness={self.fitness:.3f}, inlier_rmse={self.inlier_rmse:.4f} m, "
            f"rotation={self.rotation_deg:.2f} deg, translation=[{t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}] m, "
            f"model={model}, total={total:.1f} ms, request_id={self.request_id})"
        )


# ----------------------------------------------------------------------------------
# Shared request / response handling (sync and async clients)
# ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Encoding:
    dtype: str
    compression: str


def _register_body(
    source: PointsLike, target: PointsLike, profile: str, refine: bool, solver: str | None,
    source_origin: Any, target_origin: Any, enc: _Encoding,
) -> dict[str, Any]:
    body: dict[str, Any] = {
        "source": encode_points(source, dtype=enc.dtype, compression=enc.compression, origin=source_origin),  # type: ignore[arg-type]
        "target": encode_points(target, dtype=enc.dtype, compression=enc.compression, origin=target_origin),  # type: ignore[arg-type]
        "profile": profile,
        "refine": bool(refine),
    }
    if solver is not None:  # omitted rather than null: the service picks its default
        body["solver"] = solver
    return body


def _pair_body(item: Any, profile: str, refine: bool, solver: str | None, enc: _Encoding) -> dict[str, Any]:
    """One pair of ``register_batch``: (source, target) or a dict with register()'s names."""
    if isinstance(item, Mapping):
        return _register_body(
            item["source"], item["target"], item.get("profile", profile), item.get("refine", refine),
            item.get("solver", solver), item.get("source_origin"), item.get("target_origin"), enc,
        )
    src, tgt = item
    return _register_body(src, tgt, profile, refine, solver, None, None, enc)


def _dumps(body: Any) -> bytes:
    # serialised once, so a retry re-sends the same bytes without re-encoding the clouds
    return json.dumps(body, separators=(",", ":"), allow_nan=False).encode("utf-8")


def _error_fields(body: Any, fallback: str) -> tuple[str | None, str, str | None]:
    """(code, message, field) from the contract's {"error": {...}} (or FastAPI's {"detail"})."""
    if isinstance(body, Mapping):
        err = body.get("error")
        if isinstance(err, Mapping):
            return err.get("code"), str(err.get("message") or fallback), err.get("field")
        if "detail" in body:  # a route the service did not wrap (404, 405, a validator)
            return None, str(body["detail"]), None
    if isinstance(body, str) and body.strip():
        return None, body.strip()[:300], None
    return None, fallback, None


def _read_body(resp: httpx.Response) -> Any:
    try:
        return resp.json()
    except (ValueError, UnicodeDecodeError):
        return resp.text


def _error_from_response(resp: httpx.Response, attempts: int, request_id: str | None, retry_after: float | None = None) -> EquiGSPRError:
    status = resp.status_code
    body = _read_body(resp)
    code, message, fld = _error_fields(body, f"HTTP {status} {resp.reason_phrase}".strip())
    kw = dict(status=status, code=code or f"http_{status}", field=fld, attempts=attempts,
              request_id=resp.headers.get("x-request-id") or request_id, body=body)
    if status in (401, 403):
        return AuthenticationError(message, **kw)
    if status == 503:
        return OverloadedError(message, retry_after=retry_after, **kw)
    if 400 <= status < 500:
        return RequestError(message, **kw)
    return ServerError(message, **kw)


def _ok_json(resp: httpx.Response, attempts: int, request_id: str | None) -> Any:
    try:
        return resp.json()
    except (ValueError, UnicodeDecodeError):
        raise ServerError(f"the service answered {resp.status_code} with a body that is not JSON",
                          status=resp.status_code, code="bad_response", attempts=attempts,
                          request_id=request_id, body=resp.text[:300]) from None


def _parse_register(resp: httpx.Response, attempts: int, request_id: str | None) -> RegistrationResponse:
    body = _ok_json(resp, attempts, request_id)
    rid = resp.headers.get("x-request-id") or request_id
    try:
        return RegistrationResponse.from_json(body, request_id=rid, attempts=attempts)
    except (ValueError, TypeError) as exc:
        raise ServerError(f"malformed registration response: {exc}", status=resp.status_code,
                          code="bad_response", attempts=attempts, request_id=rid, body=body) from None


def _parse_batch(resp: httpx.Response, attempts: int, request_id: str | None, n: int) -> list[RegistrationResponse | EquiGSPRError]:
    """Results of /register/batch in request order: a response per pair, or the pair's
    error as an exception *instance* (not raised), so one bad pair loses no others.
    Accepts ``{"results": [...]}`` (also "responses" / "pairs") or a bare list."""
    body = _ok_json(resp, attempts, request_id)
    rid = resp.headers.get("x-request-id") or request_id
    items = body
    if isinstance(body, Mapping):
        items = next((body[k] for k in ("results", "responses", "pairs") if isinstance(body.get(k), list)), None)
    if not isinstance(items, list) or len(items) != n:
        raise ServerError(f"malformed batch response: expected a list of {n} results", status=resp.status_code,
                          code="bad_response", attempts=attempts, request_id=rid, body=body)
    out: list[RegistrationResponse | EquiGSPRError] = []
    for k, item in enumerate(items):
        # the service's items are {"status": 200, "result": {...}} or {"status": 4xx, "error": {...}}
        if isinstance(item, Mapping) and isinstance(item.get("result"), Mapping):
            item = item["result"]
        elif isinstance(item, Mapping) and item.get("error") is not None:
            err = item["error"] if isinstance(item["error"], Mapping) else {"message": str(item["error"])}
            status = item.get("status") or err.get("status")
            cls = ServerError if isinstance(status, int) and status >= 500 else RequestError
            out.append(cls(str(err.get("message") or "pair failed"), status=status, code=err.get("code"),
                           field=err.get("field"), attempts=attempts, request_id=rid, body=item))
            continue
        try:
            out.append(RegistrationResponse.from_json(item, request_id=rid, attempts=attempts))
        except (ValueError, TypeError) as exc:
            out.append(ServerError(f"malformed result {k}: {exc}", status=resp.status_code, code="bad_response",
                                   attempts=attempts, request_id=rid, body=item))
    return out


def _headers(api_key: str | None, extra: Mapping[str, str] | None) -> dict[str, str]:
    h = {"User-Agent": f"equigspr-client/{__version__}", "Accept": "application/json"}
    if api_key:
        h["Authorization"] = f"Bearer {api_key}"
    h.update(extra or {})
    return h


class _Config:
    """What both clients share: the encoding, the retry policy and the route names."""

    def __init__(
        self, url: str, api_key: str | None, timeout: httpx.Timeout | float, retry: RetryPolicy | int | None,
        compression: str, dtype: str, api_prefix: str, seed: int | None,
    ) -> None:
        if compression not in COMPRESSIONS:
            raise ValueError(f"unknown compression {compression!r}; expected one of {list(COMPRESSIONS)}")
        if dtype not in DTYPES:
            raise ValueError(f"unknown dtype {dtype!r}; expected one of {list(DTYPES)}")
        self.url = url.rstrip("/")
        self.timeout = timeout if isinstance(timeout, httpx.Timeout) else httpx.Timeout(timeout)
        self.retry = _as_policy(retry)
        self.encoding = _Encoding(dtype, compression)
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
            log.info("%s; retrying in %.2f s (attempt %d of %d)", type(exc).__name__, delay, attempt + 1, self.retry.max_attempts)
            return delay
        assert resp is not None
        if resp.status_code not in self.retry.retry_statuses:
            return None
        delay = self.retry.delay(attempt, parse_retry_after(resp.headers.get("retry-after")), self._rng)
        log.info("HTTP %d; retrying in %.2f s (attempt %d of %d)", resp.status_code, delay, attempt + 1, self.retry.max_attempts)
        return delay

    def _transport_error(self, exc: Exception, attempts: int, request_id: str) -> TransportError:
        what = "timed out" if isinstance(exc, httpx.TimeoutException) else "failed"
        return TransportError(f"request to {self.url} {what}: {type(exc).__name__}: {exc}",
                              code=type(exc).__name__, attempts=attempts, request_id=request_id)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.url!r}, compression={self.encoding.compression}, dtype={self.encoding.dtype})"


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
            base_url=self.url, timeout=self.timeout, transport=transport, headers=_headers(api_key, headers),
            limits=limits or httpx.Limits(max_connections=10, max_keepalive_connections=10), verify=verify,
        )

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _send(self, method: str, path: str, content: bytes | None = None, retry: bool = True) -> tuple[httpx.Response, int, str]:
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
                raise _error_from_response(resp, attempt, rid, parse_retry_after(resp.headers.get("retry-after")))
            resp.close()
            self._sleep(delay)

    def register(
        self,
        source: PointsLike,
        target: PointsLike,
        profile: str = "indoor",
        refine: bool = True,
        solver: str | None = None,
        source_origin: Sequence[float] | np.ndarray | None = None,
        target_origin: Sequence[float] | np.ndarray | None = None,
    ) -> RegistrationResponse:
        """Register ``source`` to ``target`` (arrays (n, 3), file paths or file bytes)."""
        body = _register_body(source, target, profile, refine, solver, source_origin, target_origin, self.encoding)
        resp, attempts, rid = self._send("POST", self._route("register"), _dumps(body))
        return _parse_register(resp, attempts, rid)

    def register_batch(
        self,
        pairs: Iterable[Any],
        profile: str = "indoor",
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
        bodies = [_pair_body(p, profile, refine, solver, self.encoding) for p in pairs]
        resp, attempts, rid = self._send("POST", self._route("register/batch"), _dumps({"pairs": bodies}))
        return _parse_batch(resp, attempts, rid, len(bodies))

    def health(self) -> dict[str, Any]:
        """``GET /healthz``: the service is alive (raises if it is not reachable)."""
        resp, attempts, rid = self._send("GET", "/healthz")
        body = _read_body(resp)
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
        return _ok_json(resp, attempts, rid)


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
            base_url=self.url, timeout=self.timeout, transport=transport, headers=_headers(api_key, headers),
            limits=limits or httpx.Limits(max_connections=100, max_keepalive_connections=20), verify=verify,
        )

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def _send(self, method: str, path: str, content: bytes | None = None, retry: bool = True) -> tuple[httpx.Response, int, str]:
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
                raise _error_from_response(resp, attempt, rid, parse_retry_after(resp.headers.get("retry-after")))
            await resp.aclose()
            await self._sleep(delay)

    async def register(
        self,
        source: PointsLike,
        target: PointsLike,
        profile: str = "indoor",
        refine: bool = True,
        solver: str | None = None,
        source_origin: Sequence[float] | np.ndarray | None = None,
        target_origin: Sequence[float] | np.ndarray | None = None,
    ) -> RegistrationResponse:
        """See ``Client.register``."""
        content = await asyncio.to_thread(lambda: _dumps(_register_body(
            source, target, profile, refine, solver, source_origin, target_origin, self.encoding)))
        resp, attempts, rid = await self._send("POST", self._route("register"), content)
        return _parse_register(resp, attempts, rid)

    async def register_batch(
        self,
        pairs: Iterable[Any],
        profile: str = "indoor",
        refine: bool = True,
        solver: str | None = None,
    ) -> list[RegistrationResponse | EquiGSPRError]:
        """See ``Client.register_batch``."""
        items = list(pairs)
        content = await asyncio.to_thread(lambda: _dumps(
            {"pairs": [_pair_body(p, profile, refine, solver, self.encoding) for p in items]}))
        resp, attempts, rid = await self._send("POST", self._route("register/batch"), content)
        return _parse_batch(resp, attempts, rid, len(items))

    async def health(self) -> dict[str, Any]:
        resp, attempts, rid = await self._send("GET", "/healthz")
        body = _read_body(resp)
        return body if isinstance(body, dict) else {"status": str(body)}

    async def ready(self) -> bool:
        try:
            await self._send("GET", "/readyz", retry=False)
            return True
        except ServerError:
            return False

    async def models(self) -> Any:
        resp, attempts, rid = await self._send("GET", self._route("models"))
        return _ok_json(resp, attempts, rid)
