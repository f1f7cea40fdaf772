"""The registration routes' own limits (issue 15): the deadline (504, a batch's pairs each),
the memory reservation grown once the point counts are known (a dense body refused with
503 before it is decoded), and every slot and byte given back whatever the outcome."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from service.budget import admission_cost, points_cost
from service.codecs import encode_point_array

from .fakes import GateEngine, apply, box_scene, make_settings, random_motion, running_app
from .test_api_errors import check_error

pytestmark = pytest.mark.anyio

RNG = np.random.default_rng(21)
TGT = box_scene(RNG, 3000)
SRC = apply(np.linalg.inv(random_motion(RNG, 0.5)), TGT)
GOOD = {"source": encode_point_array(SRC), "target": encode_point_array(TGT)}


def released(app) -> bool:
    return (app.state.budget.used, app.state.slots.busy, app.state.slots.waiting) == (0, 0, 0)


async def test_a_registration_past_its_deadline_is_504() -> None:
    gate = GateEngine("indoor")
    try:
        async with running_app(make_settings(request_timeout_s=0.3), {"indoor": gate}) as (client, app):
            t0 = asyncio.get_running_loop().time()
            r = await client.post("/register", json=GOOD)
            err = check_error(r, 504, "deadline_exceeded", None)
            assert "0.3 s" in err["message"] and asyncio.get_running_loop().time() - t0 < 5
            assert released(app)
            # a batch answers 200, each unfinished pair with its own 504
            r = await client.post("/register/batch", json={"pairs": [GOOD, GOOD]})
            assert r.status_code == 200
            assert [(x["status"], x["error"]["code"], x["error"]["field"]) for x in r.json()["results"]] == [
                (504, "deadline_exceeded", "pairs[0]"),
                (504, "deadline_exceeded", "pairs[1]"),
            ]
            assert released(app)
            assert (
                'equigspr_http_errors_total{code="deadline_exceeded",route="/register",status="504"} 1.0'
                in (await client.get("/metrics")).text
            )
    finally:
        gate.release()


async def test_a_body_denser_than_its_price_is_refused_before_decoding() -> None:
    """zstd of a constant cloud: a tiny body that declares many points. Admission takes it
    (priced as float32), the declared count does not fit the budget: 503 before decoding."""
    dense = np.zeros((200_000, 3), np.float32)
    body = {
        "source": encode_point_array(dense, compression="zstd"),
        "target": encode_point_array(dense, compression="zstd"),
    }
    budget = points_cost(300_000)  # room for a KITTI-sized pair's body, not for 400k points
    async with running_app(make_settings(memory_budget_bytes=budget)) as (client, app):
        r = await client.post("/register", json=body)
        err = check_error(r, 503, "over_capacity", None)
        assert "400000 points" in err["message"] and r.headers["retry-after"] == "1"
        assert released(app)
        assert (await client.post("/register", json=GOOD)).status_code == 200
        assert app.state.budget.peak <= budget and released(app)


async def test_the_reservation_covers_the_pipeline_then_shrinks(monkeypatch) -> None:
    """While a pair is registered its request holds its points' price (the body's is
    gone); nothing is held once it is answered."""
    seen: list[int] = []
    async with running_app(make_settings()) as (client, app):
        real = app.state.registrar.register

        async def spy(*a, **k):
            seen.append(app.state.budget.used)
            return await real(*a, **k)

        monkeypatch.setattr(app.state.registrar, "register", spy)
        r = await client.post("/register", json=GOOD)
        assert r.status_code == 200, r.text
    points = len(SRC) + len(TGT)
    assert seen == [points_cost(points)]
    assert points_cost(points) < admission_cost(len(str(GOOD)))


def _multipart(parts: list[tuple[str, bytes, str | None]]) -> tuple[bytes, str]:
    out = []
    for name, data, filename in parts:
        disp = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename else "")
        out.append(f"--B0UNDARY\r\nContent-Disposition: {disp}\r\n\r\n".encode() + data + b"\r\n")
    return b"".join(out) + b"--B0UNDARY--\r\n", "multipart/form-data; boundary=B0UNDARY"


async def test_a_compressed_pcd_bomb_is_refused_from_its_header() -> None:
    import tracemalloc

    from model.geometry import pointio

    from .hostile_payloads import pcd_lzf_bomb

    bomb = pcd_lzf_bomb(3_000_000)  # 36 MB of points in a 400 kB upload
    async with running_app(make_settings(max_points=100_000)) as (client, app):
        body, ctype = _multipart([("source", bomb, "bomb.pcd"), ("target", bomb, "bomb.pcd")])
        tracemalloc.start()
        r = await client.post("/register", content=body, headers={"content-type": ctype})
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        err = check_error(r, 422, "too_many_points", "source")
        assert "3000000 points" in err["message"] and peak < 8 * len(body) + 2_000_000
        assert released(app)
    # under the point limit it is read, zeros and all: the pipeline refuses it, not the reader
    small = pcd_lzf_bomb(50_000)
    assert pointio.probe_points(small).decode_bytes > 50_000 * 12


async def test_a_file_part_without_a_filename_is_read_by_its_content(tmp_path) -> None:
    from model.geometry import pointio

    pointio.write_ply(tmp_path / "s.ply", SRC)
    pointio.write_ply(tmp_path / "t.ply", TGT)
    body, ctype = _multipart(
        [
            ("source", (tmp_path / "s.ply").read_bytes(), None),
            ("target", (tmp_path / "t.ply").read_bytes(), None),
            ("refine", b"false", None),
        ]
    )
    async with running_app() as (client, app):
        r = await client.post("/register", content=body, headers={"content-type": ctype})
        assert r.status_code == 200, r.text
        assert r.json()["refined"] is False and released(app)
