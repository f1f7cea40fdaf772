"""Point-to-plane ICP and the lazily computed target normals."""

import numpy as np
import pytest

from model.geometry.icp import TargetIndex, estimate_normals, point_to_plane_icp
from model.geometry.metrics import rotation_error_deg, translation_error_m
from model.geometry.pointio import read_points
from model.geometry.preprocess import clean_points, voxel_downsample
from model.geometry.profiles import PROFILES
from model.geometry.transforms import compose, make_transform, quaternion_to_matrix


def test_normals_of_a_plane_are_its_normal():
    rng = np.random.default_rng(0)
    uv = rng.uniform(-1, 1, size=(500, 2))
    n = np.array([1.0, 2.0, 2.0]) / 3.0
    a = np.cross(n, [1, 0, 0]); a /= np.linalg.norm(a)
    b = np.cross(n, a)
    pts = uv[:, :1] * a + uv[:, 1:] * b + 0.3
    est = estimate_normals(pts)
    assert np.abs(np.abs(est @ n) - 1).max() < 1e-9


def test_lazy_normals_equal_the_full_computation():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(2000, 3)) * [3.0, 2.0, 0.2]
    full = estimate_normals(pts)
    index = TargetIndex(pts)
    rows = rng.integers(0, len(pts), size=700)  # with repeats
    got = index.normals(rows)
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", got, full[rows])), 1.0, atol=1e-9)
    assert index.n_normals == len(np.unique(rows))
    # asking again computes nothing new and returns the same vectors
    again = index.normals(rows[:100])
    np.testing.assert_array_equal(again, got[:100])
    assert index.n_normals == len(np.unique(rows))


def _small_motion(rng, deg: float, metres: float) -> np.ndarray:
    axis = rng.normal(size=3); axis /= np.linalg.norm(axis)
    half = np.radians(deg) / 2
    d = rng.normal(size=3); d /= np.linalg.norm(d)
    return make_transform(quaternion_to_matrix(np.r_[np.cos(half), np.sin(half) * axis]), d * metres)


@pytest.mark.parametrize("idx", range(7))
def test_icp_recovers_the_ground_truth_of_the_real_pairs(real_pairs, idx):
    """From the ground truth disturbed by a fifth of the rotation threshold and two
    voxels (what the solver leaves), ICP ends within a fifth of the profile's success
    thresholds, and reuses one TargetIndex."""
    pair = real_pairs[idx]
    prof = PROFILES[pair["profile"]]
    src, _ = voxel_downsample(clean_points(read_points(pair["source_path"])), prof.voxel_size)
    tgt, _ = voxel_downsample(clean_points(read_points(pair["target_path"])), prof.voxel_size)
    T_gt = np.asarray(pair["T_target_source"], np.float64)
    index = TargetIndex(tgt)
    rng = np.random.default_rng(idx)
    for _ in range(2):
        T0 = compose(_small_motion(rng, prof.max_re_deg / 5, 2 * prof.voxel_size), T_gt)
        res = point_to_plane_icp(src, index, T0, max_distance=6 * prof.voxel_size,
                                 min_distance=1.5 * prof.voxel_size)
        assert rotation_error_deg(res.T, T_gt) < prof.max_re_deg / 5
        assert translation_error_m(res.T, T_gt) < prof.max_te_m / 5
        assert 0.2 < res.fitness <= 1.0
    assert index.n_normals < len(tgt)  # only matched target points got normals
