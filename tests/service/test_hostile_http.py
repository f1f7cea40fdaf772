"""Hostile clients on a real socket (issue 15), against uvicorn with the protocol and the
options ``equigspr serve`` uses (``service.http_protocol.server_options``), small sizes:
slow headers and bodies are cut, protocol errors answer in the JSON error shape, a
request past the budget is refused before its body, a client that leaves is a client
close (499) whose queued work is dropped, and the shutdown answers what it cancels."""

from __future__ import annotations

import contextlib
import json
import re
import socket
import threading
import time
from typing import Iterator

import httpx
import numpy as np
import uvicorn

from service import body_reader
from service.app import create_app
from service.codecs import encode_point_array
from service.http_protocol import server_options

from .conftest import free_port
from .fakes import GateEngine, apply, box_scene, make_settings, oracle_engines, random_motion

RNG = np.random.default_rng(15)
TGT = box_scene(RNG, 3000)
SRC = apply(np.linalg.inv(random_motion(RNG, 0.5)), TGT)
GOOD = json.dumps({"source": encode_point_array(SRC), "target": encode_point_array(TGT)}).encode()


class Live:
    def __init__(self, app, server: uvicorn.Server, port: int):
        self.app, self.server, self.port = app, server, port
        self.url = f"http://127.0.0.1:{port}"

    def connect(self) -> socket.socket:
        sock = socket.create_connection(("127.0.0.1", self.port), timeout=10)
        return sock

    def metrics(self) -> str:
        return httpx.get(f"{self.url}/metrics", timeout=10).text


@contextlib.contextmanager
def serve(engines=None, uvicorn_options: dict | None = None, **overrides) -> Iterator[Live]:
    settings = make_settings(**{"log_level": "INFO", **overrides})
    app = create_app(settings, engines or oracle_engines())
    port = free_port()
    options = {**server_options(settings), "host": "127.0.0.1", "port": port, "log_level": "info"}
    options.update(uvicorn_options or {})
    server = uvicorn.Server(uvicorn.Config(app, lifespan="on", **options))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=1).status_code == 200:
                break
        except httpx.HTTPError:
            time.sleep(0.05)
    else:
        raise RuntimeError("server did not start")
    try:
        yield Live(app, server, port)
    finally:
        server.should_exit = True
        thread.join(15)


def read_response(sock: socket.socket, timeout: float = 10.0) -> tuple[int, dict, bytes, bool]:
    """(status, headers, body, closed after it) of one HTTP/1.1 response on ``sock``."""
    sock.settimeout(timeout)
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = sock.recv(65536)
        if not chunk:
            raise ConnectionError(f"closed before a response: {data!r}")
        data += chunk
    head, _, rest = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split()[1])
    headers = {k.lower(): v.strip() for k, _, v in (line.partition(":") for line in lines[1:])}
    length = int(headers.get("content-length", 0))
    while len(rest) < length:
        rest += sock.recv(65536)
    try:
        sock.settimeout(2.0)
        closed = sock.recv(1) == b""
    except (socket.timeout, ConnectionResetError):
        closed = False
    return status, headers, rest[:length], closed


def error_code(body: bytes) -> str:
    err = json.loads(body)["error"]
    assert set(err) == {"code", "message", "field"}
    return err["code"]


def head(length: int, path: str = "/register") -> bytes:
    return (
        f"POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: {length}\r\n\r\n"
    ).encode()


def test_slow_headers_get_408_and_idle_connections_close() -> None:
    with serve(header_timeout_s=0.5) as live:
        sock = live.connect()
        sock.sendall(b"POST /register HTTP/1.1\r\nHost: x\r\n")  # and never the rest
        t0 = time.monotonic()
        status, headers, body, closed = read_response(sock)
        assert (status, error_code(body), closed) == (408, "header_timeout", True)
        assert 0.4 < time.monotonic() - t0 < 3
        idle = live.connect()
        idle.settimeout(5)
        t0 = time.monotonic()
        assert idle.recv(1) == b"" and time.monotonic() - t0 < 3  # closed without a byte sent
        assert httpx.get(f"{live.url}/healthz").status_code == 200


def test_protocol_errors_answer_in_the_json_error_shape() -> None:
    with serve(max_header_bytes=16384) as live:
        sock = live.connect()
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * 40_000 + b"\r\n\r\n")
        status, headers, body, closed = read_response(sock)
        assert (status, error_code(body), closed) == (431, "headers_too_large", True)
        assert headers["content-type"] == "application/json"
        sock = live.connect()
        sock.sendall(b"NOT AN HTTP REQUEST\r\n\r\n")
        status, headers, body, closed = read_response(sock)
        assert (status, error_code(body), closed) == (400, "bad_request", True)


def test_connections_past_the_limit_get_503() -> None:
    with serve(max_connections=2) as live:
        held = [live.connect() for _ in range(2)]
        time.sleep(0.2)
        r = httpx.get(f"{live.url}/healthz")
        assert r.status_code == 503 and r.json()["error"]["code"] == "too_many_connections"
        for s in held:
            s.close()
        time.sleep(0.2)
        assert httpx.get(f"{live.url}/healthz").status_code == 200


def test_slow_bodies_hold_no_slot_and_are_cut(monkeypatch) -> None:
    """Six clients trickle bodies into a server with two slots: a normal request meanwhile
    is registered (200), and every trickler gets 408 within seconds."""
    monkeypatch.setattr(body_reader, "GRACE_S", 1.0)
    with serve(max_in_flight=2) as live:
        slow = [live.connect() for _ in range(6)]
        for s in slow:
            s.sendall(head(len(GOOD)) + GOOD[:10])
        t_end = time.monotonic() + 0.8

        def trickle() -> None:
            i = 10
            while time.monotonic() < t_end:
                for s in slow:
                    with contextlib.suppress(OSError):
                        s.sendall(GOOD[i : i + 1])
                i += 1
                time.sleep(0.1)

        feeder = threading.Thread(target=trickle)
        feeder.start()
        time.sleep(0.2)
        r = httpx.post(f"{live.url}/register", content=GOOD, headers={"content-type": "application/json"}, timeout=30)
        assert r.status_code == 200, r.text
        feeder.join()
        t0 = time.monotonic()
        for s in slow:
            status, _, body, closed = read_response(s)
            assert (status, error_code(body), closed) == (408, "body_timeout", True)
        assert time.monotonic() - t0 < 5
        assert live.app.state.budget.used == 0 and live.app.state.slots.busy == 0


def test_a_request_over_the_budget_is_refused_before_its_body() -> None:
    with serve(memory_budget_bytes=10_000_000) as live:
        sock = live.connect()
        sock.sendall(head(5_000_000))  # 20 MB at 4 bytes a byte: over; no body byte sent
        status, headers, body, _ = read_response(sock, timeout=5)
        assert (status, error_code(body), headers["retry-after"]) == (503, "over_capacity", "1")
        r = httpx.post(f"{live.url}/register", content=GOOD, headers={"content-type": "application/json"}, timeout=30)
        assert r.status_code == 200, r.text  # a normal request fits


def test_a_client_that_expects_100_continue_is_refused_before_it_sends_its_body() -> None:
    """``Expect: 100-continue`` (curl's default for bodies over 1 MiB): a request over the
    budget gets its 503 instead of ``100 Continue``, so its body never travels; one that
    fits gets ``100 Continue``, sends its body and is registered."""
    with serve(memory_budget_bytes=10_000_000) as live:
        expect = b"Expect: 100-continue\r\n\r\n"
        sock = live.connect()
        sock.sendall(head(5_000_000)[:-2] + expect)  # and no body byte: the answer must not need it
        status, headers, body, _ = read_response(sock, timeout=5)  # the first status line: no 100 before it
        assert (status, error_code(body), headers["retry-after"]) == (503, "over_capacity", "1")
        sock = live.connect()
        sock.sendall(head(len(GOOD))[:-2] + expect)
        sock.settimeout(5)
        assert sock.recv(4096).startswith(b"HTTP/1.1 100 Continue\r\n")
        sock.sendall(GOOD)
        status, _, body, _ = read_response(sock, timeout=30)
        assert status == 200, body
        assert live.app.state.budget.used == 0


def test_a_refused_body_is_drained_past_the_keep_alive_timeout() -> None:
    """A request refused before its body keeps its connection while the body still comes
    (the protocol discards it), even when the client pauses longer than uvicorn's
    keep-alive timeout: closing then would reset the connection under a client still
    sending, which loses the 503 it was answered. The connection serves the next request,
    and once idle it closes after the keep-alive timeout."""
    with serve(memory_budget_bytes=10_000_000, uvicorn_options={"timeout_keep_alive": 0.5}) as live:
        sock = live.connect()
        length = 5_000_000
        sock.sendall(head(length) + b"x" * 1000)
        status, _, body, closed = read_response(sock, timeout=5)  # waits 2 s for a close
        assert (status, error_code(body), closed) == (503, "over_capacity", False)
        sent = 1000
        while sent < length:  # the rest of the body, with pauses past the keep-alive timeout
            time.sleep(0.8)
            n = min(1_000_000, length - sent)
            sock.sendall(b"x" * n)
            sent += n
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        status, _, _, closed = read_response(sock, timeout=5)
        assert (status, closed) == (200, True)  # answered, then closed once idle for 0.5 s


def test_a_client_that_leaves_mid_body_is_a_client_close(capsys) -> None:
    with serve() as live:
        sock = live.connect()
        sock.sendall(head(len(GOOD)) + GOOD[: len(GOOD) // 2])
        time.sleep(0.3)
        sock.close()
        time.sleep(0.5)
        metrics = live.metrics()
        assert re.search(
            r'equigspr_http_errors_total\{code="client_closed",route="/register",status="499"\} 1\.0', metrics
        ), metrics
        assert "internal_error" not in metrics
    err = capsys.readouterr().err
    assert "unhandled error" not in err and "Traceback" not in err


def test_queued_work_of_a_client_that_left_is_dropped() -> None:
    gate = GateEngine("indoor")
    with serve({"indoor": gate}, max_in_flight=1) as live:
        first = threading.Thread(
            target=lambda: httpx.post(
                f"{live.url}/register", content=GOOD, timeout=60, headers={"content-type": "application/json"}
            )
        )
        first.start()
        assert gate.entered.wait(10)
        calls = len(gate.calls)
        sock = live.connect()
        sock.sendall(head(len(GOOD)) + GOOD)  # a whole request, queued for the busy slot
        for _ in range(100):
            if live.app.state.slots.waiting:
                break
            time.sleep(0.02)
        assert live.app.state.slots.waiting == 1
        sock.close()
        for _ in range(100):
            if not live.app.state.slots.waiting:
                break
            time.sleep(0.02)
        assert live.app.state.slots.waiting == 0  # it left the queue when its client left
        gate.release()
        first.join(30)
        time.sleep(0.2)
        assert len(gate.calls) == calls + 1  # only the first request reached the engine (it was held at the gate)
        assert re.search(r'code="client_closed",route="/register",status="499"\} 1\.0', live.metrics())
        assert live.app.state.budget.used == 0


def test_shutdown_answers_what_it_cancels_in_the_error_shape(capsys) -> None:
    gate = GateEngine("indoor")
    try:
        with serve({"indoor": gate}, shutdown_grace_s=0.5) as live:
            sock = live.connect()
            sock.sendall(head(len(GOOD)) + GOOD)
            assert gate.entered.wait(10)
            live.server.should_exit = True
            status, headers, body, closed = read_response(sock, timeout=10)
            assert (status, error_code(body), closed) == (503, "shutting_down", True)
    finally:
        gate.release()
    err = capsys.readouterr().err
    assert "Exception in ASGI application" not in err and "Traceback" not in err
