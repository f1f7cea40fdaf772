import numpy as np
import pytest

from model.geometry.preprocess import (
    MIN_POINTS,
    N_POINTS,
    TooFewPointsError,
    clean_points,
    order_by_range,
    prepare_cloud,
    prepare_pair,
    select_indices,
    voxel_downsample,
)
from model.geometry.profiles import PROFILES, get_profile
from model.geometry.transforms import random_transform, transform_points


def ranges(c, origin=np.zeros(3)):
    return np.linalg.norm(c.caller_points.astype(np.float64) - origin, axis=1)


def test_clean_points_drops_invalid():
    p = np.array([[1, 2, 3], [np.nan, 0, 0], [0, 0, 0], [np.inf, 1, 1], [0, 0, 1e-9], [-1, -2, -3]], np.float32)
    out = clean_points(p)
    np.testing.assert_array_equal(out, p[[0, 4, 5]])


def test_bad_shapes_rejected():
    with pytest.raises(ValueError, match="shape"):
        clean_points(np.zeros((5, 4)))
    with pytest.raises(ValueError, match="shape"):
        clean_points(np.zeros(5))


def test_voxel_downsample_by_hand():
    p = np.array([[0.01, 0.01, 0.01], [0.03, 0.03, 0.03], [0.26, 0.0, 0.0], [-0.01, 0, 0]], np.float32)
    c, keys = voxel_downsample(p, 0.05)
    assert len(c) == 3 and len(np.unique(keys)) == 3
    assert any(np.allclose(row, [0.02, 0.02, 0.02]) for row in c)  # centroid of the first two
    assert any(np.allclose(row, [-0.01, 0, 0]) for row in c)  # negative side is its own voxel


def _voxels_by_reference(p: np.ndarray, v: float) -> tuple[np.ndarray, np.ndarray]:
    """Centroids in lexicographic order of the integer voxel coordinates, and those coordinates."""
    grid = np.floor(p.astype(np.float64) / v).astype(np.int64)
    ug, inv = np.unique(grid, axis=0, return_inverse=True)  # lexicographic rows
    inv = inv.reshape(-1)
    sums = np.zeros((len(ug), 3))
    np.add.at(sums, inv, p.astype(np.float64))
    return sums / np.bincount(inv)[:, None], ug


@pytest.mark.parametrize(
    "extent,voxel",
    [
        (3.0, 0.05),  # 6 bits per axis: two 16-bit radix passes
        (0.5, 0.05),  # 4 bits per axis: one pass
        (2e4, 0.05),  # 19 bits per axis: the int64 sort
        (2e6, 0.05),  # 26 bits per axis: np.unique rows, hashed keys
    ],
)
def test_voxel_downsample_equals_a_reference(rng, extent, voxel):
    p = rng.uniform(-extent / 2, extent / 2, size=(20000, 3)).astype(np.float32)
    p = np.concatenate([p, p[:5000] + 1e-4])  # shared voxels
    c, keys = voxel_downsample(p, voxel)
    ref, ug = _voxels_by_reference(p, voxel)
    np.testing.assert_allclose(c, ref, rtol=1e-6, atol=1e-6 * extent)
    if extent < 1e6:
        g = ug & ((1 << 21) - 1)  # absolute coordinates, wrapped to 21 bits per axis
        np.testing.assert_array_equal(keys, (g[:, 0] << 42) | (g[:, 1] << 21) | g[:, 2])
    else:  # a spatial hash of the voxel coordinates
        np.testing.assert_array_equal(keys, (ug[:, 0] * 73856093) ^ (ug[:, 1] * 19349663) ^ (ug[:, 2] * 83492791))


@pytest.mark.parametrize(
    "points",
    [
        [[0.31, -0.2, 5.0]],  # one point
        [[0.01, 0.01, 0.01], [0.02, 0.03, 0.04]],  # one voxel: every span 0
        [[0.0, 0.0, 0.0 + 1e-3], [0.0, 0.0, 3.2], [0.0, 0.0, -1.7]],  # one axis wide, two spans 0
    ],
)
def test_voxel_downsample_degenerate_extents(points):
    p = np.asarray(points, np.float32)
    c, keys = voxel_downsample(p, 0.05)
    ref, ug = _voxels_by_reference(p, 0.05)
    np.testing.assert_allclose(c, ref, rtol=1e-6, atol=1e-7)
    g = ug & ((1 << 21) - 1)
    np.testing.assert_array_equal(keys, (g[:, 0] << 42) | (g[:, 1] << 21) | g[:, 2])


def test_radix_order_is_a_stable_argsort(rng):
    from model.geometry.preprocess import _radix_order

    for bits in (5, 16, 17, 32):
        key = rng.integers(0, 1 << bits, size=50000, dtype=np.int64)
        key[::2] = key[1::2]  # ties: stability matters
        assert bits <= 16 or key.max() >= 1 << 16  # the high pass has work to do
        np.testing.assert_array_equal(_radix_order(key, bits), np.argsort(key, kind="stable"))


def test_voxel_and_sample_independent_of_row_order(rng):
    p = rng.uniform(-20, 20, size=(30000, 3)).astype(np.float32)
    a = prepare_cloud(p, "outdoor")
    b = prepare_cloud(p[rng.permutation(len(p))], "outdoor")
    np.testing.assert_allclose(a.points, b.points, atol=1e-5)


def test_select_indices_deterministic_and_seeded():
    keys = np.arange(5000, dtype=np.int64) * 7919
    a, b = select_indices(keys, 1024), select_indices(keys, 1024)
    np.testing.assert_array_equal(a, b)
    assert len(np.unique(a)) == 1024
    assert not np.array_equal(a, select_indices(keys, 1024, seed=3))


def test_order_by_range_descending_with_origin():
    p = np.array([[1, 0, 0], [5, 0, 0], [3, 0, 0]], np.float64)
    np.testing.assert_array_equal(order_by_range(p), [1, 2, 0])
    np.testing.assert_array_equal(order_by_range(p, origin=[5, 0, 0]), [0, 2, 1])


def test_padding_rule():
    rng = np.random.default_rng(0)
    p = rng.uniform(-5, 5, size=(300, 3)).astype(np.float32)  # 300 distinct 5 cm voxels
    c = prepare_cloud(p, "indoor")
    assert c.padded and c.points.shape == (N_POINTS, 3)
    m = len(c.voxels)
    assert m == 300
    counts = np.bincount(c.indices, minlength=m)
    # every point appears floor(N/m) or ceil(N/m) times
    assert set(np.unique(counts)) <= {N_POINTS // m, N_POINTS // m + 1}
    r = ranges(c)
    assert np.all(np.diff(r) <= 1e-5)  # still in descending range order
    # the padding is the nearest-index rule exactly
    ordered = np.unique(c.indices, return_index=True)
    first = c.indices[np.sort(ordered[1])]
    np.testing.assert_array_equal(c.indices, first[(np.arange(N_POINTS) * m) // N_POINTS])


def test_too_few_points():
    p = np.random.default_rng(1).uniform(-5, 5, size=(MIN_POINTS - 1, 3)).astype(np.float32)
    with pytest.raises(TooFewPointsError, match="at least 64"):
        prepare_cloud(p, "indoor")
    # invalid points do not count
    bad = np.vstack([p, np.full((100, 3), np.nan, np.float32), np.zeros((100, 3), np.float32)])
    with pytest.raises(TooFewPointsError):
        prepare_cloud(bad, "indoor")


def test_unknown_profile():
    with pytest.raises(ValueError, match="unknown profile"):
        get_profile("underwater")


def test_canonical_round_trip(rng):
    src = rng.uniform(-3, 3, size=(5000, 3)).astype(np.float32)
    tgt = rng.uniform(-3, 3, size=(5000, 3)).astype(np.float32) + 100.0
    pair = prepare_pair(src, tgt, "indoor")
    T = random_transform(rng, 10.0)
    np.testing.assert_allclose(pair.to_caller(pair.to_canonical(T)), T, atol=1e-9)
    # canonical clouds are centred
    np.testing.assert_allclose(pair.source.points.mean(0), 0, atol=1e-5)
    np.testing.assert_allclose(pair.target.points.mean(0), 0, atol=1e-5)
    # the canonical pose maps canonical source points exactly as T maps caller points
    Tc = pair.to_canonical(T)
    np.testing.assert_allclose(
        transform_points(Tc, pair.source.points.astype(np.float64)) + pair.target.centroid,
        transform_points(T, pair.source.caller_points.astype(np.float64)),
        atol=1e-4,
    )


@pytest.mark.parametrize("idx", range(7))
def test_real_clouds(real_pairs, idx):
    from model.geometry.pointio import read_points

    pair = real_pairs[idx]
    prof = PROFILES[pair["profile"]]
    src = read_points(pair["source_path"])
    tgt = read_points(pair["target_path"])
    prepared = prepare_pair(src, tgt, prof)
    for c, raw in ((prepared.source, src), (prepared.target, tgt)):
        assert c.points.shape == (N_POINTS, 3) and c.points.dtype == np.float32
        assert np.isfinite(c.points).all()
        assert not c.padded and len(np.unique(c.indices)) == N_POINTS  # real scans have plenty of voxels
        r = ranges(c)
        assert np.all(np.diff(r) <= 1e-4)  # descending range from the sensor origin
        np.testing.assert_allclose(c.points.mean(0), 0, atol=1e-4)
        # no (0, 0, 0) dropouts survive (small_gicp has ~5k of them)
        assert np.all(np.linalg.norm(c.caller_points, axis=1) > 1e-6)
        assert c.n_valid <= c.n_input == len(raw)
    # deterministic
    again = prepare_pair(src, tgt, prof)
    np.testing.assert_array_equal(again.source.points, prepared.source.points)
    np.testing.assert_array_equal(again.target.points, prepared.target.points)
    # the ground truth moved to the canonical frame and back is unchanged
    Tc = prepared.to_canonical(pair["T"])
    np.testing.assert_allclose(prepared.to_caller(Tc), pair["T"], atol=1e-9)
    assert np.allclose(Tc[:3, :3], pair["T"][:3, :3])  # centring never touches rotation


def test_small_gicp_zero_points_dropped(real_pairs):
    from model.geometry.pointio import read_points

    pair = next(p for p in real_pairs if p["id"] == "lidar-small-gicp")
    src = read_points(pair["source_path"])
    c = prepare_cloud(src, "outdoor")
    n_zero = int(np.sum(~src.any(axis=1)))
    assert n_zero > 1000 and c.n_valid == c.n_input - n_zero
