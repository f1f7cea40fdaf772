import numpy as np
import pytest

from model.geometry.transforms import (
    canonical_quaternion,
    compose,
    invert_transform,
    is_rigid,
    make_transform,
    matrix_to_quaternion,
    quaternion_to_matrix,
    random_quaternion,
    random_rotation,
    random_transform,
    rotation_angle_deg,
    split_transform,
    transform_points,
    yaw_rotation,
)


def axis_angle_quaternion(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


def test_quaternion_matrix_round_trip_random(rng):
    q = random_quaternion(rng, 2000)
    assert np.all(q[:, 0] >= 0)
    R = quaternion_to_matrix(q)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_allclose(matrix_to_quaternion(R), q, atol=1e-12)


@pytest.mark.parametrize("angle", [np.pi, np.pi - 1e-9, np.pi - 1e-6, 1e-9, 0.0, np.pi / 2])
@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 2, 3), (-1, 0.5, 0.01)])
def test_round_trip_near_180_and_0(axis, angle):
    R = quaternion_to_matrix(axis_angle_quaternion(axis, angle))
    q = matrix_to_quaternion(R)
    assert abs(np.linalg.norm(q) - 1) < 1e-12 and q[0] >= 0
    np.testing.assert_allclose(quaternion_to_matrix(q), R, atol=1e-12)
    assert rotation_angle_deg(R) == pytest.approx(np.degrees(angle), abs=1e-6)


def test_180_degree_quaternion_is_the_axis():
    R = np.diag([1.0, -1.0, -1.0])  # 180 degrees about x
    q = matrix_to_quaternion(R)
    np.testing.assert_allclose(np.abs(q), [0, 1, 0, 0], atol=1e-15)


def test_hand_checked_rotation():
    # 90 degrees about z maps x to y
    R = quaternion_to_matrix(axis_angle_quaternion((0, 0, 1), np.pi / 2))
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(yaw_rotation(np.pi / 2), R, atol=1e-15)


def test_canonical_quaternion_flips_sign():
    np.testing.assert_allclose(canonical_quaternion([-2.0, 0, 0, 0]), [1, 0, 0, 0])
    np.testing.assert_allclose(canonical_quaternion([-0.5, 0.5, 0.5, 0.5]), [0.5, -0.5, -0.5, -0.5])


def test_random_rotation_is_uniform(rng):
    # Haar measure: the rotation angle has density (1 - cos a) / pi, mean pi/2 + 2/pi
    R = random_rotation(rng, 20000)
    a = np.radians(rotation_angle_deg(R))
    assert np.mean(a) == pytest.approx(np.pi / 2 + 2 / np.pi, abs=0.02)
    # and the image of a fixed vector is uniform on the sphere: mean ~ 0
    assert np.all(np.abs((R @ [0, 0, 1]).mean(axis=0)) < 0.03)


def test_inverse_and_composition(rng):
    A, B = random_transform(rng, 5.0), random_transform(rng, 5.0)
    assert is_rigid(A) and is_rigid(B)
    np.testing.assert_allclose(compose(A, invert_transform(A)), np.eye(4), atol=1e-12)
    x = rng.normal(size=(10, 3))
    np.testing.assert_allclose(
        transform_points(compose(A, B), x), transform_points(A, transform_points(B, x)), atol=1e-12
    )
    R, t = split_transform(A)
    np.testing.assert_allclose(make_transform(R, t), A)


def test_transform_points_keeps_float32():
    x = np.ones((4, 3), np.float32)
    assert transform_points(np.eye(4), x).dtype == np.float32


def test_is_rigid_rejects_bad_matrices():
    assert not is_rigid(np.diag([1.0, 1.0, -1.0, 1.0]))  # reflection
    assert not is_rigid(np.full((4, 4), np.nan))
    assert not is_rigid(np.eye(3))
