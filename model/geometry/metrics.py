"""Registration metrics of the paper (Experiments), defined precisely (numpy + scipy).

With T = (R, t) predicted, T* = (R*, t*) ground truth, X the source points and Y the
target points (both in their own frames), tau the profile's correspondence threshold:

- RE (degrees): geodesic angle of R^T R*, ``atan2``-based so it is exact near 0 and 180.
- TE (metres here, centimetres in tables): ``|t - t*|``.
- success: RE < max_re and TE < max_te of the profile; RR: share of successes.
- Ground-truth correspondences Omega (PointDSC style): each x_i whose nearest target
  point y_j under the ground truth lies within tau, paired with that y_j.
- RMSE: ``sqrt(mean over Omega of |R x_i + t - y_j|^2)``; the distance of the *fixed*
  ground-truth partners under the predicted pose.
- F1 (the paper's formula is loose; this is what we compute): the predicted pose
  induces correspondences P = {(i, nn_T(i)) : |T x_i - nn_T(i)| < tau}, the nearest
  target point of each moved source point within tau. A predicted correspondence is
  correct when the ground truth agrees: |T* x_i - y_nn_T(i)| < tau. precision =
  correct / |P|, recall = correct / |Omega|, F1 = 2PR / (P + R) (0 when both are 0).
- fitness (service): |P| / |X|, the share of source points with a target point within
  tau after alignment; inlier RMSE: RMS distance over P.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial import cKDTree

from .profiles import Profile, get_profile
from .transforms import rotation_angle_deg, split_transform, transform_points

__all__ = [
    "rotation_error_deg",
    "translation_error_m",
    "PairMetrics",
    "evaluate_pair",
    "registration_recall",
    "fitness_and_rmse",
]


def rotation_error_deg(T_pred: np.ndarray, T_gt: np.ndarray) -> float:
    """Geodesic rotation error in degrees between two poses (or two 3x3 rotations)."""
    R_pred = np.asarray(T_pred, dtype=np.float64)[:3, :3]
    R_gt = np.asarray(T_gt, dtype=np.float64)[:3, :3]
    return float(rotation_angle_deg(R_pred.T @ R_gt))


def translation_error_m(T_pred: np.ndarray, T_gt: np.ndarray) -> float:
    """Euclidean distance between the translations, in metres."""
    return float(np.linalg.norm(split_transform(T_pred)[1] - split_transform(T_gt)[1]))


@dataclass
class PairMetrics:
    re_deg: float
    te_m: float
    success: bool
    rmse_m: float  # over ground-truth correspondences (NaN when there are none)
    precision: float
    recall: float
    f1: float
    n_gt_correspondences: int

    def as_dict(self) -> dict:
        return asdict(self)


def fitness_and_rmse(
    source: np.ndarray,
    target: np.ndarray,
    T: np.ndarray,
    tau: float,
    target_tree: cKDTree | None = None,
) -> tuple[float, float]:
    """(fitness, inlier RMSE) of pose T: share of source points within tau of the target
    after alignment, and the RMS distance over those inliers (NaN with no inlier)."""
    tree = target_tree if target_tree is not None else cKDTree(target)
    d, _ = tree.query(transform_points(T, source), distance_upper_bound=tau)
    inl = np.isfinite(d)
    if not inl.any():
        return 0.0, float("nan")
    return float(inl.mean()), float(np.sqrt(np.mean(d[inl] ** 2)))


def evaluate_pair(
    T_pred: np.ndarray,
    T_gt: np.ndarray,
    source: np.ndarray,
    target: np.ndarray,
    profile: Profile | str,
    target_tree: cKDTree | None = None,
) -> PairMetrics:
    """All metrics of one pair; see the module docstring for the definitions."""
    prof = get_profile(profile) if isinstance(profile, str) else profile
    tau = prof.tau
    re, te = rotation_error_deg(T_pred, T_gt), translation_error_m(T_pred, T_gt)
    tree = target_tree if target_tree is not None else cKDTree(target)
    target = np.asarray(target, dtype=np.float64)

    # ground-truth correspondences Omega
    x_gt = transform_points(T_gt, source).astype(np.float64)
    d_gt, j_gt = tree.query(x_gt, distance_upper_bound=tau)
    omega = np.isfinite(d_gt)
    n_omega = int(omega.sum())
    x_pred = transform_points(T_pred, source).astype(np.float64)
    if n_omega:
        rmse = float(np.sqrt(np.mean(np.sum((x_pred[omega] - target[j_gt[omega]]) ** 2, axis=1))))
    else:
        rmse = float("nan")

    # correspondences induced by the predicted pose, checked against the ground truth
    d_p, j_p = tree.query(x_pred, distance_upper_bound=tau)
    pred = np.isfinite(d_p)
    n_pred = int(pred.sum())
    if n_pred:
        correct = int(np.sum(np.linalg.norm(x_gt[pred] - target[j_p[pred]], axis=1) < tau))
    else:
        correct = 0
    precision = correct / n_pred if n_pred else 0.0
    recall = correct / n_omega if n_omega else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return PairMetrics(re, te, prof.success(re, te), rmse, precision, recall, f1, n_omega)


def registration_recall(metrics: list[PairMetrics]) -> float:
    """Share of successful pairs (0 for an empty list)."""
    return float(np.mean([m.success for m in metrics])) if metrics else 0.0
