"""The acceptance rules: fitness on a thinned source, where poses are compared."""

from __future__ import annotations

import numpy as np
import pytest

from model.geometry.metrics import fitness_and_rmse
from model.geometry.transforms import make_transform, quaternion_to_matrix
from model.registration import AcceptanceConfig, LowFitnessError, Pipeline
from model.registration.acceptance import check_fitness, nearest_rigid, poses_apart, score
from model.registration.pair_cache import PairCache

from .engines import load


def kitti(real_pairs):
    pair = next(p for p in real_pairs if p["profile"] == "outdoor" and "kitti" in p["source"])
    return pair, Pipeline("outdoor").prepare(*load(pair)).pair


def test_score_thins_the_source_evenly_and_matches_the_full_fitness(real_pairs):
    pair, prepared = kitti(real_pairs)
    config = AcceptanceConfig()
    src, tgt = prepared.source.local_voxels, prepared.target.local_voxels  # score works in the local frame
    T = prepared.to_local(pair["T"])
    n = len(src)
    assert n > 2 * config.fitness_max_points  # the case the bound is for
    stride = int(np.ceil(n / config.fitness_max_points))
    cache = PairCache(prepared)
    fit, rmse = score(prepared, T, cache, config)
    exact = fitness_and_rmse(src[::stride], tgt, T, prepared.profile.tau)
    assert (fit, rmse) == pytest.approx(exact, rel=1e-12)
    full, full_rmse = fitness_and_rmse(src, tgt, T, prepared.profile.tau)
    # an estimate of the full share: within a few standard errors of a 5000-sample share
    assert abs(fit - full) < 0.02 and abs(rmse - full_rmse) < 0.02 * full_rmse
    wrong = make_transform(np.eye(3), [5.0, 0.0, 0.0]) @ T
    assert score(prepared, wrong, cache, config)[0] < fit - 0.2
    every = score(prepared, T, cache, AcceptanceConfig(fitness_max_points=10 * n))
    assert every == pytest.approx((full, full_rmse), rel=1e-12)


def test_poses_apart_is_measured_where_the_scan_is():
    """Far from the caller's origin, two poses that move the scan by millimetres have
    translations a metre apart; ``poses_apart`` measures at the scan."""
    c = np.array([1000.0, 0.0, 0.0])  # the scan's centroid, 1 km out
    R = quaternion_to_matrix(np.array([np.cos(np.radians(0.03)), 0, 0, np.sin(np.radians(0.03))]))  # 0.06 deg
    Ta = np.eye(4)
    Tb = make_transform(R, c - R @ c + np.array([0.004, 0, 0]))  # about the centroid, then 4 mm
    re, te = poses_apart(Ta, Tb, c)
    assert np.linalg.norm(Ta[:3, 3] - Tb[:3, 3]) > 0.9  # what a translation difference would say
    assert re == pytest.approx(0.06, abs=1e-6) and te == pytest.approx(0.004, abs=1e-9)
    R20 = quaternion_to_matrix(np.array([np.cos(np.radians(10)), np.sin(np.radians(10)), 0, 0]))  # 20 deg
    re, te = poses_apart(Ta, make_transform(R20, c - R20 @ c), c)
    assert re == pytest.approx(20.0, abs=1e-6) and te < 1e-9  # apart by rotation only


def test_the_fitness_floor_and_the_rigid_projection():
    check_fitness(0.2, 0.2, 0.1)  # at the floor: returned
    with pytest.raises(LowFitnessError, match="19.9 % of the source lies within 0.1 m"):
        check_fitness(0.199, 0.2, 0.1)
    check_fitness(0.0, 0.0, 0.1)  # 0 disables the check
    rng = np.random.default_rng(0)
    T = make_transform(np.eye(3) + 1e-3 * rng.normal(size=(3, 3)), [1.0, 2.0, 3.0])
    P = nearest_rigid(T)
    np.testing.assert_allclose(P[:3, :3] @ P[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(P[:3, :3]) == pytest.approx(1.0) and np.allclose(P[:3, 3], [1, 2, 3])
    assert np.abs(P[:3, :3] - T[:3, :3]).max() < 3e-3
