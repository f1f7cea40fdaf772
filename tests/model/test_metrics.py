import numpy as np
import pytest

from model.geometry.metrics import (
    evaluate_pair,
    fitness_and_rmse,
    registration_recall,
    rotation_error_deg,
    translation_error_m,
)
from model.geometry.transforms import make_transform, quaternion_to_matrix


def rot_deg_about_z(deg):
    a = np.radians(deg)
    return quaternion_to_matrix([np.cos(a / 2), 0, 0, np.sin(a / 2)])


def test_errors_by_hand():
    T_gt = make_transform(np.eye(3), [1.0, 2.0, 3.0])
    T_pred = make_transform(rot_deg_about_z(10.0), [1.0, 2.0, 3.3])
    assert rotation_error_deg(T_pred, T_gt) == pytest.approx(10.0, abs=1e-9)
    assert translation_error_m(T_pred, T_gt) == pytest.approx(0.3, abs=1e-12)


def grid_cloud():
    g = np.arange(10, dtype=np.float64) * 0.2
    return np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)  # 1000 points, 0.2 m apart


def test_perfect_pose_has_f1_one_and_zero_rmse():
    X = grid_cloud()
    T = make_transform(rot_deg_about_z(30), [0.5, -0.2, 1.0])
    Y = (X @ T[:3, :3].T) + T[:3, 3]
    m = evaluate_pair(T, T, X, Y, "indoor")
    assert m.success and m.rmse_m == pytest.approx(0.0, abs=1e-12)
    assert m.precision == 1.0 and m.recall == 1.0 and m.f1 == 1.0
    assert m.n_gt_correspondences == 1000


def test_translated_pose_by_hand():
    # target = source; prediction off by 0.05 m along x (tau indoor 0.10 m):
    X = grid_cloud()
    T_pred = make_transform(np.eye(3), [0.05, 0, 0])
    m = evaluate_pair(T_pred, np.eye(4), X, X, "indoor")
    assert m.rmse_m == pytest.approx(0.05, abs=1e-12)
    assert m.success and m.te_m == pytest.approx(0.05)
    # every moved point is within 0.05 of its own original (the nearest), so P = all,
    # and the ground truth agrees (distance 0): precision = recall = 1
    assert m.f1 == pytest.approx(1.0)
    # off by 0.15 m: nearest target point of x+0.15 is x+0.2 (0.05 away) for all but the
    # last x layer, but under the ground truth x is 0.2 from x+0.2 -> wrong correspondences
    m2 = evaluate_pair(make_transform(np.eye(3), [0.15, 0, 0]), np.eye(4), X, X, "indoor")
    assert m2.precision == 0.0 and m2.f1 == 0.0
    assert m2.rmse_m == pytest.approx(0.15)


def test_failure_thresholds():
    X = grid_cloud()
    assert not evaluate_pair(make_transform(rot_deg_about_z(16), [0, 0, 0]), np.eye(4), X, X, "indoor").success
    assert evaluate_pair(make_transform(rot_deg_about_z(14), [0, 0, 0]), np.eye(4), X, X, "indoor").success
    assert not evaluate_pair(make_transform(np.eye(3), [0.31, 0, 0]), np.eye(4), X, X, "indoor").success
    assert not evaluate_pair(make_transform(rot_deg_about_z(6), [0, 0, 0]), np.eye(4), X, X, "outdoor").success
    assert evaluate_pair(make_transform(np.eye(3), [0.59, 0, 0]), np.eye(4), X, X, "outdoor").success


def test_no_overlap():
    X = grid_cloud()
    m = evaluate_pair(np.eye(4), np.eye(4), X, X + 100.0, "indoor")
    assert m.n_gt_correspondences == 0 and np.isnan(m.rmse_m) and m.f1 == 0.0


def test_fitness_and_rmse():
    X = grid_cloud()
    f, r = fitness_and_rmse(X, X, make_transform(np.eye(3), [0.03, 0, 0]), 0.1)
    assert f == 1.0 and r == pytest.approx(0.03)
    f, r = fitness_and_rmse(X, X + 10, np.eye(4), 0.1)
    assert f == 0.0 and np.isnan(r)


def test_registration_recall():
    X = grid_cloud()
    ok = evaluate_pair(np.eye(4), np.eye(4), X, X, "indoor")
    bad = evaluate_pair(make_transform(np.eye(3), [1, 0, 0]), np.eye(4), X, X, "indoor")
    assert registration_recall([ok, bad, ok, ok]) == 0.75
    assert registration_recall([]) == 0.0
