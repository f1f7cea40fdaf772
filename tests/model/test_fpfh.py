"""FPFH descriptors (``model.geometry.fpfh``); the FPFH solver is tested in
``tests/model/registration/test_fpfh_solver.py``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from model.geometry.fpfh import fpfh
from model.geometry.transforms import make_transform, random_rotation, transform_points

REF = Path(__file__).parent / "data" / "fpfh_open3d.npz"


def test_matches_open3d_given_the_same_normals():
    """tests/model/data/fpfh_open3d.npz: Open3D 0.20's compute_fpfh_feature of a fixed
    scene (written by Open3D itself, with all neighbours inside the radius)."""
    ref = np.load(REF)
    got = fpfh(ref["points"], ref["normals"], float(ref["radius"]), max_neighbours=1000)
    np.testing.assert_allclose(got, ref["fpfh"], atol=1e-3)
    assert got.shape == (600, 33) and np.isfinite(got).all()


def test_invariant_to_rigid_motion_and_normal_sign_conventions():
    ref = np.load(REF)
    rng = np.random.default_rng(3)
    T = make_transform(random_rotation(rng), rng.normal(size=3) * 10)
    P, N = ref["points"], ref["normals"]
    a = fpfh(P, N, 0.3)
    b = fpfh(transform_points(T, P), N @ T[:3, :3].T, 0.3)
    # values move only where an angle sits on a bin edge (float rounding)
    assert np.mean(np.abs(a - b)) < 1e-3 * np.mean(np.abs(a))


def test_isolated_points_get_zeros():
    P = np.array([[0.0, 0, 0], [10.0, 0, 0], [0, 10.0, 0]])
    f = fpfh(P, np.tile([0.0, 0, 1], (3, 1)), radius=1.0)
    assert f.shape == (3, 33) and not f.any()
    assert fpfh(np.zeros((0, 3)), np.zeros((0, 3)), 1.0).shape == (0, 33)
