"""The information matrix of an alignment: GTSAM's tangent convention, frame changes,
free directions, and agreement with the spread of ICP poses under synthetic noise."""

from __future__ import annotations

import numpy as np
import pytest

from model.geometry.icp import TargetIndex, point_to_plane_icp
from model.geometry.preprocess import prepare_pair
from model.geometry.profiles import PROFILES
from model.registration.information import (
    PoseInformation,
    adjoint,
    in_source_frame,
    pose_information,
    se3_exp,
    se3_log,
)

# a room: floor, four walls, two boxes (origin, edge a, edge b of each rectangle)
_ROOM = [
    ((0, 0, 0), (4, 0, 0), (0, 3, 0)),
    ((0, 0, 0), (4, 0, 0), (0, 0, 2.5)),
    ((0, 0, 0), (0, 3, 0), (0, 0, 2.5)),
    ((4, 0, 0), (0, 3, 0), (0, 0, 2.5)),
    ((1, 1, 0), (0.8, 0, 0), (0, 0, 0.7)),
    ((1, 1, 0.7), (0.8, 0, 0), (0, 0.6, 0)),
    ((1, 1, 0), (0, 0.6, 0), (0, 0, 0.7)),
    ((2.5, 2, 0), (0, 0.5, 0), (0, 0, 1.2)),
    ((2.5, 2, 1.2), (0.4, 0, 0), (0, 0.5, 0)),
]


def room(rng: np.random.Generator, n: int, noise: float, planes=_ROOM) -> np.ndarray:
    """(n, 3) points on the rectangles, area-weighted, with isotropic Gaussian noise."""
    P = np.asarray(planes, np.float64)
    areas = np.linalg.norm(np.cross(P[:, 1], P[:, 2]), axis=1)
    k = rng.choice(len(P), n, p=areas / areas.sum())
    u, v = rng.uniform(size=(2, n))
    pts = P[k, 0] + u[:, None] * P[k, 1] + v[:, None] * P[k, 2]
    return pts + rng.normal(scale=noise, size=pts.shape)


def test_the_tangent_maps_are_gtsams_pose3_expmap_logmap_and_adjoint() -> None:
    gtsam = pytest.importorskip("gtsam")
    rng = np.random.default_rng(0)
    for _ in range(10):
        xi = rng.normal(size=6) * 0.8
        P = gtsam.Pose3.Expmap(xi)
        np.testing.assert_allclose(se3_exp(xi), P.matrix(), atol=1e-12)
        np.testing.assert_allclose(se3_log(P.matrix()), gtsam.Pose3.Logmap(P), atol=1e-12)
        np.testing.assert_allclose(adjoint(P.matrix()), P.AdjointMap(), atol=1e-12)


def test_a_source_frame_moved_far_away_carries_the_information_by_the_adjoint() -> None:
    rng = np.random.default_rng(1)
    tgt = room(rng, 8000, 0.003)
    T = se3_exp(np.array([0.05, -0.02, 0.3, 0.4, 0.1, -0.2]))
    src = (room(rng, 8000, 0.003) - T[:3, 3]) @ T[:3, :3]
    index = TargetIndex(tgt)
    near = pose_information(src, index, T, 0.075)
    # the same clouds, the source written in a frame 1000 km away: x' = x - d, T' = T Trans(d)
    d = np.array([1.0e6, -7.0e5, 50.0])
    D = np.eye(4)
    D[:3, 3] = d
    far = pose_information(src - d, index, T @ D, 0.075)
    expected = in_source_frame(far, d)  # back to the near frame: must be the near answer
    assert near.covariance is not None and expected.covariance is not None
    np.testing.assert_allclose(expected.covariance, near.covariance, rtol=1e-3, atol=1e-12)
    np.testing.assert_allclose(np.sqrt(np.diag(near.covariance))[:3], np.sqrt(np.diag(far.covariance))[:3], rtol=1e-3)


def test_a_single_plane_shows_its_three_free_directions() -> None:
    rng = np.random.default_rng(2)
    floor = [((0, 0, 0), (6, 0, 0), (0, 6, 0))]
    tgt, src = room(rng, 20000, 0.002, floor), room(rng, 20000, 0.002, floor)
    info = pose_information(src, TargetIndex(tgt), np.eye(4), 0.075)
    free = info.free_directions()
    assert free.shape == (3, 6)
    # spanned by the in-plane translations (v_x, v_y) and the spin about the normal (omega_z,
    # coupled to v through the lever arm to the frame's origin)
    span = np.linalg.svd(free)[2][:3]
    for axis in (2, 3, 4):
        e = np.zeros(6)
        e[axis] = 1.0
        assert np.linalg.norm(span @ e) > 0.7
    for axis in (0, 1, 5):  # tilt and height are constrained
        e = np.zeros(6)
        e[axis] = 1.0
        assert np.linalg.norm(span @ e) < 0.3


def test_too_few_matches_give_zero_information() -> None:
    rng = np.random.default_rng(3)
    info = pose_information(room(rng, 2000, 0.0), TargetIndex(room(rng, 2000, 0.0) + 50.0), np.eye(4), 0.075)
    assert info.n_residuals < 7 and info.covariance is None and not info.information.any()
    assert isinstance(info, PoseInformation)


@pytest.mark.slow
def test_the_covariance_matches_the_spread_of_icp_poses_under_sensor_noise() -> None:
    """Monte Carlo: both clouds redrawn with 5 mm noise, ICP as the pipeline runs it; the
    predicted covariance against the empirical one of the pose errors (benchmark:
    benchmarks/information_monte_carlo.py, docs/information.md)."""
    prof = PROFILES["indoor"]
    vs = prof.voxel_size
    rng = np.random.default_rng(4)
    T_gt = se3_exp(np.array([0.1, -0.2, 0.3, 0.5, -0.3, 0.2]))
    errors, covs = [], []
    for _ in range(24):
        tgt = room(rng, 15000, 0.005)
        src = (room(rng, 15000, 0.005) - T_gt[:3, 3]) @ T_gt[:3, :3]
        pair = prepare_pair(src, tgt, prof)
        index = TargetIndex(pair.target.voxels)
        start = T_gt @ se3_exp(rng.normal(scale=[0.01] * 3 + [0.02] * 3))
        res = point_to_plane_icp(pair.source.voxels, index, start, 4.5 * vs, 1.5 * vs, coarse_radius=3 * vs)
        info = pose_information(pair.source.voxels, index, res.T, 1.5 * vs)
        assert info.covariance is not None
        errors.append(se3_log(np.linalg.inv(T_gt) @ res.T))  # T = T_gt Exp(e): GTSAM's convention
        covs.append(info.covariance)
    E, C = np.array(errors), np.array(covs)
    nees = float(np.mean([e @ np.linalg.solve(c, e) for e, c in zip(E, C)]))
    assert 6 / 2.5 < nees < 6 * 2.5, nees  # 6 when consistent (measured 7.8 at 5 mm, 30 trials)
    ratio = np.sqrt(np.diag(np.cov(E.T)) / np.diag(C.mean(axis=0)))
    assert np.all((ratio > 0.5) & (ratio < 2.0)), ratio
