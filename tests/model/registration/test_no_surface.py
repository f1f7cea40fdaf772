"""Scattered points are refused before the FPFH grid search (422 ``no_surface``, issue 15),
and no real scan is: the dev scans of ``shared/data`` and a pair of every synthetic sensor
merge on the coarse grid as surfaces do, far under the refusal's share."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from model.data.synthetic import SENSORS, make_pair
from model.geometry.pointio import read_points
from model.geometry.preprocess import voxel_downsample
from model.geometry.profiles import get_profile
from model.registration import fpfh_solver
from model.registration.config import FpfhConfig
from model.registration.errors import NoSurfaceError
from service.error_table import status_of

DATA = Path(__file__).resolve().parents[4] / "shared" / "data"
#: every real or synthetic scan keeps at most this share (measured: 0.4-6.6 %); refused over 0.5
SURFACE_MOST = 0.1
#: small enough that every cloud below is looked at (the default skips clouds it describes as they are)
LOOK_AT_ALL = FpfhConfig(max_described=100)


def scattered(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1e5, 1e5, (n, 3)).astype(np.float32)


def dev_scans() -> list[tuple[str, str, np.ndarray]]:
    scans, seen = [], set()
    for pair in json.loads((DATA / "pairs.json").read_text()):
        for path in (pair["source"], pair["target"]):
            if path not in seen:
                seen.add(path)
                scans.append((path, pair["profile"], read_points(DATA / path)))
    return scans


def check(points: np.ndarray, profile: str) -> float:
    vs = get_profile(profile).voxel_size
    voxels = voxel_downsample(points, vs)[0]
    fpfh_solver.check_surface((voxels,), vs, LOOK_AT_ALL)  # raises for a cloud it refuses
    return fpfh_solver.surface_shrink(voxels, vs)


def test_no_dev_scan_is_refused() -> None:
    scans = dev_scans()
    assert {p for _, p, _ in scans} == {"indoor", "outdoor"} and len(scans) >= 8
    for path, profile, points in scans:
        assert check(points, profile) < SURFACE_MOST, path


@pytest.mark.parametrize("sensor", sorted(SENSORS))
def test_no_synthetic_scan_of_any_sensor_is_refused(sensor: str) -> None:
    preset = SENSORS[sensor]
    pair = make_pair(preset.profile, 0, sensor=sensor, split=preset.split)
    for cloud in (pair.source, pair.target):
        assert check(cloud, preset.profile) < SURFACE_MOST, sensor


@pytest.mark.parametrize("profile", ["indoor", "outdoor"])
def test_scattered_points_are_refused_naming_the_cloud(profile: str) -> None:
    vs = get_profile(profile).voxel_size
    real = voxel_downsample(read_points(DATA / "kitti-00" / "000000.bin"), vs)[0]
    hostile = voxel_downsample(scattered(70_000, 1), vs)[0]
    assert len(hostile) == 70_000 > FpfhConfig().max_described  # every point its own voxel
    assert fpfh_solver.surface_shrink(hostile, vs) > 0.99
    with pytest.raises(NoSurfaceError) as exc:
        fpfh_solver.check_surface((real, hostile), vs, FpfhConfig())
    err = exc.value
    assert (err.code, err.field, status_of(err)) == ("no_surface", "target", 422)
    assert "target cloud's 70000 voxels" in err.message and "scattered" in err.message


def test_a_cloud_described_on_its_own_voxels_is_not_looked_at() -> None:
    vs = get_profile("outdoor").voxel_size
    small = voxel_downsample(scattered(5_000, 2), vs)[0]  # scattered, but cheap to describe as it is
    fpfh_solver.check_surface((small, small), vs, FpfhConfig())
    with pytest.raises(NoSurfaceError, match="source cloud"):
        fpfh_solver.check_surface((small, small), vs, LOOK_AT_ALL)


def test_the_count_reads_a_bounded_stride(monkeypatch) -> None:
    vs = get_profile("indoor").voxel_size
    big = voxel_downsample(scattered(300_000, 3), vs)[0]
    calls: list[int] = []
    real = fpfh_solver.voxel_downsample

    def spy(points, voxel_size, origin=None):
        calls.append(len(points))
        return real(points, voxel_size, origin)

    monkeypatch.setattr(fpfh_solver, "voxel_downsample", spy)
    assert fpfh_solver.surface_shrink(big, vs) > 0.99
    assert calls == [fpfh_solver._SURVEY_VOXELS]
