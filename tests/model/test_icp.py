"""Point-to-plane ICP and the lazily computed target normals."""

import numpy as np
import pytest

from model.geometry.icp import TargetIndex, estimate_normals, point_to_plane_icp, smallest_eigenvectors
from model.geometry.metrics import rotation_error_deg, translation_error_m
from model.geometry.pointio import read_points
from model.geometry.preprocess import clean_points, voxel_downsample
from model.geometry.profiles import PROFILES
from model.geometry.transforms import compose, make_transform, quaternion_to_matrix


def test_normals_of_a_plane_are_its_normal():
    rng = np.random.default_rng(0)
    uv = rng.uniform(-1, 1, size=(500, 2))
    n = np.array([1.0, 2.0, 2.0]) / 3.0
    a = np.cross(n, [1, 0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    pts = uv[:, :1] * a + uv[:, 1:] * b + 0.3
    est = estimate_normals(pts)
    assert np.abs(np.abs(est @ n) - 1).max() < 1e-9


def _covariances(rng, q: int, spread) -> np.ndarray:
    nb = rng.standard_normal((q, 12, 3)) * np.asarray(spread)
    rot = np.linalg.qr(rng.standard_normal((q, 3, 3)))[0]
    nb = nb @ rot
    nb -= nb.mean(axis=1, keepdims=True)
    return np.swapaxes(nb, 1, 2) @ nb


@pytest.mark.parametrize("spread", [(1.0, 0.5, 0.01), (1.0, 0.8, 0.3), (5.0, 4.9, 1e-7), (1e-6, 2e-6, 3e-9)])
def test_closed_form_eigenvectors_equal_eigh(spread, monkeypatch):
    rng = np.random.default_rng(5)
    C = _covariances(rng, 3000, spread)
    ref = np.linalg.eigh(C)[1][:, :, 0]

    def no_fallback(*a, **k):
        raise AssertionError("the closed form fell back to eigh on well-separated roots")

    monkeypatch.setattr(np.linalg, "eigh", no_fallback)
    got = smallest_eigenvectors(C)
    monkeypatch.undo()
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-12)
    # eigenvectors up to sign; tolerance: the gap to the middle eigenvalue is large here
    assert np.abs(np.abs(np.einsum("ij,ij->i", got, ref)) - 1).max() < 1e-8
    lam = np.linalg.eigvalsh(C)[:, 0]
    resid = np.linalg.norm(np.einsum("qij,qj->qi", C, got) - lam[:, None] * got, axis=1)
    assert (resid <= 1e-9 * np.abs(C).reshape(len(C), 9).max(axis=1)).all()


def test_closed_form_eigenvectors_near_a_line_stay_accurate():
    """Nearly repeated smallest roots (line-like neighbourhoods): either the closed form
    is still accurate or the row falls back; never a direction that is off."""
    rng = np.random.default_rng(8)
    for gap in (1e-3, 1e-5, 1e-7, 1e-9):
        rot = np.linalg.qr(rng.standard_normal((2000, 3, 3)))[0]
        lam = np.stack([np.zeros(2000), np.full(2000, gap), np.ones(2000)], axis=1)
        C = np.einsum("qij,qj,qkj->qik", rot, lam, rot)
        got = smallest_eigenvectors(C)
        ref = rot[:, :, 0]  # the eigenvector of the 0 eigenvalue
        angle = np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", got, ref)), 0.0, 1.0))
        eigh_angle = np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", np.linalg.eigh(C)[1][:, :, 0], ref)), 0.0, 1.0))
        # as accurate as eigh (about 4e-8 rad here, 3e-7 at a gap of 1e-9), the arccos floor aside
        assert angle.max() <= max(2 * eigh_angle.max(), 1e-7), gap


def test_closed_form_eigenvectors_degenerate_inputs_give_unit_vectors():
    C = np.stack(
        [
            np.zeros((3, 3)),
            np.eye(3),
            np.diag([1.0, 0, 0]),
            np.diag([2.0, 1e-9, 0]),
            np.diag([1.0, 1.0, 0.0]),
            np.full((3, 3), np.nan),
            np.diag([1e300, 1e300, 1.0]),
        ]
    )
    got = smallest_eigenvectors(C)
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-12)
    # where the smallest eigenvalue is simple, it is the right axis
    np.testing.assert_allclose(np.abs(got[4]), [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(np.abs(got[6]), [0, 0, 1], atol=1e-12)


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
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    half = np.radians(deg) / 2
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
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
        res = point_to_plane_icp(src, index, T0, max_distance=6 * prof.voxel_size, min_distance=1.5 * prof.voxel_size)
        assert rotation_error_deg(res.T, T_gt) < prof.max_re_deg / 5
        assert translation_error_m(res.T, T_gt) < prof.max_te_m / 5
        assert 0.2 < res.fitness <= 1.0
    assert index.n_normals < len(tgt)  # only matched target points got normals


@pytest.mark.parametrize("idx", [0, 1, 2])  # the indoor fragments
def test_indoor_icp_converges_from_a_large_start_error(real_pairs, idx):
    """From 6 deg and 3.5 cm off, with the registration pipeline's radii (3 and 1.5 of
    the 5 cm spacing), ICP ends at the fixed point it reaches from the ground truth
    within its 30 iterations. With the robust scale at a third of the radius from the
    first iteration on, it crept and stopped up to 7 deg off. (That fixed point is
    1.4-1.5 deg from the ground truth on pairs 4 -> 0 and 4 -> 1; Open3D's ICP lands there
    too: benchmarks/icp_open3d_fixed_point.py.)"""
    pair = real_pairs[idx]
    prof = PROFILES[pair["profile"]]
    assert prof.name == "indoor"
    src, _ = voxel_downsample(clean_points(read_points(pair["source_path"])), prof.voxel_size)
    tgt, _ = voxel_downsample(clean_points(read_points(pair["target_path"])), prof.voxel_size)
    T_gt = np.asarray(pair["T_target_source"], np.float64)
    index = TargetIndex(tgt)
    radii = dict(max_distance=3 * prof.voxel_size, min_distance=1.5 * prof.voxel_size)
    fixed = point_to_plane_icp(src, index, T_gt, **radii).T
    rng = np.random.default_rng(100 + idx)
    for _ in range(2):
        res = point_to_plane_icp(src, index, compose(_small_motion(rng, 6.0, 0.035), T_gt), **radii)
        assert rotation_error_deg(res.T, fixed) < 0.1 and translation_error_m(res.T, fixed) < 0.005


def test_icp_shrinks_for_exactly_its_shrink_iterations():
    """The phase goes by count: radii where rounding leaves the last shrunk radius a hair
    above the minimum must not add a shrinking iteration (which would skip the
    convergence test and keep the shrinking phase's robust scale)."""
    rng = np.random.default_rng(4)
    pts = rng.normal(size=(3000, 3)) * [4.0, 3.0, 0.5]
    index = TargetIndex(pts)
    for max_d, min_d in [(0.3 * 3, 0.45), (0.2617 * 3, 0.45), (0.777, 0.1234)]:
        res = point_to_plane_icp(
            pts,
            index,
            np.eye(4),
            max_distance=max_d,
            min_distance=min_d,
            shrink_iterations=6,
            iterations=7,
            tolerance=1.0,
        )
        # a perfect start: iteration 7 is the first at the final radius and converges at once
        assert res.converged and res.iterations == 7, (max_d, min_d, res.iterations)


def test_coarse_radius_matches_the_coarse_subset_only_while_the_radius_is_large(monkeypatch):
    """Above ``coarse_radius`` a stride subset of ``coarse_points`` source points is
    matched, at and below it (and in the final phase) all of them; the pose is the same
    as without the coarse start on a well-posed cloud."""
    import model.geometry.icp as icp

    rng = np.random.default_rng(8)
    pts = rng.normal(size=(4000, 3)) * [4.0, 3.0, 1.0]
    T0 = make_transform(
        quaternion_to_matrix(np.array([0.999, 0.02, -0.03, 0.01]) / np.linalg.norm([0.999, 0.02, -0.03, 0.01])),
        np.array([0.05, -0.04, 0.02]),
    )
    seen: list[tuple[int, float]] = []
    real = icp._normal_equations

    def spy(moved, index, dist, scale, normals):
        seen.append((len(moved), dist))
        return real(moved, index, dist, scale, normals)

    monkeypatch.setattr(icp, "_normal_equations", spy)
    index = TargetIndex(pts)
    kw = dict(max_distance=1.6, min_distance=0.2, max_source_points=1000, coarse_points=250)
    res = point_to_plane_icp(pts, index, T0, coarse_radius=0.5, **kw)
    assert seen[0] == (250, 1.6)  # stride 4 of the 1000
    # the radius shrinks by 2**-0.5 per iteration: 1.6, 1.13, 0.8, 0.57 | 0.4, 0.28, then 0.2
    assert [n for n, _ in seen] == [250] * 4 + [1000] * (len(seen) - 4), seen
    assert len(seen) > 6 and all(d <= 0.5 for _, d in seen[4:])
    seen.clear()
    full = point_to_plane_icp(pts, TargetIndex(pts), T0, **kw)
    assert all(n == 1000 for n, _ in seen)
    assert rotation_error_deg(res.T, full.T) < 1e-3 and translation_error_m(res.T, full.T) < 1e-4
    assert rotation_error_deg(res.T, np.eye(4)) < 1e-3


def test_a_coarse_subset_with_too_few_matches_falls_back_to_all_points():
    """Where the stride subset finds fewer than 6 matches (here: only 12 odd source rows
    overlap the target), the iteration is redone with every point instead of stopping
    at the start pose."""
    rng = np.random.default_rng(0)
    u = rng.uniform(0, 1, (3, 300, 2))
    z = np.zeros(300)
    corner = np.concatenate([np.c_[u[0], z], np.c_[u[1][:, :1], z, u[1][:, 1:]], np.c_[z, u[2]]])
    shift = np.array([0.04, -0.03, 0.05])
    src = rng.uniform(5, 10, (1000, 3))
    src[1:24:2] = corner[rng.choice(len(corner), 12, replace=False)] - shift
    T_true = make_transform(np.eye(3), shift)
    for coarse_radius in (float("inf"), 0.3):
        res = point_to_plane_icp(
            src, TargetIndex(corner), np.eye(4), max_distance=0.6, min_distance=0.1, coarse_radius=coarse_radius
        )
        assert translation_error_m(res.T, T_true) < 1e-3, (coarse_radius, res)
