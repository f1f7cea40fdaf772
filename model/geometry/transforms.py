"""Rigid-transform maths, numpy only (shared by training, export and serving).

Conventions (DESIGN.md):
- ``T_target_source`` is a 4x4 matrix mapping source points into the target frame,
  ``y = R @ x + t``.
- Quaternions are Hamilton, ordered (w, x, y, z), unit length, ``w >= 0``.
- Point clouds are (n, 3) arrays; batched rotations are (..., 3, 3).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "make_transform",
    "split_transform",
    "invert_transform",
    "compose",
    "transform_points",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "canonical_quaternion",
    "random_rotation",
    "random_quaternion",
    "random_transform",
    "rotation_angle_deg",
    "yaw_rotation",
    "is_rigid",
]


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Stack R (..., 3, 3) and t (..., 3) into T (..., 4, 4)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4), dtype=np.float64)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def split_transform(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R (..., 3, 3), t (..., 3)) of T (..., 4, 4)."""
    T = np.asarray(T, dtype=np.float64)
    return T[..., :3, :3].copy(), T[..., :3, 3].copy()


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform, exact (R^T, -R^T t) rather than a general inverse."""
    R, t = split_transform(T)
    Rt = np.swapaxes(R, -1, -2)
    return make_transform(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def compose(*Ts: np.ndarray) -> np.ndarray:
    """compose(A, B, C) = A @ B @ C: apply C first."""
    out = np.eye(4)
    for T in Ts:
        out = out @ np.asarray(T, dtype=np.float64)
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply T (4, 4) to points (n, 3); keeps the points' float dtype."""
    points = np.asarray(points)
    dtype = points.dtype if np.issubdtype(points.dtype, np.floating) else np.float64
    R, t = split_transform(T)
    return (points.astype(np.float64) @ R.T + t).astype(dtype)


def canonical_quaternion(q: np.ndarray) -> np.ndarray:
    """Normalise q (..., 4) to unit length with w >= 0 (q and -q are the same rotation)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0.0, -q, q)


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) in (w, x, y, z) order."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    R = np.stack(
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
        axis=-1,
    )
    return R.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4), (w, x, y, z) with w >= 0, of rotation matrices (..., 3, 3).

    Shepperd's method: build the quaternion from the largest of the four diagonal
    combinations, so it stays accurate near 180 degrees where w -> 0.
    """
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    tr = np.trace(m, axis1=1, axis2=2)
    d = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)  # (M, 4)
    choice = np.argmax(d, axis=1)
    q = np.empty((m.shape[0], 4))
    for c in range(4):
        sel = choice == c
        if not np.any(sel):
            continue
        r = m[sel]
        if c == 0:
            s = 2.0 * np.sqrt(np.maximum(1.0 + tr[sel], 1e-300))
            q[sel] = np.stack(
                [0.25 * s, (r[:, 2, 1] - r[:, 1, 2]) / s, (r[:, 0, 2] - r[:, 2, 0]) / s, (r[:, 1, 0] - r[:, 0, 1]) / s],
                1,
            )
        elif c == 1:
            s = 2.0 * np.sqrt(np.maximum(1.0 + r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2], 1e-300))
            q[sel] = np.stack(
                [(r[:, 2, 1] - r[:, 1, 2]) / s, 0.25 * s, (r[:, 0, 1] + r[:, 1, 0]) / s, (r[:, 0, 2] + r[:, 2, 0]) / s],
                1,
            )
        elif c == 2:
            s = 2.0 * np.sqrt(np.maximum(1.0 + r[:, 1, 1] - r[:, 0, 0] - r[:, 2, 2], 1e-300))
            q[sel] = np.stack(
                [(r[:, 0, 2] - r[:, 2, 0]) / s, (r[:, 0, 1] + r[:, 1, 0]) / s, 0.25 * s, (r[:, 1, 2] + r[:, 2, 1]) / s],
                1,
            )
        else:
            s = 2.0 * np.sqrt(np.maximum(1.0 + r[:, 2, 2] - r[:, 0, 0] - r[:, 1, 1], 1e-300))
            q[sel] = np.stack(
                [(r[:, 1, 0] - r[:, 0, 1]) / s, (r[:, 0, 2] + r[:, 2, 0]) / s, (r[:, 1, 2] + r[:, 2, 1]) / s, 0.25 * s],
                1,
            )
    return canonical_quaternion(q).reshape(R.shape[:-2] + (4,))


def random_quaternion(rng: np.random.Generator, size: int | None = None) -> np.ndarray:
    """Uniformly distributed unit quaternions (Haar measure on SO(3)), w >= 0."""
    shape = (4,) if size is None else (size, 4)
    return canonical_quaternion(rng.standard_normal(shape))


def random_rotation(rng: np.random.Generator, size: int | None = None) -> np.ndarray:
    """Uniform random rotation matrices: (3, 3), or (size, 3, 3)."""
    return quaternion_to_matrix(random_quaternion(rng, size))


def yaw_rotation(yaw: float | np.ndarray) -> np.ndarray:
    """Rotation(s) about +z by ``yaw`` radians."""
    yaw = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    z, o = np.zeros_like(yaw), np.ones_like(yaw)
    return np.stack([c, -s, z, s, c, z, z, z, o], axis=-1).reshape(yaw.shape + (3, 3))


def random_transform(
    rng: np.random.Generator,
    max_translation: float = 1.0,
    max_angle_deg: float = 180.0,
) -> np.ndarray:
    """A random rigid transform: rotation angle uniform in [0, max_angle_deg] about a
    uniform axis (uniform on SO(3) when max_angle_deg = 180 is not exactly Haar, so use
    :func:`random_rotation` for Haar), translation uniform in a ball of the given radius."""
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    angle = np.deg2rad(rng.uniform(0.0, max_angle_deg))
    q = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])
    direction = rng.standard_normal(3)
    direction /= np.linalg.norm(direction)
    t = direction * max_translation * rng.uniform() ** (1.0 / 3.0)
    return make_transform(quaternion_to_matrix(q), t)


def rotation_angle_deg(R: np.ndarray) -> np.ndarray | float:
    """Geodesic angle of rotation(s) R (..., 3, 3) in degrees, robust near 0 and 180.

    Uses atan2(|skew part|, trace part) instead of arccos((tr - 1) / 2), which loses
    precision near 0 degrees.
    """
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R, axis1=-2, axis2=-1)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    angle = np.degrees(np.arctan2(0.5 * np.linalg.norm(v, axis=-1), 0.5 * (tr - 1.0)))
    return float(angle) if np.ndim(angle) == 0 else angle


def is_rigid(T: np.ndarray, atol: float = 1e-6) -> bool:
    """True when T is a finite 4x4 rigid transform (orthonormal R, det +1, last row 0 0 0 1)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return bool(
        np.allclose(R @ R.T, np.eye(3), atol=atol)
        and abs(np.linalg.det(R) - 1.0) < atol
        and np.allclose(T[3], [0, 0, 0, 1], atol=atol)
    )
