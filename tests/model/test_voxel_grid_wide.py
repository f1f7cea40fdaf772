"""voxel_downsample on clouds wider than 2 million voxels per axis (the packed key does
not fit): the lexsort path gives exactly what np.unique(axis=0) gave, without holding the
GIL for seconds (issue 15: scattered points)."""

from __future__ import annotations

import threading
import time

import numpy as np

from model.geometry.preprocess import voxel_downsample


def _reference(points: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """The previous implementation of the wide path: np.unique over the grid rows."""
    grid = np.floor(points.astype(np.float64) / voxel).astype(np.int64)
    _, inv = np.unique(grid, axis=0, return_inverse=True)
    sk = inv.reshape(-1).astype(np.int64)
    order = np.argsort(sk, kind="stable")
    sk = sk[order]
    starts = np.flatnonzero(np.r_[True, sk[1:] != sk[:-1]])
    counts = np.diff(np.r_[starts, len(sk)]).astype(np.float64)
    sums = np.add.reduceat(points[order].astype(np.float64), starts, axis=0)
    ug = grid[order[starts]]
    keys = (ug[:, 0] * 73856093) ^ (ug[:, 1] * 19349663) ^ (ug[:, 2] * 83492791)
    return (sums / counts[:, None]).astype(np.float32), keys.astype(np.int64)


def test_wide_clouds_voxelise_exactly_as_before() -> None:
    rng = np.random.default_rng(3)
    pts = rng.uniform(-1e5, 1e5, (20_000, 3)).astype(np.float32)
    pts = np.concatenate([pts, pts[:5000] + 0.001, pts[:100]])  # shared voxels and exact duplicates
    rng.shuffle(pts)
    got, keys = voxel_downsample(pts, 0.05)
    want, want_keys = _reference(pts, 0.05)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(keys, want_keys)
    assert 20_000 <= len(got) < 25_000  # the offsets mostly share a voxel with their point


def test_wide_clouds_do_not_hold_the_gil() -> None:
    pts = np.random.default_rng(4).uniform(-1e5, 1e5, (300_000, 3)).astype(np.float32)
    done = threading.Event()
    worker = threading.Thread(target=lambda: (voxel_downsample(pts, 0.05), done.set()))
    worst, last = 0.0, time.perf_counter()
    worker.start()
    while not done.is_set():
        time.sleep(0.002)
        now = time.perf_counter()
        worst, last = max(worst, now - last), now
    worker.join()
    assert worst < 0.25, f"the main thread waited {worst:.2f} s for the GIL"
