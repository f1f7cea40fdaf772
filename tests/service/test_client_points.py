"""Clouds on the client side (service/client_points.py): float64 loading of LAS / LAZ and
the re-centring of pairs in map coordinates before they become float32."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest

from model.geometry.lasio import write_las
from model.geometry.pointio import write_ply
from model.geometry.transforms import make_transform, transform_points, yaw_rotation
from service.client import Client
from service.client_points import RECENTRE_ABOVE_M, load_points64, shared_offset, uncentre
from tests.service.test_client import centroid_transform, wire_decode

UTM = np.array([512345.678, 4512345.432, 251.5])


def test_load_points64_keeps_las_precision(tmp_path) -> None:
    pts = np.random.default_rng(1).uniform(0, 50, (800, 3)) + UTM
    write_las(tmp_path / "a.laz", pts)
    got = load_points64(tmp_path / "a.laz")
    assert got.dtype == np.float64
    assert np.abs(got - pts).max() <= 0.0005 + 1e-9
    # float32, the wire type, would be about 0.25 m off at y = 4.5e6 m
    assert np.abs(got.astype(np.float32).astype(np.float64) - pts).max() > 0.05
    write_ply(tmp_path / "b.ply", pts[:10] - UTM)  # other formats: float32 on disk, widened
    assert load_points64(tmp_path / "b.ply").dtype == np.float64


def test_shared_offset_only_for_far_pairs() -> None:
    near = np.random.default_rng(2).normal(size=(100, 3)) * 50
    assert shared_offset(near, near + 1) is None
    far = near + [RECENTRE_ABOVE_M * 3, 0, 0]
    off = shared_offset(near, far)
    assert off is not None and np.all(off == np.round(off))  # whole metres
    assert np.abs(far - off).max() < 200  # the target's box centre goes to the origin


def test_uncentre_inverts_the_shift() -> None:
    rng = np.random.default_rng(3)
    T = make_transform(yaw_rotation(0.4), np.array([3.0, -2.0, 0.5]))
    src = rng.normal(size=(50, 3)) * 20 + UTM
    tgt = transform_points(T, src)
    c = np.round(UTM)
    # T' between the shifted clouds: (x - c) -> (y - c)
    T_shifted = np.eye(4)
    T_shifted[:3, :3] = T[:3, :3]
    T_shifted[:3, 3] = T[:3, 3] + T[:3, :3] @ c - c
    np.testing.assert_allclose(transform_points(T_shifted, src - c), tgt - c, atol=1e-6)
    np.testing.assert_allclose(uncentre(T_shifted, c), T, atol=1e-9)
    np.testing.assert_array_equal(uncentre(T, None), T)


@pytest.mark.parametrize("batch", [False, True])
def test_a_survey_pair_is_sent_near_the_origin_and_the_pose_comes_back_in_map_frames(tmp_path, batch) -> None:
    rng = np.random.default_rng(4)
    tgt = rng.uniform(0, 60, (2000, 3)) + UTM
    shift = np.array([1.25, -0.75, 0.125])
    src = tgt - shift  # T_target_source = translation by `shift`
    write_las(tmp_path / "src.laz", src)
    write_las(tmp_path / "tgt.laz", tgt)
    seen: list[dict] = []

    def answer(body: dict) -> dict:
        s, t = wire_decode(body["source"]), wire_decode(body["target"])
        seen.append({"max_abs": float(max(np.abs(s).max(), np.abs(t).max())), "origin": body["source"].get("origin")})
        T = centroid_transform(s, t)
        return {
            "T_target_source": T.tolist(),
            "fitness": 1.0,
            "inlier_rmse": 0.0,
            "solver": "stub",
            "refined": False,
            "model": {},
            "timings_ms": {},
            "request_id": "x",
        }

    def handler(request: httpx.Request) -> httpx.Response:
        body = json.loads(request.content)
        if request.url.path.endswith("/batch"):
            return httpx.Response(200, json={"results": [{"status": 200, "result": answer(p)} for p in body["pairs"]]})
        return httpx.Response(200, json=answer(body))

    with Client("http://stub", transport=httpx.MockTransport(handler)) as c:
        if batch:
            res = c.register_batch(
                [{"source": tmp_path / "src.laz", "target": tmp_path / "tgt.laz", "source_origin": UTM + [1, 2, 3]}]
            )[0]
        else:
            res = c.register(tmp_path / "src.laz", tmp_path / "tgt.laz", source_origin=UTM + [1, 2, 3])
    assert seen[0]["max_abs"] < 100  # float32 on the wire near the origin, not at 4.5e6 m
    assert (
        np.abs(np.asarray(seen[0]["origin"]) - ([1, 2, 3] + UTM - np.round((tgt.min(0) + tgt.max(0)) / 2))).max() < 1e-6
    )
    np.testing.assert_allclose(res.T_target_source[:3, 3], shift, atol=2e-3)  # LAS's 1 mm scale, averaged
    np.testing.assert_allclose(res.translation, res.T_target_source[:3, 3])
