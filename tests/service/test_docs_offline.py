"""/docs and /redoc work without the internet: their assets come from this server.

1. The pages reference nothing but this server, and every asset they reference is served
   (also when an API key is configured: the docs stay open, as /openapi.json does).
2. Headless Chromium (Debian's package; .ci/run installs it) with every host but
   127.0.0.1 unresolvable renders them: the DOM holds the operations, and the screenshot
   is a page, not a blank. FastAPI's stock /docs (CDN assets) under the same rules renders
   nothing, which shows the rules really cut the page off from the internet.
"""

from __future__ import annotations

import os
import re
import subprocess
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import uvicorn
from fastapi import FastAPI

from .conftest import free_port
from .fakes import make_settings, running_app

CHROMIUM = os.environ.get("CHROMIUM", "/usr/bin/chromium")
PAGES = {"/docs": "Register two point-cloud files", "/redoc": "Register two point-cloud files"}


def _refs(html: str) -> list[str]:
    return re.findall(r"""(?:src|href)\s*=\s*["']([^"']+)["']""", html) + re.findall(
        r"""url:\s*['"]([^'"]+)['"]""", html
    )


@pytest.mark.anyio
@pytest.mark.parametrize("api_key", [None, "s3cret"])
async def test_pages_reference_only_this_server(api_key) -> None:
    async with running_app(make_settings(api_key=api_key)) as (client, _):
        for page in PAGES:
            r = await client.get(page)
            assert r.status_code == 200 and "text/html" in r.headers["content-type"]
            refs = _refs(r.text)
            assert refs, r.text
            assert all(ref.startswith("/") and not ref.startswith("//") for ref in refs), refs
            assert "cdn" not in r.text.lower() and "googleapis" not in r.text.lower()
            for ref in refs:
                asset = await client.get(ref)
                assert asset.status_code == 200, ref
                if ref.endswith(".js"):
                    assert len(asset.content) > 100_000, ref  # the real bundles, not stubs
        assert (await client.get("/openapi.json")).status_code == 200


def _chromium(url: str, profile: Path, *extra: str) -> subprocess.CompletedProcess:
    if not Path(CHROMIUM).exists():
        pytest.fail(
            f"{CHROMIUM} not found: install Debian's chromium (apt-get install -y chromium), "
            "as .ci/run does, or point $CHROMIUM at it"
        )
    cmd = [
        CHROMIUM,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-background-networking",
        "--disable-component-update",
        "--no-first-run",
        f"--user-data-dir={profile}",
        # air gap: every name but the loopback server resolves to nothing
        "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
        "--virtual-time-budget=15000",
        *extra,
        url,
    ]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


class _Server:
    def __init__(self, app) -> None:
        self.port = free_port()
        self.server = uvicorn.Server(
            uvicorn.Config(
                app,
                host="127.0.0.1",
                port=self.port,
                log_config=None,
                access_log=False,
                lifespan="on",
                log_level="warning",
            )
        )
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> str:
        self.thread.start()
        url = f"http://127.0.0.1:{self.port}"
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                httpx.get(f"{url}/openapi.json", timeout=1)
                return url
            except httpx.HTTPError:
                time.sleep(0.05)
        raise RuntimeError("server did not start")

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(10)


@pytest.mark.parametrize("page", sorted(PAGES))
def test_chromium_renders_the_page_offline(live_server, tmp_path: Path, page: str) -> None:
    url = f"{live_server.url}{page}"
    dom = _chromium(url, tmp_path / "profile-dom", "--dump-dom")
    assert dom.returncode == 0, dom.stderr[-2000:]
    for text in (PAGES[page], "Register two point clouds", "/register/batch"):
        assert text in dom.stdout, f"{page}: {text!r} not rendered"
    png = tmp_path / f"{page.strip('/')}.png"
    shot = _chromium(url, tmp_path / "profile-shot", "--window-size=1280,1200", f"--screenshot={png}")
    assert shot.returncode == 0 and png.exists(), shot.stderr[-2000:]
    from matplotlib.image import imread

    img = imread(png)[..., :3]
    assert img.shape[:2] == (1200, 1280)
    ink = (img.max(axis=2) < 0.85).mean()  # share of pixels that are not near-white
    assert ink > 0.01 and float(np.std(img)) > 0.05, (ink, float(np.std(img)))  # text and boxes, not a blank


def test_the_air_gap_really_cuts_cdn_pages_off(tmp_path: Path) -> None:
    """The negative control: FastAPI's stock /docs loads Swagger UI from a CDN."""
    app = FastAPI()

    @app.get("/ping", summary="Ping the stock app")
    def ping() -> dict:
        return {}

    with _Server(app) as url:
        dom = _chromium(f"{url}/docs", tmp_path / "profile", "--dump-dom")
    assert dom.returncode == 0, dom.stderr[-2000:]
    assert "swagger-ui-bundle.js" in dom.stdout and "cdn" in dom.stdout  # the page asked the CDN...
    assert "Ping the stock app" not in dom.stdout  # ...and rendered nothing
