"""Fixtures of the service tests: a real uvicorn on 127.0.0.1 (free port, loopback only)
serving the app with oracle engines, shared by the tests of the session."""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import dataclass

import httpx
import pytest
import uvicorn

from service.app import create_app

from .fakes import OracleEngine, make_settings, oracle_engines


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class LiveServer:
    url: str
    app: object
    engines: dict[str, OracleEngine]
    server: uvicorn.Server
    thread: threading.Thread


@pytest.fixture(scope="session")
def live_server():
    engines = oracle_engines(delay_s=0.005)
    settings = make_settings(
        batch_max_size=8, batch_max_wait_ms=10.0, max_in_flight=64, max_body_bytes=48 * 1024 * 1024
    )
    app = create_app(settings, engines)
    port = free_port()
    config = uvicorn.Config(
        app, host="127.0.0.1", port=port, log_config=None, access_log=False, lifespan="on", log_level="warning"
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, name="uvicorn-test", daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        time.sleep(0.05)
    else:
        server.should_exit = True
        pytest.fail("the test server did not become ready")
    yield LiveServer(url, app, engines, server, thread)
    server.should_exit = True
    thread.join(10)
