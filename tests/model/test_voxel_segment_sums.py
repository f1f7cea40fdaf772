"""The voxel grid sums its segments in blocks (GIL holds bounded, issue 15) and its output
is bit for bit that of one ``np.add.reduceat`` call: training's cached pool and the
descriptors must not change."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import model.geometry.preprocess as preprocess
from model.geometry.pointio import read_points

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"


@pytest.mark.parametrize("block", [1, 7, 65536])
def test_block_sums_are_one_reduceat_bit_for_bit(block: int) -> None:
    rng = np.random.default_rng(0)
    values = rng.normal(0, 1e3, (100_000, 3))
    starts = np.r_[0, np.flatnonzero(rng.random(len(values) - 1) < 0.6) + 1]  # segments of 1 to many rows
    got = preprocess._segment_sums(values, starts, block)
    assert np.array_equal(got, np.add.reduceat(values, starts, axis=0))


def _one_call(values: np.ndarray, starts: np.ndarray, block: int = 0) -> np.ndarray:
    return np.add.reduceat(values, starts, axis=0)


@pytest.mark.parametrize(
    "cloud, voxel",
    [
        ("scattered", 0.05),  # every point its own voxel: 150k segments, three blocks
        ("kitti", 0.3),  # a real scan: a surface's voxels
    ],
)
def test_voxel_downsample_is_unchanged_by_the_blocks(monkeypatch, cloud: str, voxel: float) -> None:
    if cloud == "scattered":
        points = np.random.default_rng(1).uniform(-1e3, 1e3, (150_000, 3)).astype(np.float32)
    else:
        points = read_points(DATA / "kitti-00" / "000000.bin")
    for origin in (None, points[:100].astype(np.float64).mean(axis=0)):
        blocked = preprocess.voxel_downsample(points, voxel, origin)
        with monkeypatch.context() as m:
            m.setattr(preprocess, "_segment_sums", _one_call)
            reference = preprocess.voxel_downsample(points, voxel, origin)
        assert len(blocked[0]) == len(reference[0])
        assert np.array_equal(blocked[0], reference[0]) and np.array_equal(blocked[1], reference[1])
    if cloud == "scattered":
        assert len(blocked[0]) > 2 * preprocess._SEGMENT_BLOCK
