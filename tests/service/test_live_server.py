"""Through a real uvicorn on 127.0.0.1 (the session's ``live_server``): the contract over
HTTP/1.1, 32 requests in flight each answered with its own pose, micro-batching
visible in the engine's call log and in /metrics, the body limit on a real socket, and
the real pairs of ../shared/data registered within their profile's thresholds (with the
oracle engine, so the test checks the service's plumbing, not the model's accuracy, which
`docs/results.md` measures)."""

from __future__ import annotations

import asyncio
import re
import socket
from urllib.parse import urlparse

import httpx
import numpy as np
import pytest

from model.geometry import pointio
from model.geometry.metrics import rotation_error_deg, translation_error_m
from model.geometry.profiles import PROFILES
from model.geometry.transforms import compose, invert_transform
from model.registration import default_solver
from service.codecs import encode_point_array

from .fakes import apply, box_scene, random_motion
from .test_api_contract import check_result

pytestmark = pytest.mark.anyio


async def test_contract_over_http(live_server, tmp_path) -> None:
    rng = np.random.default_rng(100)
    tgt = box_scene(rng, 5000)
    T = random_motion(rng)
    src = apply(np.linalg.inv(T), tgt)
    live_server.engines["indoor"].expect(src, tgt, T)
    pointio.write_ply(tmp_path / "s.ply", src)
    pointio.write_ply(tmp_path / "t.ply", tgt)
    async with httpx.AsyncClient(base_url=live_server.url, timeout=60) as client:
        r = await client.post(
            "/register",
            json={
                "source": encode_point_array(src, compression="zstd"),
                "target": encode_point_array(tgt, compression="zstd"),
                "solver": "regression",
                "refine": False,
            },
        )
        assert r.status_code == 200, r.text
        np.testing.assert_allclose(check_result(r.json(), "regression", False), T, atol=1e-4)
        with open(tmp_path / "s.ply", "rb") as a, open(tmp_path / "t.ply", "rb") as b:
            r = await client.post("/v1/register", files={"source": a, "target": b})
        assert r.status_code == 200, r.text
        np.testing.assert_allclose(check_result(r.json(), "hybrid", True), T, atol=0.05)
        assert (await client.get("/healthz")).status_code == 200
        assert (await client.get("/readyz")).status_code == 200
        assert (await client.get("/v1/models")).json()["models"]["outdoor"]["name"] == "oracle"


async def test_32_in_flight_each_gets_its_own_answer(live_server) -> None:
    rng = np.random.default_rng(200)
    engine = live_server.engines["indoor"]
    cases = []
    for i in range(32):
        tgt = box_scene(rng, 2000 + 37 * i)  # distinct sizes and scenes
        T = random_motion(rng, 2.0)
        src = apply(np.linalg.inv(T), tgt)
        engine.expect(src, tgt, T)
        cases.append((src, tgt, T))
    calls_before = len(engine.calls)
    limits = httpx.Limits(max_connections=64, max_keepalive_connections=64)
    async with httpx.AsyncClient(base_url=live_server.url, timeout=120, limits=limits) as client:
        metrics_before = (await client.get("/metrics")).text

        async def one(i: int, src, tgt) -> dict:
            r = await client.post(
                "/register",
                json={
                    "source": encode_point_array(src),
                    "target": encode_point_array(tgt),
                    "solver": "regression",
                    "refine": i % 2 == 0,
                },
                headers={"X-Request-ID": f"c32-{i}"},
            )
            assert r.status_code == 200, r.text
            return r.json()

        results = await asyncio.gather(*(one(i, s, t) for i, (s, t, _) in enumerate(cases)))
        metrics_after = (await client.get("/metrics")).text
    for i, (res, (_, _, T)) in enumerate(zip(results, cases)):
        assert res["request_id"] == f"c32-{i}"
        T_got = check_result(res, "regression", i % 2 == 0)
        # its own pose: every pose is a distinct random motion, so a mix-up cannot pass
        assert rotation_error_deg(T_got, T) < 0.5 and translation_error_m(T_got, T) < 0.02, i
    sizes = engine.calls[calls_before:]
    assert sum(sizes) == 32 and max(sizes) > 1, sizes  # micro-batching batched

    def batch_stats(text: str) -> tuple[float, float]:
        c = re.search(r'equigspr_microbatch_size_count\{profile="indoor"\} (\S+)', text)
        s = re.search(r'equigspr_microbatch_size_sum\{profile="indoor"\} (\S+)', text)
        return (float(c.group(1)), float(s.group(1))) if c and s else (0.0, 0.0)

    (c0, s0), (c1, s1) = batch_stats(metrics_before), batch_stats(metrics_after)
    assert s1 - s0 == 32 and c1 - c0 < 32  # fewer session runs than pairs


def test_body_limit_on_a_real_socket(live_server) -> None:
    """Content-Length over the limit is answered 413 without the server reading the body."""
    url = urlparse(live_server.url)
    limit = live_server.app.state.settings.max_body_bytes
    with socket.create_connection((url.hostname, url.port), timeout=10) as s:
        s.sendall(
            b"POST /register HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            + f"Content-Length: {limit + 1}\r\n\r\n".encode()
            + b"{"
        )
        data = b""
        while b"\r\n\r\n" not in data or len(data.split(b"\r\n\r\n", 1)[1]) < int(
            re.search(rb"content-length: (\d+)", data.lower()).group(1)
        ):
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
        head = data.decode("latin-1")
    assert head.startswith("HTTP/1.1 413"), head
    assert '"code":"body_too_large"' in head.replace(" ", "")
    # chunked upload past the limit, streamed
    chunk = b"x" * (1 << 20)

    def gen():
        for _ in range(limit // len(chunk) + 2):
            yield chunk

    r = httpx.post(
        f"{live_server.url}/register", content=gen(), headers={"content-type": "application/json"}, timeout=60
    )
    assert r.status_code == 413 and r.json()["error"]["code"] == "body_too_large"
    assert httpx.get(f"{live_server.url}/healthz").status_code == 200


async def test_real_pairs_within_profile_thresholds(live_server, real_pairs) -> None:
    """The 7 real pairs, moved by a known random motion, sent zstd-compressed float32,
    registered with the default solver and ICP: within the profile's RE / TE limits."""
    sem = asyncio.Semaphore(2)  # two at a time on two shared cores

    async def one(idx: int, pair: dict, client: httpx.AsyncClient) -> tuple[str, float, float, float]:
        prof = PROFILES[pair["profile"]]
        src = pointio.read_points(pair["source_path"])
        tgt = pointio.read_points(pair["target_path"])
        rng = np.random.default_rng(idx)
        M = random_motion(rng, 2.0)
        src_moved = apply(M, src)
        T_gt = compose(pair["T"], invert_transform(M))
        live_server.engines[prof.name].expect(src_moved, tgt, T_gt)
        body = {
            "source": encode_point_array(src_moved, compression="zstd"),
            "target": encode_point_array(tgt, compression="zstd"),
            "profile": prof.name,
        }
        async with sem:
            r = await client.post("/register", json=body)
        assert r.status_code == 200, r.text
        res = r.json()
        T = check_result(res, default_solver(prof.name), True)
        re_deg, te_m = rotation_error_deg(T, T_gt), translation_error_m(T, T_gt)
        assert re_deg < prof.max_re_deg and te_m < prof.max_te_m, (pair["id"], re_deg, te_m)
        assert res["fitness"] > 0.3, (pair["id"], res["fitness"])
        return pair["id"], re_deg, te_m, res["timings_ms"]["total"]

    async with httpx.AsyncClient(base_url=live_server.url, timeout=300) as client:
        out = await asyncio.gather(*(one(i, p, client) for i, p in enumerate(real_pairs)))
    assert len(out) == len(real_pairs) >= 7
