"""Over HTTP: the profile is inferred when omitted, refused when it clearly does not fit,
and a line or a plane is refused as degenerate geometry (issue 18, part A)."""

from __future__ import annotations

import numpy as np
import pytest

from model.geometry.pointio import read_points
from service.codecs import encode_point_array

from .fakes import box_scene, make_settings, oracle_engines, running_app

pytestmark = pytest.mark.anyio


def body(src: np.ndarray, tgt: np.ndarray, **kw) -> dict:
    return {"source": encode_point_array(src), "target": encode_point_array(tgt), "refine": False, **kw}


def line(n: int = 20000) -> np.ndarray:
    t = np.random.default_rng(0).uniform(0, 10, size=(n, 1))
    return (t * np.array([[0.6, 0.8, 0.0]]) + [1.0, 2.0, 0.5]).astype(np.float32)


def plane(n: int = 20000) -> np.ndarray:
    uv = np.random.default_rng(1).uniform(-3, 3, size=(n, 2))
    return np.c_[uv, 0.3 * uv[:, 1]].astype(np.float32)


async def test_a_20k_point_line_source_is_422_degenerate_geometry_naming_source_and_directions() -> None:
    room = box_scene(np.random.default_rng(2))
    async with running_app(make_settings()) as (client, _):
        r = await client.post("/register", json=body(line(), room, profile="indoor"))
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["code"] == "degenerate_geometry" and err["field"].startswith("source")
    assert "line" in err["message"] and "translation along" in err["message"] and "rotation about" in err["message"]


async def test_a_plane_target_is_422_degenerate_geometry_naming_the_target() -> None:
    room = box_scene(np.random.default_rng(3))
    async with running_app(make_settings()) as (client, _):
        r = await client.post("/register", json=body(room, plane()))
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["code"] == "degenerate_geometry" and err["field"].startswith("target") and "plane" in err["message"]


async def test_a_kitti_pair_named_indoor_is_422_profile_mismatch_and_runs_no_model(real_pairs) -> None:
    pair = next(p for p in real_pairs if p["id"] == "outdoor-5-0")
    src, tgt = read_points(pair["source_path"]), read_points(pair["target_path"])
    engines = oracle_engines()
    async with running_app(make_settings(), engines) as (client, _):
        before = {k: len(e.calls) for k, e in engines.items()}
        r = await client.post("/register", json=body(src, tgt, profile="indoor"))
        after = {k: len(e.calls) for k, e in engines.items()}
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["code"] == "profile_mismatch" and err["field"] == "profile" and "outdoor" in err["message"]
    assert before == after  # refused before preprocessing: no network ran


async def test_a_kitti_pair_without_a_profile_runs_the_outdoor_model(real_pairs) -> None:
    pair = next(p for p in real_pairs if p["id"] == "outdoor-1-0")
    src, tgt = read_points(pair["source_path"]), read_points(pair["target_path"])
    engines = oracle_engines()
    engines["outdoor"].expect(src, tgt, pair["T"])
    async with running_app(make_settings(), engines) as (client, _):
        before = {k: len(e.calls) for k, e in engines.items()}
        r = await client.post("/register", json=body(src, tgt))
        after = {k: len(e.calls) for k, e in engines.items()}
    assert after["outdoor"] == before["outdoor"] + 1 and after["indoor"] == before["indoor"]
    if r.status_code == 200:  # the answer itself is the verification stage's to give
        assert r.json()["profile"] == "outdoor"
