import math

import numpy as np
import pytest
import torch

from model.geometry.transforms import quaternion_to_matrix as np_q2m
from model.geometry.transforms import random_quaternion, rotation_angle_deg
from model.network.losses import registration_loss, rotation_loss, translation_loss
from model.network.rotations import (
    canonical_quaternion,
    matrix_to_quaternion,
    quaternion_conjugate,
    quaternion_multiply,
    quaternion_to_matrix,
)


def axis_angle(axis, angle, dtype=torch.float64):
    axis = torch.tensor(axis, dtype=dtype)
    axis = axis / axis.norm()
    return torch.cat([torch.tensor([math.cos(angle / 2)], dtype=dtype), math.sin(angle / 2) * axis])


# --- rotations ----------------------------------------------------------------------


def test_quaternion_to_matrix_matches_numpy(rng):
    q = random_quaternion(rng, 64)
    torch.testing.assert_close(quaternion_to_matrix(torch.from_numpy(q)), torch.from_numpy(np_q2m(q)))


@pytest.mark.parametrize("angle", [0.0, 1e-7, 0.5, math.pi / 2, math.pi - 1e-7, math.pi])
@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, -2, 0.5)])
def test_matrix_to_quaternion_round_trip(axis, angle):
    q = canonical_quaternion(axis_angle(axis, angle))
    R = quaternion_to_matrix(q)
    q2 = matrix_to_quaternion(R)
    assert q2[0] >= 0 and abs(q2.norm() - 1) < 1e-12
    torch.testing.assert_close(quaternion_to_matrix(q2), R, atol=1e-12, rtol=0)


def test_product_composes_rotations(rng):
    p, q = (torch.from_numpy(random_quaternion(rng, 16)) for _ in range(2))
    torch.testing.assert_close(
        quaternion_to_matrix(quaternion_multiply(p, q)), quaternion_to_matrix(p) @ quaternion_to_matrix(q)
    )
    ident = quaternion_multiply(q, quaternion_conjugate(q))
    torch.testing.assert_close(ident, torch.tensor([1.0, 0, 0, 0], dtype=torch.float64).expand_as(ident))


def test_canonical_quaternion_has_non_negative_w():
    q = canonical_quaternion(torch.tensor([[-2.0, 0.0, 0.0, 0.0], [-0.5, 0.5, 0.5, 0.5]]))
    torch.testing.assert_close(q, torch.tensor([[1.0, 0, 0, 0], [0.5, -0.5, -0.5, -0.5]]))


# --- losses -------------------------------------------------------------------------


@pytest.mark.parametrize("angle", [0.0, math.pi])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rotation_loss_finite_with_finite_grads_at_0_and_180(angle, dtype):
    gt = axis_angle((0.3, -1.0, 2.0), 0.7, dtype).unsqueeze(0)
    rel = axis_angle((1.0, 2.0, 3.0), angle, dtype)
    pred = quaternion_multiply(gt, rel).detach().requires_grad_(True)  # exactly `angle` from gt
    loss = rotation_loss(pred, gt)
    assert loss.item() == pytest.approx(angle, abs=1e-3)
    loss.sum().backward()
    assert torch.isfinite(pred.grad).all()
    # also exactly at the identity quaternions (|v| = 0 identically)
    q = torch.tensor([[1.0, 0, 0, 0]], dtype=dtype, requires_grad=True)
    l0 = rotation_loss(q, torch.tensor([[1.0, 0, 0, 0]], dtype=dtype))
    l0.sum().backward()
    assert torch.isfinite(q.grad).all() and l0.item() < 1e-5
    q180 = torch.tensor([[0.0, 1.0, 0, 0]], dtype=dtype, requires_grad=True)
    l180 = rotation_loss(q180, torch.tensor([[1.0, 0, 0, 0]], dtype=dtype))
    l180.sum().backward()
    assert torch.isfinite(q180.grad).all() and l180.item() == pytest.approx(math.pi, abs=1e-5)


def test_rotation_loss_is_the_geodesic_angle(rng):
    q1, q2 = random_quaternion(rng, 50), random_quaternion(rng, 50)
    ref = np.radians(rotation_angle_deg(np.swapaxes(np_q2m(q2), 1, 2) @ np_q2m(q1)))
    got = rotation_loss(torch.from_numpy(q1), torch.from_numpy(q2)).numpy()
    np.testing.assert_allclose(got, ref, atol=1e-6)
    # sign of a quaternion does not matter; a rotation matrix works as ground truth
    np.testing.assert_allclose(rotation_loss(torch.from_numpy(-q1), torch.from_numpy(q2)).numpy(), ref, atol=1e-6)
    np.testing.assert_allclose(
        rotation_loss(torch.from_numpy(q1), torch.from_numpy(np_q2m(q2))).numpy(), ref, atol=1e-6
    )


def test_registration_loss_combines_terms():
    q = torch.tensor([[1.0, 0, 0, 0], [0.0, 0, 0, 1]])
    t = torch.tensor([[0.0, 0, 0], [1.0, 2, 2]])
    gt_q = torch.tensor([[1.0, 0, 0, 0], [1.0, 0, 0, 0]])
    gt_t = torch.zeros(2, 3)
    l_reg = torch.tensor([1.0, 3.0])
    out = registration_loss(q, t, gt_q, gt_t, l_reg, beta=0.05)
    assert set(out) == {"total", "rot", "trans", "reg"}
    assert out["rot"].item() == pytest.approx(math.pi / 2, abs=1e-5)  # mean of 0 and pi
    assert out["trans"].item() == pytest.approx(4.5)  # mean of 0 and 9
    assert out["reg"].item() == pytest.approx(2.0)
    assert out["total"].item() == pytest.approx(math.pi / 2 + 4.5 + 0.1, abs=1e-5)
    assert translation_loss(t, gt_t).shape == (2,)
    assert registration_loss(q, t, gt_q, gt_t)["reg"].item() == 0.0
