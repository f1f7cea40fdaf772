"""LAS / LAZ end to end: multipart uploads to the service, the header's count checked before
reading, and ``equigspr register`` on survey tiles in map coordinates."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from model.geometry.lasio import write_las
from model.geometry.metrics import rotation_error_deg
from model.geometry.transforms import make_transform, transform_points, yaw_rotation
from service import client_cli
from service.client_points import load_points64
from service.local import LocalRegistrar

from .fakes import make_settings, oracle_engines, running_app
from .test_api_contract import check_result, make_pair

UTM = np.array([512345.0, 4512345.0, 250.0])


@pytest.mark.anyio
@pytest.mark.parametrize("ext", ["las", "laz"])
async def test_a_las_pair_uploads(tmp_path: Path, ext: str) -> None:
    src, tgt, T = make_pair(6)
    engines = oracle_engines()
    # the oracle knows the clouds as the service decodes them: LAS keeps 1 mm, so announce those
    for name, pts in (("s", src), ("t", tgt)):
        write_las(tmp_path / f"{name}.{ext}", pts, scale=0.001)
    from model.geometry.pointio import read_points

    engines["indoor"].expect(read_points(tmp_path / f"s.{ext}"), read_points(tmp_path / f"t.{ext}"), T)
    files = {
        n: (f"{k}.{ext}", (tmp_path / f"{k}.{ext}").read_bytes(), "application/octet-stream")
        for n, k in (("source", "s"), ("target", "t"))
    }
    async with running_app(make_settings(), engines) as (client, _):
        r = await client.post("/register/upload", files=files, data={"solver": "regression", "refine": "false"})
        assert r.status_code == 200, r.text
        np.testing.assert_allclose(check_result(r.json(), "regression", False), T, atol=1e-4)


@pytest.mark.anyio
async def test_a_las_header_over_the_limit_is_refused_before_reading(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    write_las(tmp_path / "big.laz", rng.uniform(0, 10, (3000, 3)))
    write_las(tmp_path / "ok.laz", rng.uniform(0, 10, (500, 3)))
    big = (tmp_path / "big.laz").read_bytes()
    async with running_app(make_settings(max_points=2000)) as (client, _):
        for data in (big, big[: len(big) // 3]):  # whole, and cut: the header alone decides
            r = await client.post(
                "/register/upload",
                files={"source": ("big.laz", data), "target": ("ok.laz", (tmp_path / "ok.laz").read_bytes())},
            )
            assert r.status_code == 422, r.text
            err = r.json()["error"]
            assert err["code"] == "too_many_points" and err["field"] == "source" and "3000" in err["message"]


def survey_tiles(tmp_path: Path) -> tuple[Path, Path, np.ndarray]:
    """Two LAZ tiles of one scene at UTM coordinates (y = 4.5e6 m: past the service's
    coordinate limit, and 0.5 m coarse in float32), 2 m and 8 degrees apart, and the pose
    (in the map frame) that maps the first onto the second."""
    rng = np.random.default_rng(8)
    ground = np.c_[rng.uniform(-25, 25, 6000), rng.uniform(-25, 25, 6000), rng.normal(0, 0.02, 6000)]
    walls = [np.c_[rng.uniform(-25, 25, 2000), np.full(2000, y), rng.uniform(0, 6, 2000)] for y in (-12.0, 15.0)]
    block = np.c_[np.full(2000, 9.0), rng.uniform(-12, 15, 2000), rng.uniform(0, 4, 2000)]
    poles = np.concatenate(
        [
            np.c_[
                np.full(300, x) + rng.normal(0, 0.1, 300),
                np.full(300, y) + rng.normal(0, 0.1, 300),
                rng.uniform(0, 5, 300),
            ]
            for x, y in ((-10, 3), (4, -6), (-3, 10), (15, 5))
        ]
    )
    world = np.concatenate([ground, *walls, block, poles])
    T_local = make_transform(yaw_rotation(np.radians(8.0)), np.array([2.0, -0.5, 0.05]))
    target = world + UTM
    # source = the scene seen from the moved sensor, in the same map frame: T maps it onto the target
    C = make_transform(np.eye(3), UTM)
    T_map = C @ T_local @ np.linalg.inv(C)
    source = transform_points(np.linalg.inv(T_map), target)
    write_las(tmp_path / "a.laz", source)
    write_las(tmp_path / "b.laz", target)
    return tmp_path / "a.laz", tmp_path / "b.laz", T_map


def assert_map_pose(T: np.ndarray, T_map: np.ndarray, max_deg: float, max_m: float) -> None:
    """The rotation, and the pose's error at the scene (not at the map origin, 4.5e6 m away,
    where a tiny rotation error moves points far)."""
    assert rotation_error_deg(T, T_map) < max_deg, rotation_error_deg(T, T_map)
    moved = T[:3, :3] @ UTM + T[:3, 3] - (T_map[:3, :3] @ UTM + T_map[:3, 3])
    assert np.linalg.norm(moved) < max_m, np.linalg.norm(moved)


def test_register_survey_tiles_in_map_coordinates(tmp_path: Path, capsys) -> None:
    """``equigspr register`` re-centres the pair in float64 before float32: the pose comes
    back in the map frame to a few mm. (Narrowed to float32 without the shared re-centring,
    the same tiles gave 0.26 deg and 10 cm.)"""
    a, b, T_map = survey_tiles(tmp_path)
    rc = client_cli.main(["register", str(a), str(b), "--profile", "outdoor", "--json", "--threads", "2"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert_map_pose(np.asarray(json.loads(out)["T_target_source"]), T_map, 0.05, 0.02)


def test_the_in_process_registrar_reads_survey_tiles_in_float64(tmp_path: Path) -> None:
    """``LocalRegistrar`` (and so in-process ``equigspr odometry``, which passes it the file
    paths) keeps LAS / LAZ in float64 for the pipeline's local frame: the tiles register as
    well as the same scene near the origin (read as float32, as it did before, they give
    ten times the rotation error: ``benchmarks/las_map_coordinates.py``)."""
    a, b, T_map = survey_tiles(tmp_path)
    with LocalRegistrar(threads=2) as reg:
        far = reg.register(a, b, profile="outdoor")
        C = make_transform(np.eye(3), -UTM)  # the same scene near the origin, for reference
        near = reg.register(load_points64(a) - UTM, load_points64(b) - UTM, profile="outdoor")
    assert_map_pose(far.T_target_source, T_map, 0.01, 0.01)
    T_near = np.linalg.inv(C) @ near.T_target_source @ C  # back in the map frame
    assert rotation_error_deg(far.T_target_source, T_near) < 0.005
