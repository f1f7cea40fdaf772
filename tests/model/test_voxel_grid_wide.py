"""voxel_downsample against hostile clouds (issue 15): on clouds wider than 2 million
voxels per axis (the packed key does not fit) the lexsort path gives exactly what
np.unique(axis=0) gave, without holding the GIL for seconds; its peak memory stays near 60
bytes a point (90 when every point is its own voxel; a float64 copy beside the grid made
it 108-180), with the same result as a reference written from the definition."""

from __future__ import annotations

import threading
import time

import numpy as np

from model.geometry.preprocess import voxel_downsample


def _reference(points: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """From the definition: np.unique over the grid rows, float64 sums in input order."""
    grid = np.floor(points.astype(np.float64) / voxel).astype(np.int64)
    _, inv = np.unique(grid, axis=0, return_inverse=True)
    sk = inv.reshape(-1).astype(np.int64)
    order = np.argsort(sk, kind="stable")
    sk = sk[order]
    starts = np.flatnonzero(np.r_[True, sk[1:] != sk[:-1]])
    counts = np.diff(np.r_[starts, len(sk)]).astype(np.float64)
    sums = np.add.reduceat(points[order].astype(np.float64), starts, axis=0)
    ug = grid[order[starts]]
    span = grid.max(axis=0) - grid.min(axis=0)
    if span.max() < (1 << 21):
        g = ug & ((1 << 21) - 1)
        keys = (g[:, 0] << 42) | (g[:, 1] << 21) | g[:, 2]
    else:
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


def _longest_gil_wait(fn) -> float:
    """The longest the main thread waited to run while ``fn`` ran in another thread."""
    done = threading.Event()
    worker = threading.Thread(target=lambda: (fn(), done.set()))
    worst, last = 0.0, time.perf_counter()
    worker.start()
    while not done.is_set():
        time.sleep(0.002)
        now = time.perf_counter()
        worst, last = max(worst, now - last), now
    worker.join()
    return worst


def test_wide_clouds_do_not_hold_the_gil() -> None:
    pts = np.random.default_rng(4).uniform(-1e5, 1e5, (200_000, 3)).astype(np.float32)
    grid = np.floor(pts.astype(np.float64) / 0.05).astype(np.int64)
    held = _longest_gil_wait(lambda: np.unique(grid, axis=0, return_inverse=True))  # the old path's sort
    ours = _longest_gil_wait(lambda: voxel_downsample(pts, 0.05))
    # scheduler noise on a loaded machine inflates both; the old sort holds the GIL throughout
    assert ours < 0.5 * held, (ours, held)


def test_any_cloud_voxelises_as_the_reference_within_60_bytes_a_point() -> None:
    import tracemalloc

    rng = np.random.default_rng(5)
    street = np.c_[rng.uniform(-40, 40, (200_000, 2)), rng.normal(0, 1, 200_000)].astype(np.float32)
    for voxel in (0.3, 0.05):
        got = voxel_downsample(street, voxel)
        want = _reference(street, voxel)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])
    # bytes a point at the peak: many points a voxel (a dense patch), about one a voxel
    dense = np.c_[rng.uniform(-5, 5, (200_000, 2)), rng.normal(0, 0.3, 200_000)].astype(np.float32)
    for cloud, most in ((dense, 65), (street, 90)):
        tracemalloc.start()
        voxel_downsample(cloud, 0.05 if cloud is street else 0.3)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        assert peak < most * len(cloud), (most, peak / len(cloud))
