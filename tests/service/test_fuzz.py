"""Fuzzing: no input gives a 5xx, and every 4xx has the error shape.

1. schemathesis generates requests (valid and invalid, JSON and multipart) from the
   app's OpenAPI document and sends them to the live uvicorn on loopback.
2. hypothesis generates *decodable* clouds of awkward geometry (tiny, huge, flat,
   collinear, duplicated, far from the origin) so the pipeline behind the decoder
   (preprocess, solver, ICP, scoring) is fuzzed too, through the ASGI app.
Example counts are bounded so the module takes well under a minute.
"""

from __future__ import annotations

import asyncio

import httpx
import numpy as np
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.codecs import encode_point_array

from .fakes import NO_FITNESS_FLOOR, make_settings, running_app

OPERATIONS = [
    ("/register", "POST"),
    ("/v1/register", "POST"),
    ("/register/batch", "POST"),
    ("/v1/models", "GET"),
    ("/healthz", "GET"),
    ("/readyz", "GET"),
]


def check_answer(status: int, body: object, what: str) -> None:
    assert status < 500, (status, body, what)
    if status >= 400:
        assert isinstance(body, dict) and set(body) == {"error"}, (status, body)
        assert set(body["error"]) == {"code", "message", "field"}, body


@pytest.mark.parametrize("path,method", OPERATIONS)
def test_schemathesis_no_server_errors(live_server, path: str, method: str) -> None:
    schema = schemathesis.openapi.from_dict(live_server.app.openapi())
    strategy = schema[path][method].as_strategy()

    @settings(
        max_examples=100 if method == "POST" else 10,
        deadline=None,
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    @given(case=strategy)
    def run(case) -> None:
        r = case.call(base_url=live_server.url, timeout=60)
        try:
            body = r.json()
        except ValueError:
            body = r.text
        check_answer(r.status_code, body, f"{method} {path} {str(case.body)[:300]!r}")

    run()
    assert httpx.get(f"{live_server.url}/healthz").status_code == 200


# ---------------------------------------------------------------------------------
# awkward but decodable geometry
# ---------------------------------------------------------------------------------


@st.composite
def clouds(draw) -> np.ndarray:
    """Half plausible scans (enough voxels, odd shapes), half hopeless ones."""
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    if draw(st.booleans()):
        n = draw(st.integers(800, 3000))
        kind = draw(st.sampled_from(["blob", "plane", "grid", "line"]))
        scale = draw(st.sampled_from([3.0, 10.0, 40.0, 150.0]))
        offset = draw(st.sampled_from([0.0, 1.0, 1e3, 5e4]))
    else:
        n = draw(st.integers(0, 3000))
        kind = draw(st.sampled_from(["blob", "plane", "line", "dupes", "grid", "two points"]))
        scale = draw(st.sampled_from([1e-4, 0.01, 0.3, 5.0, 5e4]))
        offset = draw(st.sampled_from([0.0, 1e3, 9e5]))
    if kind == "blob":
        p = rng.normal(size=(n, 3))
    elif kind == "plane":
        p = np.c_[rng.uniform(-1, 1, (n, 2)), np.zeros(n)]
    elif kind == "line":
        p = np.outer(rng.uniform(-1, 1, n), rng.normal(size=3))
    elif kind == "dupes":
        p = np.repeat(rng.normal(size=(max(1, n // 50), 3)), 50, axis=0)[:n]
    elif kind == "grid":
        g = np.arange(int(round(max(n, 1) ** (1 / 3))) + 1) / 10.0
        p = np.stack(np.meshgrid(g, g, g), -1).reshape(-1, 3)[:n].astype(float)
    else:
        p = np.array([[0.0, 0, 0], [1, 1, 1]])[rng.integers(0, 2, n)]
    return (p * scale + offset).astype(np.float32)


@pytest.mark.anyio
async def test_awkward_geometry_never_5xx() -> None:
    async with running_app(make_settings(batch_max_wait_ms=0.0, registration=NO_FITNESS_FLOOR)) as (client, _):
        loop = asyncio.get_running_loop()
        answers: list[tuple[int, object, str]] = []

        @settings(
            max_examples=60, deadline=None, database=None, derandomize=True, suppress_health_check=list(HealthCheck)
        )
        @given(
            src=clouds(),
            tgt=clouds(),
            profile=st.sampled_from(["indoor", "outdoor"]),
            solver=st.sampled_from(["regression", "correspondence"]),
            refine=st.booleans(),
            dtype=st.sampled_from(["float32", "float32", "float16"]),
        )
        def run(src, tgt, profile, solver, refine, dtype) -> None:
            with np.errstate(over="ignore"):  # float16 overflow is one of the cases (-> Inf -> 422)
                source = encode_point_array(src, dtype=dtype)
            body = {
                "source": source,
                "target": encode_point_array(tgt, compression="zstd"),
                "profile": profile,
                "solver": solver,
                "refine": refine,
            }
            fut = asyncio.run_coroutine_threadsafe(client.post("/register", json=body), loop)
            r = fut.result(120)
            check_answer(r.status_code, r.json(), f"{len(src)} {len(tgt)} {profile} {solver} {refine} {dtype}")
            answers.append((r.status_code, None, r.json().get("error", {}).get("code", "")))

        # hypothesis is synchronous: drive it from a worker thread, the requests run on this loop
        await asyncio.to_thread(run)
        assert len(answers) >= 20
        # both outcomes are exercised: registered pairs and refused geometry
        assert sum(s == 200 for s, _, _ in answers) >= 5, answers
        assert any(s == 422 for s, _, _ in answers), answers
