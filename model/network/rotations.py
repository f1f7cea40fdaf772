"""Quaternion and rotation-matrix maths in torch (differentiable, ONNX-friendly).

Conventions (DESIGN.md): Hamilton quaternions ordered (w, x, y, z); a unit quaternion q
rotates a vector v as q v q*; canonical form has w >= 0. All functions broadcast over
leading dimensions and contain no data-dependent Python control flow.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "normalize_quaternion",
    "canonical_quaternion",
    "quaternion_conjugate",
    "quaternion_multiply",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "quaternion_geodesic",
]


def normalize_quaternion(q: Tensor, eps: float = 1e-20) -> Tensor:
    """q / |q| with a smooth guard: q / sqrt(|q|^2 + eps) (finite at q = 0)."""
    return q * torch.rsqrt((q * q).sum(-1, keepdim=True) + eps)


def canonical_quaternion(q: Tensor, eps: float = 1e-20) -> Tensor:
    """Unit length and w >= 0 (q and -q are the same rotation)."""
    q = normalize_quaternion(q, eps)
    return torch.where(q[..., :1] < 0, -q, q)


def quaternion_conjugate(q: Tensor) -> Tensor:
    """(w, -x, -y, -z): the inverse rotation for a unit quaternion."""
    sign = torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=q.dtype, device=q.device)
    return q * sign


def quaternion_multiply(p: Tensor, q: Tensor) -> Tensor:
    """Hamilton product p * q (apply q first, then p), (..., 4) x (..., 4) -> (..., 4)."""
    pw, px, py, pz = p.unbind(-1)
    qw, qx, qy, qz = q.unbind(-1)
    return torch.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        dim=-1,
    )


def quaternion_to_matrix(q: Tensor) -> Tensor:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) (normalised first)."""
    q = normalize_quaternion(q)
    w, x, y, z = q.unbind(-1)
    R = torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - z * w),
            2 * (x * z + y * w),
            2 * (x * y + z * w),
            1 - 2 * (x * x + z * z),
            2 * (y * z - x * w),
            2 * (x * z - y * w),
            2 * (y * z + x * w),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )
    return R.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quaternion(R: Tensor) -> Tensor:
    """Canonical quaternions (..., 4) of rotation matrices (..., 3, 3).

    Shepperd's method without branches: the four candidate quaternions (each accurate
    where its diagonal combination is largest) are all computed and the best one is
    selected with a one-hot mask, so it is traceable and accurate near 180 degrees.
    """
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    d = torch.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22],
        dim=-1,
    )  # (..., 4) = 4 w^2, 4 x^2, 4 y^2, 4 z^2
    cand = torch.stack(
        [
            torch.stack([d[..., 0], m21 - m12, m02 - m20, m10 - m01], -1),
            torch.stack([m21 - m12, d[..., 1], m01 + m10, m02 + m20], -1),
            torch.stack([m02 - m20, m01 + m10, d[..., 2], m12 + m21], -1),
            torch.stack([m10 - m01, m02 + m20, m12 + m21, d[..., 3]], -1),
        ],
        dim=-2,
    )  # (..., 4 candidates, 4); candidate c is 4 q_c q up to scale
    scale = 0.5 * torch.rsqrt(d.clamp_min(1e-12))  # (..., 4)
    cand = cand * scale.unsqueeze(-1)
    onehot = torch.nn.functional.one_hot(d.argmax(-1), 4).to(R.dtype)  # (..., 4)
    q = (cand * onehot.unsqueeze(-1)).sum(-2)
    return canonical_quaternion(q)


def quaternion_geodesic(q1: Tensor, q2: Tensor, eps: float = 1e-12) -> Tensor:
    """Geodesic angle (radians, in [0, pi]) between the rotations of q1 and q2 (..., 4).

    angle = 2 atan2(|v|, |w|) of the relative quaternion conj(q2) * q1, with |v| taken as
    sqrt(|v|^2 + eps): exact up to ~sqrt(eps) near 0 degrees, and finite gradients both
    at exactly 0 (where |v| has no derivative) and at 180 degrees (where arccos would
    have an infinite one). |w| makes it independent of the sign of either quaternion.
    """
    rel = quaternion_multiply(quaternion_conjugate(normalize_quaternion(q2)), normalize_quaternion(q1))
    w = rel[..., 0]
    v = rel[..., 1:]
    vnorm = torch.sqrt((v * v).sum(-1) + eps)
    return 2.0 * torch.atan2(vnorm, w.abs())
