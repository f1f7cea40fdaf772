"""The information matrix (and covariance) of a final alignment, for a pose-graph backend.

Tangent convention: GTSAM ``Pose3`` local coordinates. A pose near the estimate
``T = T_target_source`` is ``T @ Exp(xi)`` (right perturbation, in the source frame) with
``xi = (omega, v)``: rotation first (rad), then translation (m). This is the convention
of ``gtsam.BetweenFactorPose3(target_key, source_key, T, noise)``, so ``covariance`` goes
straight into ``gtsam.noiseModel.Gaussian.Covariance`` (g2o orders translation first).

The estimate (``pose_information``) is the asymptotic covariance of the refinement's
own M-estimator at the final pose (Huber's correction of the Gauss-Newton Hessian):

    r_i   = n_j . (R x_i + t - y_j)              (point-to-plane, final ICP radius)
    J_i   = [x_i x m_j, m_j],  m_j = R^T n_j     (d r_i / d xi at xi = 0)
    psi   = w(r) r                               (ICP's final Geman-McClure weights w)
    s^2   = sum_i psi_i^2 / (K - 6) / mean_i(psi'_i)^2
    information = sum_i J_i^T J_i / s^2,  covariance = information^-1

Decision: not the plain IRLS Hessian ``sum w J^T J / (sum w r^2 / (sum w - 6))``.
Reason: at ICP's final scale (a third of the match radius) the robust weights flatten
the cost, and that Hessian was overconfident against Monte Carlo; ``docs/information.md``
has both. It is computed on the same source points ICP matched last (the voxels at an
even stride, at most ``max_points``), so it is the information of the estimator that
produced the pose, in a frame centred on those points and carried to the source frame by
the adjoint (exact, and well conditioned for clouds far from their frame's origin).
It counts sensor noise only: a wrong pose, or structure the voxel grid aliases, is not
in it (that is the verification stage's job). How well it matches the spread of poses
under synthetic noise is measured by ``benchmarks/information_monte_carlo.py``
(``docs/information.md``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.geometry.icp import TargetIndex

__all__ = [
    "PoseInformation",
    "pose_information",
    "in_source_frame",
    "adjoint",
    "se3_log",
    "se3_exp",
    "MIN_SIGMA_M",
    "FREE_BELOW",
]

#: floor of the residual standard deviation (m): noise-free clouds give a finite matrix
MIN_SIGMA_M = 1e-6
#: relative eigenvalue below which the information is singular (no covariance)
_SINGULAR = 1e-12
#: relative eigenvalue below which ``free_directions`` counts a direction as unconstrained
FREE_BELOW = 1e-3


@dataclass(frozen=True)
class PoseInformation:
    """The uncertainty of one alignment, in GTSAM ``Pose3`` local coordinates (module docstring)."""

    information: np.ndarray  #: (6, 6) symmetric, order (omega_x, omega_y, omega_z, v_x, v_y, v_z)
    covariance: np.ndarray | None  #: (6, 6) its inverse; None where a direction is unconstrained
    sigma: float  #: m, the effective residual standard deviation it was scaled by (``s``)
    n_residuals: int  #: point-to-plane residuals it was computed from

    def free_directions(self, rel: float = FREE_BELOW) -> np.ndarray:
        """(k, 6) unit tangent directions (eigenvectors of ``information``) whose information
        is below ``rel`` times the largest: motions the clouds do not constrain (a plane's
        slide and spin, a corridor's axis); empty when all are constrained."""
        vals, vecs = np.linalg.eigh(self.information)
        top = max(float(vals[-1]), 0.0)
        return vecs[:, vals <= rel * top].T if top > 0 else np.eye(6)


def _skew(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def adjoint(T: np.ndarray) -> np.ndarray:
    """Ad_T (6, 6) in (omega, v) order: ``T @ Exp(xi) @ T^-1 = Exp(Ad_T @ xi)`` (as ``Pose3.AdjointMap``)."""
    R, t = np.asarray(T, np.float64)[:3, :3], np.asarray(T, np.float64)[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[3:, :3] = _skew(t) @ R
    return A


def _so3_left_jacobian(w: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(w))
    K = _skew(w)
    if theta < 1e-8:
        return np.eye(3) + 0.5 * K
    return np.eye(3) + (1 - np.cos(theta)) / theta**2 * K + (theta - np.sin(theta)) / theta**3 * K @ K


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Exp of a tangent vector (6,) (omega, v) as a 4x4 transform (as ``gtsam.Pose3.Expmap``)."""
    xi = np.asarray(xi, np.float64)
    w, v = xi[:3], xi[3:]
    theta = float(np.linalg.norm(w))
    K = _skew(w)
    R = (
        np.eye(3) + K
        if theta < 1e-12
        else (np.eye(3) + np.sin(theta) / theta * K + (1 - np.cos(theta)) / theta**2 * K @ K)
    )
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = _so3_left_jacobian(w) @ v
    return T


def se3_log(T: np.ndarray) -> np.ndarray:
    """Log of a 4x4 rigid transform as (omega, v) (6,) (as ``gtsam.Pose3.Logmap``), angle below pi."""
    T = np.asarray(T, np.float64)
    R = T[:3, :3]
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    vee = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    theta = float(np.arctan2(0.5 * np.linalg.norm(vee), cos))
    w = 0.5 * vee if theta < 1e-8 else theta / (2 * np.sin(theta)) * vee
    return np.concatenate([w, np.linalg.solve(_so3_left_jacobian(w), T[:3, 3])])


def pose_information(
    source: np.ndarray,
    target: TargetIndex,
    T: np.ndarray,
    max_distance: float,
    robust_scale: float | None = None,
    max_points: int = 1000,
) -> PoseInformation:
    """The information of pose ``T`` (4, 4) aligning ``source`` (n, 3) to ``target`` (module docstring).

    Args:
        source: the source voxels (caller's frame); an even stride of at most
            ``max_points`` of them is used, as ICP does.
        target: the target's index (KD-tree and normals, shared with ICP).
        T: the final pose, target <- source.
        max_distance: m, the match radius (ICP's last).
        robust_scale: m, the Geman-McClure scale (default: a third of ``max_distance``,
            ICP's final scale; ``inf``: every match weighs alike).
        max_points: the most source points used.

    Returns:
        ``PoseInformation``; with fewer than 7 matches the information is zero and the
        covariance None.
    """
    src = np.asarray(source, np.float64)
    if len(src) > max_points:
        src = src[:: int(np.ceil(len(src) / max_points))]
    T = np.asarray(T, np.float64)
    R, t = T[:3, :3], T[:3, 3]
    scale = max_distance / 3.0 if robust_scale is None else robust_scale
    moved = src @ R.T + t
    d, j = target.tree.query(moved, distance_upper_bound=max_distance)
    ok = np.isfinite(d)
    n_res = int(ok.sum())
    if n_res < 7:
        return PoseInformation(np.zeros((6, 6)), None, float("nan"), n_res)
    x, y, n = src[ok], target.points[j[ok]], target.normals(j[ok])
    r = np.einsum("ij,ij->i", moved[ok] - y, n)
    if np.isfinite(scale):  # Geman-McClure: w = (1 + u)^-2, u = (r / scale)^2
        u = r * r / (scale * scale)
        w = 1.0 / (1.0 + u) ** 2
        dpsi = w - 4.0 * u / (1.0 + u) ** 3  # d(w r) / dr
    else:
        w = dpsi = np.ones_like(r)
    c = x.mean(axis=0)  # centred frame: T @ Exp(xi) = (T @ C) @ Exp(xi_c) @ C^-1, C = translation by c
    m = n @ R  # normals in the source frame, R^T n
    J = np.concatenate([np.cross(x - c, m), m], axis=1)  # (K, 6), d r / d xi_c
    H_c = J.T @ J
    slope = max(float(dpsi.mean()), 0.05)  # a cost flat everywhere (all outliers): bounded, not negative
    sigma = float(np.sqrt(np.sum((w * r) ** 2) / (n_res - 6))) / slope
    sigma = max(sigma, MIN_SIGMA_M)
    info_c = H_c / sigma**2
    C = np.eye(4)
    C[:3, 3] = c
    A = adjoint(C)  # xi = A @ xi_c
    A_inv = np.linalg.inv(A)
    info = A_inv.T @ info_c @ A_inv
    info = 0.5 * (info + info.T)
    vals, vecs = np.linalg.eigh(info_c)
    cov = None
    if vals[0] > _SINGULAR * max(vals[-1], 0.0) and vals[-1] > 0:
        cov_c = (vecs / vals) @ vecs.T
        cov = A @ cov_c @ A.T
        cov = 0.5 * (cov + cov.T)
    return PoseInformation(info, cov, sigma, n_res)


def in_source_frame(info: PoseInformation, origin: np.ndarray) -> PoseInformation:
    """``info`` of a pose ``T_l`` carried to ``T = P @ T_l @ Trans(-origin)``, any P.

    That is the pose of the same clouds with the source expressed in a frame whose
    origin lies at ``origin`` (3,) of the frame ``T_l`` used: the pipeline's local frame
    back to the caller's (``origin`` = the local frame's source origin), or a client's
    shifted pair back to its caller (``origin`` = the shift). With right perturbations,
    ``xi = Ad(Trans(origin)) @ xi_l``; the target's frame plays no part.
    """
    o = np.asarray(origin, np.float64).reshape(3)
    if not o.any():
        return info
    S = np.eye(4)
    S[:3, 3] = o
    B = adjoint(S)
    B_inv = np.linalg.inv(B)
    information = B_inv.T @ info.information @ B_inv
    cov = None if info.covariance is None else B @ info.covariance @ B.T
    return PoseInformation(
        0.5 * (information + information.T), None if cov is None else 0.5 * (cov + cov.T), info.sigma, info.n_residuals
    )
