"""Geometric refinement: robust point-to-plane ICP on voxelised clouds (numpy + scipy).

Each iteration matches the moved source points to their nearest target points within
``max_distance``, and takes one Gauss-Newton step of the point-to-plane cost
sum_i w_i (n_j . (R x_i + t - y_j))^2 linearised in a small rotation, with Geman-McClure
weights (scale shrinking from ``max_distance`` to ``min_distance``) so outliers and
non-overlapping parts fade out instead of pulling the pose. A small Levenberg damping
keeps the 6x6 system solvable on degenerate geometry (a single plane, a corridor).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .transforms import make_transform

__all__ = ["estimate_normals", "IcpResult", "point_to_plane_icp"]


def estimate_normals(points: np.ndarray, k: int = 12, tree: cKDTree | None = None) -> np.ndarray:
    """Unit normals (m, 3) from the smallest eigenvector of each k-neighbourhood."""
    points = np.asarray(points, np.float64)
    k = min(k, len(points))
    tree = tree if tree is not None else cKDTree(points)
    _, idx = tree.query(points, k=k)
    nb = points[idx]  # (m, k, 3)
    nb = nb - nb.mean(axis=1, keepdims=True)
    C = np.einsum("mki,mkj->mij", nb, nb)  # (m, 3, 3)
    _, vecs = np.linalg.eigh(C)
    return vecs[:, :, 0]


def _skew_rotation(w: np.ndarray) -> np.ndarray:
    """Rotation of the axis-angle vector w (Rodrigues)."""
    theta = float(np.linalg.norm(w))
    if theta < 1e-12:
        return np.eye(3)
    k = w / theta
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K


@dataclass
class IcpResult:
    T: np.ndarray  # (4, 4) target <- source
    fitness: float  # share of (subsampled) source points matched within min_distance
    rmse: float  # RMS point-to-point distance of those matches (m)
    iterations: int
    converged: bool


def point_to_plane_icp(
    source: np.ndarray,
    target: np.ndarray,
    T_init: np.ndarray,
    max_distance: float,
    min_distance: float,
    iterations: int = 30,
    target_tree: cKDTree | None = None,
    target_normals: np.ndarray | None = None,
    max_source_points: int = 4000,
    tolerance: float = 1e-5,
) -> IcpResult:
    """Refine ``T_init`` so that ``source`` (n, 3) aligns with ``target`` (m, 3).

    The match radius and robust scale shrink geometrically from ``max_distance`` to
    ``min_distance`` over the first half of the iterations. ``max_source_points``
    bounds the cost: a fixed-stride subset of the source is used.
    """
    src = np.asarray(source, np.float64)
    if len(src) > max_source_points:
        src = src[:: int(np.ceil(len(src) / max_source_points))]
    tgt = np.asarray(target, np.float64)
    tree = target_tree if target_tree is not None else cKDTree(tgt)
    normals = target_normals if target_normals is not None else estimate_normals(tgt, tree=tree)
    R = np.asarray(T_init, np.float64)[:3, :3].copy()
    t = np.asarray(T_init, np.float64)[:3, 3].copy()
    half = max(1, iterations // 2)
    ratio = (min_distance / max_distance) ** (1.0 / half) if max_distance > min_distance else 1.0
    dist = max_distance
    converged = False
    it = 0
    for it in range(1, iterations + 1):
        moved = src @ R.T + t
        d, j = tree.query(moved, distance_upper_bound=dist)
        ok = np.isfinite(d)
        if ok.sum() < 6:
            break
        p, y, n = moved[ok], tgt[j[ok]], normals[j[ok]]
        r = np.einsum("ij,ij->i", p - y, n)  # (K,) signed point-to-plane residuals
        scale = dist / 3.0
        w = (scale * scale / (scale * scale + r * r)) ** 2  # Geman-McClure
        J = np.concatenate([np.cross(p, n), n], axis=1)  # (K, 6): d r / d (omega, t)
        A = J.T @ (J * w[:, None])
        b = -J.T @ (w * r)
        A += np.eye(6) * (1e-6 * np.trace(A) / 6 + 1e-12)
        delta = np.linalg.solve(A, b)
        dR = _skew_rotation(delta[:3])
        R = dR @ R
        t = dR @ t + delta[3:]
        step = np.linalg.norm(delta[:3]) + np.linalg.norm(delta[3:]) / max(dist, 1e-9)
        if dist > min_distance:
            dist = max(min_distance, dist * ratio)
        elif step < tolerance:
            converged = True
            break
    T = make_transform(R, t)
    d, _ = tree.query(src @ R.T + t, distance_upper_bound=min_distance)
    ok = np.isfinite(d)
    fitness = float(ok.mean()) if len(d) else 0.0
    rmse = float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else float("nan")
    return IcpResult(T, fitness, rmse, it, converged)
