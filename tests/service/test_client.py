"""The HTTP client (service/client.py) and the in-process registrar (service/local.py).

Two kinds of server:
- ``httpx.MockTransport`` handlers, in-process, for retries, backoff, error mapping and
  the wire encoding (what the client sends is checked byte for byte);
- a real uvicorn on 127.0.0.1 (a free port, started here, stopped at the end) serving a
  small stub FastAPI app that implements the HTTP contract (DESIGN.md) with a known
  answer: the exact centroid-alignment translation of the clouds it decoded, so the
  result checks the whole path (encode, compress, HTTP, decode, parse).
The helpers (stub app, loopback server, reference decoder) are imported by
test_client_cli.py as well.

The last test serves the real service app (service.app.create_app) with the shipped
models and checks that it gives the same transform as LocalRegistrar.
"""

from __future__ import annotations

import asyncio
import base64
import email.utils
import json
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import lz4.frame
import numpy as np
import pytest
import uvicorn
import zstandard
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from model.geometry.preprocess import clean_points
from service.client import (
    AsyncClient,
    Client,
    RegistrationResponse,
    RetryPolicy,
    decode_points,
    encode_points,
    parse_retry_after,
)
from service.client_errors import (
    AuthenticationError,
    EquiGSPRError,
    OverloadedError,
    RequestError,
    ServerError,
    TransportError,
)

REPO = Path(__file__).resolve().parents[2]


# ----------------------------------------------------------------------------------
# A reference decoder (written independently of the client's) and the stub service
# ----------------------------------------------------------------------------------


def wire_decode(obj: dict) -> np.ndarray:
    """Decode a PointArray exactly as the contract says: base64 -> decompress -> LE (n, 3)."""
    raw = base64.b64decode(obj["data"], validate=True)
    comp = obj["compression"]
    if comp == "zstd":
        raw = zstandard.ZstdDecompressor().decompress(raw)
    elif comp == "lz4":
        raw = lz4.frame.decompress(raw)
    elif comp != "none":
        raise ValueError(f"compression {comp!r}")
    dt = {"float32": "<f4", "float16": "<f2"}[obj["dtype"]]
    arr = np.frombuffer(raw, dtype=dt)
    if arr.size != 3 * int(obj["count"]):
        raise ValueError("count does not match the data")
    return arr.reshape(-1, 3)


def centroid_transform(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """What the stub answers: identity rotation, t = mean(target) - mean(source)."""
    T = np.eye(4)
    T[:3, 3] = target.astype(np.float64).mean(axis=0) - source.astype(np.float64).mean(axis=0)
    return T


@dataclass
class StubState:
    """Knobs and records of the stub service (reset by the fixtures between tests)."""

    overload_first: int = 0  # answer this many requests with 503 first
    retry_after: str | None = "0"
    api_key: str | None = None
    delay_s: float = 0.0
    requests: list[dict] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def reset(self) -> None:
        with self.lock:
            self.overload_first, self.retry_after, self.api_key, self.delay_s = 0, "0", None, 0.0
            self.requests.clear()

    @property
    def registered(self) -> list[dict]:
        """The register requests that got a 200 (one entry per pair)."""
        return [r for r in self.requests if r.get("answered") == 200]


def _error(status: int, code: str, message: str, fld: str | None = None, headers: dict | None = None) -> JSONResponse:
    return JSONResponse(
        {"error": {"code": code, "message": message, "field": fld}}, status_code=status, headers=headers
    )


def make_stub_app(state: StubState) -> FastAPI:
    """A minimal service that implements the HTTP contract with a known answer."""
    app = FastAPI()

    def gate(request: Request, rec: dict) -> JSONResponse | None:
        with state.lock:
            state.requests.append(rec)
            if state.api_key is not None:
                if request.headers.get("authorization") != f"Bearer {state.api_key}":
                    rec["answered"] = 401
                    return _error(401, "unauthorized", "missing or wrong API key")
            if state.overload_first > 0:
                state.overload_first -= 1
                rec["answered"] = 503
                headers = {"Retry-After": state.retry_after} if state.retry_after is not None else None
                return _error(503, "overloaded", "queue full", headers=headers)
        return None

    def one(body: dict) -> tuple[dict | None, JSONResponse | None, dict]:
        info: dict[str, Any] = {}
        try:
            src = wire_decode(body["source"])
            tgt = wire_decode(body["target"])
        except Exception as exc:  # noqa: BLE001 - the stub answers every bad input with 400
            return None, _error(400, "bad_point_array", str(exc), "source"), info
        info.update(
            source_count=len(src),
            target_count=len(tgt),
            source_sum=float(src.astype(np.float64).sum()),
            profile=body.get("profile"),
            refine=body.get("refine"),
            solver=body.get("solver"),
            source_origin=body["source"].get("origin"),
            target_origin=body["target"].get("origin"),
        )
        if len(src) < 3 or len(tgt) < 3:
            which = "source" if len(src) < 3 else "target"
            return None, _error(422, "too_few_points", f"{which} has fewer than 3 points", which), info
        if body.get("profile") not in (None, "indoor", "outdoor"):  # omitted: the service infers it
            return None, _error(422, "invalid_profile", "unknown profile", "profile"), info
        T = centroid_transform(src, tgt)
        res = {
            "T_target_source": T.tolist(),
            "rotation_wxyz": [1.0, 0.0, 0.0, 0.0],
            "translation": T[:3, 3].tolist(),
            "fitness": 1.0,
            "inlier_rmse": 0.0,
            "solver": body.get("solver") or "centroid",
            "refined": bool(body.get("refine")),
            "model": {"name": "stub", "version": "0", "execution_provider": "none"},
            "timings_ms": {
                "decode": 0.1,
                "preprocess": 0.0,
                "inference": 0.0,
                "solve": 0.0,
                "refine": 0.0,
                "total": 0.1,
            },
            "profile": body.get("profile"),
        }
        return res, None, info

    async def register(request: Request):
        rec: dict[str, Any] = {"path": request.url.path, "request_id": request.headers.get("x-request-id")}
        blocked = gate(request, rec)
        if blocked is not None:
            return blocked
        if state.delay_s:
            await asyncio.sleep(state.delay_s)
        res, err, info = one(await request.json())
        rec.update(info)
        rec["answered"] = 200 if err is None else err.status_code
        if err is not None:
            return err
        return JSONResponse(res, headers={"X-Request-ID": rec["request_id"] or ""})

    async def register_batch(request: Request):
        rec: dict[str, Any] = {"path": request.url.path, "batch": True}
        blocked = gate(request, rec)
        if blocked is not None:
            return blocked
        body = await request.json()
        results = []
        for item in body["pairs"]:
            res, err, _ = one(item)  # the service's item shape: {"status", "result"} or {"status", "error"}
            results.append(
                {"status": 200, "result": res} if err is None else {"status": err.status_code, **json.loads(err.body)}
            )
        rec["answered"] = 200
        return {"results": results}

    for path in ("/register", "/v1/register"):
        app.add_api_route(path, register, methods=["POST"])
    for path in ("/register/batch", "/v1/register/batch"):
        app.add_api_route(path, register_batch, methods=["POST"])
    app.add_api_route("/healthz", lambda: {"status": "ok"}, methods=["GET"])

    def readyz():  # "not ready" while the stub is told to be overloaded
        if state.overload_first > 0:
            return _error(503, "not_ready", "warming up", headers={"Retry-After": "1"})
        return {"status": "ready"}

    app.add_api_route("/readyz", readyz, methods=["GET"])
    app.add_api_route(
        "/v1/models",
        lambda: {"models": [{"name": "stub", "version": "0", "profile": "indoor"}], "execution_provider": "none"},
        methods=["GET"],
    )
    return app


class LoopbackServer:
    """uvicorn serving ``app`` on 127.0.0.1 at a free port, in a daemon thread.

    The socket is bound here (port 0, so the OS picks a free port and there is no race
    between choosing and binding); start and stop are bounded in time.
    """

    def __init__(self, app: Any, lifespan: str = "off") -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        config = uvicorn.Config(
            app, log_level="warning", lifespan=lifespan, access_log=False, timeout_graceful_shutdown=2
        )
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout: float = 20.0) -> LoopbackServer:
        self.thread.start()
        deadline = time.monotonic() + timeout
        while not self.server.started:
            if not self.thread.is_alive():
                raise RuntimeError("uvicorn exited during start-up")
            if time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"uvicorn did not start within {timeout} s")
            time.sleep(0.02)
        return self

    def stop(self, timeout: float = 10.0) -> None:
        self.server.should_exit = True
        self.thread.join(timeout)
        self.sock.close()


@pytest.fixture(scope="module")
def stub_server():
    state = StubState()
    server = LoopbackServer(make_stub_app(state)).start()
    yield server, state
    server.stop()


@pytest.fixture
def stub(stub_server):
    server, state = stub_server
    state.reset()
    yield server, state
    state.reset()


def fast_retry(max_attempts: int = 4, **kw: Any) -> RetryPolicy:
    return RetryPolicy(max_attempts=max_attempts, backoff_base=0.01, backoff_max=0.05, **kw)


def ok_body(T: np.ndarray | None = None) -> dict:
    T = np.eye(4) if T is None else T
    return {
        "T_target_source": T.tolist(),
        "rotation_wxyz": [1, 0, 0, 0],
        "translation": T[:3, 3].tolist(),
        "fitness": 0.9,
        "inlier_rmse": 0.01,
        "solver": "correspondence",
        "refined": True,
        "model": {"name": "m", "version": "1", "execution_provider": "CPUExecutionProvider"},
        "timings_ms": {"decode": 1, "preprocess": 2, "inference": 3, "solve": 4, "refine": 5, "total": 15},
    }


def cloud(n: int = 500, seed: int = 0, scale: float = 3.0) -> np.ndarray:
    return (np.random.default_rng(seed).standard_normal((n, 3)) * scale).astype(np.float32)


# ----------------------------------------------------------------------------------
# Wire encoding
# ----------------------------------------------------------------------------------


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_payload_decodes_to_the_exact_float32_array(compression: str) -> None:
    src, tgt = cloud(1000, 1), cloud(800, 2)
    seen: list[dict] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(json.loads(request.content))
        return httpx.Response(200, json=ok_body())

    with Client("http://svc", transport=httpx.MockTransport(handler), compression=compression) as c:
        c.register(
            src,
            tgt,
            profile="outdoor",
            refine=False,
            solver="regression",
            source_origin=[0, 0, 1.7],
            target_origin=(1, 2, 3),
        )
    body = seen[0]
    assert body["source"]["compression"] == compression and body["source"]["dtype"] == "float32"
    got = wire_decode(body["source"])
    assert got.dtype == np.dtype("<f4") and got.tobytes() == src.tobytes()  # bit-exact
    assert wire_decode(body["target"]).tobytes() == tgt.tobytes()
    assert body["source"]["count"] == 1000 and body["target"]["count"] == 800
    assert body["profile"] == "outdoor" and body["refine"] is False and body["solver"] == "regression"
    assert body["source"]["origin"] == [0.0, 0.0, 1.7] and body["target"]["origin"] == [1.0, 2.0, 3.0]


def test_encoding_defaults_float16_and_invalid_rows() -> None:
    pts = cloud(300, 3)
    enc = encode_points(pts)
    assert enc["compression"] == "zstd" and enc["dtype"] == "float32" and "origin" not in enc
    assert len(base64.b64decode(enc["data"])) < pts.nbytes  # compressed
    h = encode_points(pts, dtype="float16", compression="none")
    assert wire_decode(h).tobytes() == pts.astype("<f2").tobytes()
    assert len(base64.b64decode(h["data"])) == pts.nbytes // 2
    np.testing.assert_array_equal(decode_points(h), pts.astype(np.float16).astype(np.float32))
    # NaN / Inf rows and (0, 0, 0) rows go, in order (the service's preprocessing drops them anyway)
    dirty = pts.copy()
    dirty[[5, 10]] = np.nan
    dirty[20] = 0.0
    dirty[30, 1] = np.inf
    np.testing.assert_array_equal(decode_points(encode_points(dirty)), clean_points(dirty))
    assert encode_points(dirty)["count"] == 296
    with pytest.raises(ValueError, match="float16"):
        encode_points(pts * 1e5, dtype="float16")
    with pytest.raises(ValueError, match="compression"):
        encode_points(pts, compression="gzip")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        encode_points(np.zeros((10, 4)))
    with pytest.raises(ValueError, match="origin"):
        encode_points(pts, origin=[0, 1])


def test_file_paths_are_read_with_read_points(tmp_path: Path) -> None:
    from model.geometry.pointio import write_bin, write_ply

    src, tgt = cloud(200, 4), cloud(300, 5)
    write_ply(tmp_path / "s.ply", src)
    write_bin(tmp_path / "t.bin", tgt)
    seen: list[dict] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(json.loads(request.content))
        return httpx.Response(200, json=ok_body())

    with Client("http://svc", transport=httpx.MockTransport(handler)) as c:
        c.register(tmp_path / "s.ply", str(tmp_path / "t.bin"))
    assert wire_decode(seen[0]["source"]).tobytes() == src.tobytes()
    assert wire_decode(seen[0]["target"]).tobytes() == tgt.tobytes()


def test_headers_api_key_and_routes() -> None:
    seen: list[httpx.Request] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        if request.url.path == "/healthz":
            return httpx.Response(200, json={"status": "ok"})
        if request.url.path == "/v1/models":
            return httpx.Response(200, json={"models": []})
        return httpx.Response(200, json=ok_body(), headers={"X-Request-ID": "from-server"})

    with Client("http://svc/", api_key="s3cret", transport=httpx.MockTransport(handler)) as c:
        r = c.register(cloud(), cloud(seed=1))
        assert c.health() == {"status": "ok"} and c.models() == {"models": []}
    with Client("http://svc", api_prefix="", transport=httpx.MockTransport(handler)) as c:
        c.register(cloud(), cloud(seed=1))
    assert [q.url.path for q in seen] == ["/v1/register", "/healthz", "/v1/models", "/register"]
    assert seen[0].headers["authorization"] == "Bearer s3cret"
    assert "authorization" not in seen[3].headers
    assert seen[0].headers["content-type"] == "application/json"
    assert seen[0].headers["x-request-id"] and seen[0].headers["user-agent"].startswith("equigspr-client/")
    assert r.request_id == "from-server"


def test_explicit_timeouts() -> None:
    from service.client import DEFAULT_TIMEOUT

    for t in (DEFAULT_TIMEOUT.connect, DEFAULT_TIMEOUT.read, DEFAULT_TIMEOUT.write, DEFAULT_TIMEOUT.pool):
        assert t is not None and 0 < t <= 120
    seen = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request.extensions["timeout"])
        return httpx.Response(200, json=ok_body())

    timeout = httpx.Timeout(connect=1.0, read=2.0, write=3.0, pool=4.0)
    with Client("http://svc", timeout=timeout, transport=httpx.MockTransport(handler)) as c:
        c.register(cloud(), cloud(seed=1))
    assert seen[0] == {"connect": 1.0, "read": 2.0, "write": 3.0, "pool": 4.0}


# ----------------------------------------------------------------------------------
# Retries and error mapping
# ----------------------------------------------------------------------------------


def test_503_with_retry_after_twice_then_success_bounded_backoff() -> None:
    calls: list[float] = []
    ids: set[str] = set()

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(time.monotonic())
        ids.add(request.headers["x-request-id"])
        if len(calls) <= 2:
            return httpx.Response(
                503,
                headers={"Retry-After": "0.2"},
                json={"error": {"code": "overloaded", "message": "busy", "field": None}},
            )
        return httpx.Response(200, json=ok_body())

    policy = RetryPolicy(max_attempts=4, backoff_base=0.05, backoff_max=1.0, jitter=0.5)
    t0 = time.monotonic()
    with Client("http://svc", transport=httpx.MockTransport(handler), retry=policy) as c:
        r = c.register(cloud(), cloud(seed=1))
    elapsed = time.monotonic() - t0
    assert len(calls) == 3 and r.attempts == 3
    assert len(ids) == 1  # one request id across the retries
    # Retry-After 0.2 s honoured each time; jitter adds at most 0.5 * backoff (0.025, 0.05)
    gaps = np.diff(calls)
    assert gaps[0] >= 0.2 and gaps[1] >= 0.2
    assert elapsed < 0.4 + 0.075 + 0.5  # generous slack for a busy 2-core machine


def test_backoff_delays_are_exponential_jittered_and_capped() -> None:
    slept: list[float] = []
    n = {"calls": 0}

    def handler(request: httpx.Request) -> httpx.Response:
        n["calls"] += 1
        return httpx.Response(502)

    policy = RetryPolicy(max_attempts=6, backoff_base=0.1, backoff_max=0.5, jitter=0.5)
    with Client("http://svc", transport=httpx.MockTransport(handler), retry=policy, sleep=slept.append, seed=0) as c:
        with pytest.raises(ServerError) as ei:
            c.register(cloud(), cloud(seed=1))
    assert not isinstance(ei.value, OverloadedError) and ei.value.status == 502
    assert n["calls"] == 6 and ei.value.attempts == 6 and len(slept) == 5
    for k, d in enumerate(slept, 1):
        b = min(0.5, 0.1 * 2 ** (k - 1))
        assert b * 0.5 <= d <= b
    # Retry-After wins over a shorter backoff, is capped, and gets only a little jitter
    assert 3.0 <= policy.delay(1, 3.0) <= 3.0 + 0.5 * 0.1
    assert RetryPolicy(max_retry_after=2.0).delay(1, 1e6) <= 2.0 + 0.5 * 0.25


def test_persistent_503_raises_overloaded_after_max_attempts() -> None:
    n = {"calls": 0}

    def handler(request: httpx.Request) -> httpx.Response:
        n["calls"] += 1
        return httpx.Response(
            503,
            headers={"Retry-After": "0"},
            json={"error": {"code": "overloaded", "message": "queue full", "field": None}},
        )

    with Client("http://svc", transport=httpx.MockTransport(handler), retry=fast_retry(3)) as c:
        with pytest.raises(OverloadedError) as ei:
            c.register(cloud(), cloud(seed=1))
    e = ei.value
    assert n["calls"] == 3 and e.attempts == 3
    assert isinstance(e, ServerError) and isinstance(e, EquiGSPRError)
    assert (e.status, e.code, e.message, e.retry_after) == (503, "overloaded", "queue full", 0.0)


@pytest.mark.parametrize(
    "status,cls",
    [
        (400, RequestError),
        (413, RequestError),
        (415, RequestError),
        (422, RequestError),
        (401, AuthenticationError),
        (403, AuthenticationError),
        (429, RequestError),
        (500, ServerError),
    ],
)
def test_4xx_and_500_are_not_retried_and_map_to_the_tree(status: int, cls: type) -> None:
    n = {"calls": 0}

    def handler(request: httpx.Request) -> httpx.Response:
        n["calls"] += 1
        return httpx.Response(
            status,
            json={
                "error": {
                    "code": "bad_count",
                    "message": "count is 10 but the data holds 9 points",
                    "field": "source.count",
                }
            },
        )

    with Client("http://svc", transport=httpx.MockTransport(handler), retry=fast_retry(4)) as c:
        with pytest.raises(cls) as ei:
            c.register(cloud(), cloud(seed=1))
    e = ei.value
    assert n["calls"] == 1 and e.attempts == 1
    assert type(e) is cls
    assert (e.status, e.code, e.field) == (status, "bad_count", "source.count")
    assert "holds 9 points" in e.message and "holds 9 points" in str(e)
    if cls is AuthenticationError:
        assert isinstance(e, RequestError)


def test_non_contract_error_bodies_still_map() -> None:
    answers = iter(
        [
            httpx.Response(404, json={"detail": "Not Found"}),
            httpx.Response(413, text="<html>Request Entity Too Large</html>"),
            httpx.Response(200, text="not json"),
            httpx.Response(200, json={"hello": 1}),
        ]
    )

    with Client("http://svc", transport=httpx.MockTransport(lambda r: next(answers)), retry=1) as c:
        with pytest.raises(RequestError, match="Not Found") as e1:
            c.register(cloud(), cloud(seed=1))
        assert e1.value.code == "http_404"
        with pytest.raises(RequestError, match="Too Large"):
            c.register(cloud(), cloud(seed=1))
        with pytest.raises(ServerError, match="not JSON") as e3:
            c.register(cloud(), cloud(seed=1))
        assert e3.value.code == "bad_response"
        with pytest.raises(ServerError, match="T_target_source"):
            c.register(cloud(), cloud(seed=1))


def test_connection_refused_raises_transport_error_after_n_attempts() -> None:
    n = {"calls": 0}

    def handler(request: httpx.Request) -> httpx.Response:
        n["calls"] += 1
        raise httpx.ConnectError("[Errno 111] Connection refused", request=request)

    with Client("http://svc", transport=httpx.MockTransport(handler), retry=fast_retry(3)) as c:
        with pytest.raises(TransportError) as ei:
            c.register(cloud(), cloud(seed=1))
    assert n["calls"] == 3 and ei.value.attempts == 3 and ei.value.status is None
    assert isinstance(ei.value.__cause__, httpx.ConnectError)


def test_connection_refused_on_a_real_closed_port() -> None:
    with socket.socket() as s:  # a port that was free a moment ago, with nobody listening
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with Client(f"http://127.0.0.1:{port}", retry=fast_retry(2), timeout=2.0) as c:
        with pytest.raises(TransportError) as ei:
            c.health()
    assert ei.value.attempts == 2


def test_connection_error_then_success_and_read_timeout_not_retried() -> None:
    n = {"calls": 0}

    def flaky(request: httpx.Request) -> httpx.Response:
        n["calls"] += 1
        if n["calls"] == 1:
            raise httpx.RemoteProtocolError("peer closed connection", request=request)
        return httpx.Response(200, json=ok_body())

    with Client("http://svc", transport=httpx.MockTransport(flaky), retry=fast_retry(3)) as c:
        assert c.register(cloud(), cloud(seed=1)).attempts == 2

    m = {"calls": 0}

    def slow(request: httpx.Request) -> httpx.Response:
        m["calls"] += 1
        raise httpx.ReadTimeout("timed out", request=request)

    with Client("http://svc", transport=httpx.MockTransport(slow), retry=fast_retry(3)) as c:
        with pytest.raises(TransportError, match="timed out"):
            c.register(cloud(), cloud(seed=1))
    assert m["calls"] == 1  # the service may still be working on it: not re-sent by default
    m["calls"] = 0
    with Client("http://svc", transport=httpx.MockTransport(slow), retry=fast_retry(3, retry_read_timeouts=True)) as c:
        with pytest.raises(TransportError):
            c.register(cloud(), cloud(seed=1))
    assert m["calls"] == 3


def test_parse_retry_after() -> None:
    assert parse_retry_after(None) is None and parse_retry_after("soon") is None
    assert parse_retry_after("3") == 3.0 and parse_retry_after(" 0.5 ") == 0.5 and parse_retry_after("-4") == 0.0
    now = time.time()
    date = email.utils.formatdate(now + 10, usegmt=True)
    assert 8.0 <= parse_retry_after(date, now=now) <= 11.0


def test_async_client_retries_and_maps_errors() -> None:
    n = {"calls": 0}

    async def handler(request: httpx.Request) -> httpx.Response:
        n["calls"] += 1
        if n["calls"] <= 2:
            return httpx.Response(503, headers={"Retry-After": "0"})
        if request.url.path.endswith("/register"):
            return httpx.Response(200, json=ok_body())
        return httpx.Response(422, json={"error": {"code": "too_few_points", "message": "m", "field": "target"}})

    async def go() -> None:
        async with AsyncClient("http://svc", transport=httpx.MockTransport(handler), retry=fast_retry(4)) as c:
            r = await c.register(cloud(), cloud(seed=1))
            assert r.attempts == 3 and isinstance(r, RegistrationResponse)
            with pytest.raises(RequestError) as ei:
                await c.register_batch([(cloud(), cloud(seed=1))])
            assert ei.value.code == "too_few_points" and ei.value.field == "target"

    asyncio.run(go())
    assert n["calls"] == 4


def test_response_type_and_repr() -> None:
    T = np.eye(4)
    T[:3, 3] = [1.0, -2.0, 0.5]
    body = ok_body(T)
    body["n_correspondences"] = 17
    r = RegistrationResponse.from_json(body, request_id="abc")
    assert r.T_target_source.shape == (4, 4) and r.T_target_source.dtype == np.float64
    np.testing.assert_allclose(r.translation, [1.0, -2.0, 0.5])
    assert r.rotation_deg == 0.0 and r.extra == {"n_correspondences": 17}
    text = repr(r)
    assert "fitness=0.900" in text and "translation=[1.000, -2.000, 0.500]" in text and "request_id=abc" in text
    d = r.to_dict()
    assert json.loads(json.dumps(d))["T_target_source"] == T.tolist() and d["n_correspondences"] == 17
    np.testing.assert_allclose(r.transform(np.zeros((1, 3))), [[1.0, -2.0, 0.5]])
    # null inlier_rmse (no inliers) reads as NaN and writes back as null
    none = RegistrationResponse.from_json({**body, "inlier_rmse": None})
    assert np.isnan(none.inlier_rmse) and json.loads(json.dumps(none.to_dict(), allow_nan=False))["inlier_rmse"] is None
    # rotation / translation derived from T when a service leaves them out
    r2 = RegistrationResponse.from_json({"T_target_source": T.tolist()})
    np.testing.assert_allclose(r2.rotation_wxyz, [1, 0, 0, 0])
    with pytest.raises(ValueError):
        RegistrationResponse.from_json({"T_target_source": [[1, 0], [0, 1]]})


# ----------------------------------------------------------------------------------
# Against a real uvicorn on loopback
# ----------------------------------------------------------------------------------


def test_register_through_uvicorn_returns_the_exact_centroid_transform(stub) -> None:
    server, state = stub
    src, tgt = cloud(2000, 6), cloud(1500, 7) + np.float32(5.0)
    with Client(server.url, retry=fast_retry()) as c:
        r = c.register(src, tgt, profile="outdoor", refine=False)
        assert c.health()["status"] == "ok" and c.ready()
        assert c.models()["models"][0]["name"] == "stub"
    np.testing.assert_array_equal(r.T_target_source, centroid_transform(src, tgt))
    assert r.solver == "centroid" and r.refined is False and r.model["name"] == "stub"
    assert set(r.timings_ms) >= {"decode", "preprocess", "inference", "solve", "refine", "total"}
    rec = state.registered[0]
    assert rec["path"] == "/v1/register" and rec["source_count"] == 2000 and rec["profile"] == "outdoor"
    assert r.request_id == rec["request_id"]


def test_api_key_through_uvicorn(stub) -> None:
    server, state = stub
    state.api_key = "k3y"
    with Client(server.url, retry=fast_retry()) as c:
        with pytest.raises(AuthenticationError) as ei:
            c.register(cloud(), cloud(seed=1))
    assert ei.value.status == 401 and ei.value.attempts == 1
    with Client(server.url, api_key="k3y", retry=fast_retry()) as c:
        assert c.register(cloud(), cloud(seed=1)).fitness == 1.0


def test_overload_then_success_through_uvicorn(stub) -> None:
    server, state = stub
    state.overload_first = 2
    with Client(server.url, retry=fast_retry(4)) as c:
        r = c.register(cloud(), cloud(seed=1))
    assert r.attempts == 3 and [q["answered"] for q in state.requests] == [503, 503, 200]
    state.overload_first = 10
    with Client(server.url, retry=fast_retry(2)) as c:
        with pytest.raises(OverloadedError):
            c.register(cloud(), cloud(seed=1))
        assert c.ready() is False  # readiness is not retried: a 503 means "not ready"


def test_batch_and_async_concurrency_through_uvicorn(stub) -> None:
    server, state = stub
    pairs = [(cloud(300 + k, k), cloud(400 + k, 10 + k) + np.float32(k)) for k in range(5)]
    with Client(server.url, compression="lz4", retry=fast_retry()) as c:
        out = c.register_batch(
            pairs[:2]
            + [(cloud(2), cloud(300))]
            + [{"source": pairs[2][0], "target": pairs[2][1], "profile": "outdoor"}]
        )
    assert isinstance(out[0], RegistrationResponse) and isinstance(out[3], RegistrationResponse)
    np.testing.assert_array_equal(out[1].T_target_source, centroid_transform(*pairs[1]))
    assert isinstance(out[2], RequestError) and out[2].code == "too_few_points" and out[2].status == 422
    assert out[3].profile == "outdoor"

    state.delay_s = 0.05

    async def go() -> list[RegistrationResponse]:
        async with AsyncClient(server.url, retry=fast_retry()) as c:
            return await asyncio.gather(*(c.register(s, t) for s, t in pairs))

    t0 = time.monotonic()
    results = asyncio.run(go())
    for (s, t), r in zip(pairs, results):
        np.testing.assert_array_equal(r.T_target_source, centroid_transform(s, t))
    assert time.monotonic() - t0 < 5 * 0.05 + 2.0  # in flight together (not a speed test: a loose bound)


# ----------------------------------------------------------------------------------
# In-process pipeline, and in-process vs the real service
# ----------------------------------------------------------------------------------


def _small_pair() -> tuple[np.ndarray, np.ndarray]:
    from model.geometry.transforms import make_transform, transform_points, yaw_rotation

    rng = np.random.default_rng(3)
    # a few planes and a box off their symmetry: enough structure for ICP, small enough
    # to be fast (the three planes alone fit a wrong pose too, for some voxel samples)
    dims = np.array([0.6, 0.4, 0.8])
    box = rng.uniform(0, 1, (600, 3)) * dims
    face = rng.integers(0, 3, 600)
    box[np.arange(600), face] = np.where(rng.random(600) < 0.5, 0.0, dims[face])  # on the box's faces
    pts = np.concatenate(
        [
            np.c_[rng.uniform(-2, 2, 1500), rng.uniform(-2, 2, 1500), np.zeros(1500)],
            np.c_[rng.uniform(-2, 2, 800), np.full(800, 2.0), rng.uniform(0, 1.5, 800)],
            np.c_[np.full(800, -2.0), rng.uniform(-2, 2, 800), rng.uniform(0, 1.5, 800)],
            box + [0.7, 0.3, 0.0],
        ]
    ).astype(np.float32)
    T = make_transform(yaw_rotation(0.1), [0.1, -0.05, 0.0])
    return pts, transform_points(T, pts).astype(np.float32)


def test_local_registrar_returns_the_client_type() -> None:
    from service.local import LocalRegistrar

    src, tgt = _small_pair()
    with LocalRegistrar(threads=1) as reg:
        r = reg.register(src, tgt, profile="indoor", refine=False)
        assert isinstance(r, RegistrationResponse) and r.T_target_source.shape == (4, 4)
        assert r.model["name"] and r.model["execution_provider"].endswith("ExecutionProvider")
        assert set(r.timings_ms) >= {"decode", "preprocess", "inference", "solve", "refine", "total"}
        r2 = reg.register(src, tgt, profile="indoor", refine=False)
        np.testing.assert_array_equal(r.T_target_source, r2.T_target_source)  # deterministic
        out = reg.register_batch([(src, tgt), (src[:10], tgt)], refine=False)
        assert isinstance(out[0], RegistrationResponse)
        assert isinstance(out[1], RequestError) and out[1].code == "too_few_points"
        with pytest.raises(RequestError, match="solver"):
            reg.register(src, tgt, solver="magic")
        with pytest.raises(RequestError, match="profile"):
            reg.register(src, tgt, profile="underwater")


def test_local_registrar_reports_an_ambiguous_pair_as_ambiguous(monkeypatch) -> None:
    """As the service: hybrid's refusal is a RequestError ambiguous (422), not a pose."""
    import service.local as local
    from model.registration import AmbiguousPoseError
    from model.registration.acceptance import Ambiguity

    def refuse(*a, **k):
        raise AmbiguousPoseError(Ambiguity((0.45, 0.41), ("fpfh", "correspondence"), 40.0, 1.2))

    monkeypatch.setattr(local, "register", refuse)
    src, tgt = _small_pair()
    with local.LocalRegistrar(threads=1) as reg:
        with pytest.raises(RequestError) as exc:
            reg.register(src, tgt, profile="indoor")
        assert exc.value.code == "ambiguous" and exc.value.status == 422
        assert str(exc.value).startswith("ambiguous: two poses 40 deg and 1.20 m apart")
        out = reg.register_batch([(src, tgt)])
        assert isinstance(out[0], RequestError) and out[0].code == "ambiguous"


def _real_app_or_skip():
    app_mod = pytest.importorskip("service.app", reason="service.app not written yet: the lead finishes this test")
    return app_mod.create_app


@pytest.mark.slow
def test_in_process_and_service_modes_give_the_same_transform(real_pairs) -> None:
    """The real service app with the shipped models, served by uvicorn, against
    LocalRegistrar on a real pair: the same transform within 1e-6."""
    create_app = _real_app_or_skip()
    from service.local import LocalRegistrar
    from service.settings import Settings

    pair = next(p for p in real_pairs if p["profile"] == "indoor")
    settings = Settings(api_key=None, log_level="WARNING", log_format="text")  # not the caller's environment
    server = LoopbackServer(create_app(settings), lifespan="on").start(timeout=120.0)
    try:
        with Client(server.url, retry=fast_retry(), timeout=120.0) as c:
            deadline = time.monotonic() + 120.0
            while not c.ready():
                assert time.monotonic() < deadline, "the service did not become ready"
                time.sleep(0.2)
            remote = c.register(pair["source_path"], pair["target_path"], profile="indoor")
            # the batch route's item shape, and a real 4xx mapped to the tree
            tiny = np.ones((5, 3), np.float32) * np.arange(5, dtype=np.float32)[:, None]
            batch = c.register_batch([(pair["source_path"], pair["target_path"]), (tiny, tiny)], profile="indoor")
            with pytest.raises(RequestError) as ei:
                c.register(tiny, tiny)
            models = c.models()
    finally:
        server.stop()
    with LocalRegistrar() as reg:
        local = reg.register(pair["source_path"], pair["target_path"], profile="indoor")
    assert remote.solver == local.solver and remote.refined == local.refined
    np.testing.assert_allclose(remote.T_target_source, local.T_target_source, atol=1e-6, rtol=0)
    assert abs(remote.fitness - local.fitness) < 1e-6
    assert remote.model["version"] == local.model["version"] and remote.request_id
    assert isinstance(batch[0], RegistrationResponse) and isinstance(batch[1], RequestError)
    np.testing.assert_allclose(batch[0].T_target_source, local.T_target_source, atol=1e-6, rtol=0)
    assert batch[1].status == 422 and batch[1].code and batch[1].field.startswith("pairs[1]")
    assert 400 <= ei.value.status < 500 and ei.value.code and ei.value.message
    assert models["models"]
