"""Geometric refinement: robust point-to-plane ICP on voxelised clouds (numpy + scipy).

Each iteration matches the moved source points to their nearest target points within
``max_distance``, and takes one Gauss-Newton step of the point-to-plane cost
sum_i w_i (n_j . (R x_i + t - y_j))^2 linearised in a small rotation, with Geman-McClure
weights (scale shrinking from ``max_distance`` to ``min_distance``) so outliers and
non-overlapping parts fade out instead of pulling the pose. A small Levenberg damping
keeps the 6x6 system solvable on degenerate geometry (a single plane, a corridor).

Cost: target normals are computed lazily (``TargetIndex``), only for target points that
some source point was matched to; with a few thousand source points that is a fraction
of a 20k-voxel LiDAR scan, and the normals were the largest cost of refinement.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree

from .transforms import make_transform

__all__ = ["estimate_normals", "smallest_eigenvectors", "TargetIndex", "IcpResult", "point_to_plane_icp"]

NORMAL_NEIGHBOURS = 12


def smallest_eigenvectors(C: np.ndarray) -> np.ndarray:
    """Unit eigenvectors (q, 3) of the smallest eigenvalue of symmetric C (q, 3, 3).

    Closed form on the six entries as (q,) arrays (batched ``np.linalg.eigh`` calls
    LAPACK once per matrix, which is slower): the smallest root of the
    characteristic polynomial by the trigonometric method, then the largest cross
    product of two rows of C - lambda I (its null space). Where that cross product is
    tiny (a (nearly) repeated smallest root: a line or a blob, the direction is
    ill-defined) or the input is not finite, the row falls back to ``eigh`` (non-finite
    entries read as 0 there: such a row gets some unit vector, never NaN).
    """
    with np.errstate(all="ignore"):  # non-finite or degenerate rows are handled below
        C = np.asarray(C, np.float64)
        scale = np.abs(C.reshape(len(C), 9)).max(axis=1)  # (q,)
        scale[~(scale > 0)] = 1.0
        inv = 1.0 / scale  # entries scaled into [-1, 1]: no overflow in the cubic
        a, b, c = C[:, 0, 0] * inv, C[:, 1, 1] * inv, C[:, 2, 2] * inv
        d, e, f = C[:, 0, 1] * inv, C[:, 1, 2] * inv, C[:, 0, 2] * inv
        q = (a + b + c) / 3.0
        aq, bq, cq = a - q, b - q, c - q
        p = np.sqrt(np.maximum((aq * aq + bq * bq + cq * cq + 2.0 * (d * d + e * e + f * f)) / 6.0, 0.0))
        ps = np.where(p > 0, p, 1.0)
        # det((A - qI) / p) / 2 = cos(3 phi)
        r = (aq * (bq * cq - e * e) - d * (d * cq - e * f) + f * (d * e - bq * f)) / (2.0 * ps * ps * ps)
        lam = q + 2.0 * p * np.cos(np.arccos(np.clip(r, -1.0, 1.0)) / 3.0 + 2.0 * np.pi / 3.0)  # smallest root
        a, b, c = a - lam, b - lam, c - lam  # rows of M = A - lam I: (a d f), (d b e), (f e c)
        v01 = np.stack([d * e - f * b, f * d - a * e, a * b - d * d], axis=1)  # row0 x row1, (q, 3)
        v02 = np.stack([d * c - f * e, f * f - a * c, a * e - d * f], axis=1)  # row0 x row2
        v12 = np.stack([b * c - e * e, e * f - d * c, d * e - b * f], axis=1)  # row1 x row2
        n01, n02, n12 = (np.einsum("ij,ij->i", v, v) for v in (v01, v02, v12))
        v = np.where((n01 >= n02)[:, None], v01, v02)
        n = np.maximum(n01, n02)
        v = np.where((n12 > n)[:, None], v12, v)
        n = np.maximum(n, n12)
        # relative to the scaled entries (<= 1): below this the smallest root is (nearly)
        # repeated and its eigenvector loses digits (error about 1e-16 / gap); 1e-8 keeps
        # the closed form within about 1e-7 rad of eigh (docs/decisions.md)
        ok = np.isfinite(n) & (n > 1e-8) & (p > 1e-9)
        v /= np.sqrt(np.where(ok, n, 1.0))[:, None]
        if not ok.all():
            v[~ok] = np.linalg.eigh(np.nan_to_num(C[~ok]))[1][:, :, 0]
    return v


def _normals_at(points: np.ndarray, tree: cKDTree, rows: np.ndarray, k: int) -> np.ndarray:
    """Unit normals (len(rows), 3) of points[rows]: smallest eigenvector of each k-neighbourhood."""
    k = min(k, len(points))
    # threads pay off only for big queries (each call starts its own)
    _, idx = tree.query(points[rows], k=k, workers=2 if len(rows) > 4000 else 1)
    nb = points[idx.reshape(len(rows), k)]  # (q, k, 3)
    nb = nb - nb.mean(axis=1, keepdims=True)
    C = np.swapaxes(nb, 1, 2) @ nb  # (q, 3, 3)
    return smallest_eigenvectors(C)


def estimate_normals(points: np.ndarray, k: int = NORMAL_NEIGHBOURS, tree: cKDTree | None = None) -> np.ndarray:
    """Unit normals (m, 3) from the smallest eigenvector of each k-neighbourhood."""
    points = np.asarray(points, np.float64)
    tree = tree if tree is not None else cKDTree(points)
    return _normals_at(points, tree, np.arange(len(points)), k)


class TargetIndex:
    """The target cloud for ICP and scoring: KD-tree plus normals computed on demand.

    ``normals(rows)`` computes and caches the normals of the rows not seen before, so
    repeated ICP runs against one target (several hypotheses) share the work.
    """

    def __init__(self, points: np.ndarray, k: int = NORMAL_NEIGHBOURS, tree: cKDTree | None = None):
        self.points = np.asarray(points, np.float64)  # (m, 3)
        # unbalanced (sliding midpoint): faster to build, queries as fast (docs/decisions.md)
        self.tree = tree if tree is not None else cKDTree(self.points, balanced_tree=False)
        self.k = k
        self._normals = np.zeros((len(self.points), 3))
        self._known = np.zeros(len(self.points), bool)

    def normals(self, rows: np.ndarray) -> np.ndarray:
        """Unit normals (len(rows), 3) of the target points ``rows``."""
        rows = np.asarray(rows, np.int64)
        new = np.unique(rows[~self._known[rows]])
        if len(new):
            self._normals[new] = _normals_at(self.points, self.tree, new, self.k)
            self._known[new] = True
        return self._normals[rows]

    @property
    def n_normals(self) -> int:
        """How many normals have been computed so far (for benchmarks)."""
        return int(self._known.sum())


def _skew_rotation(w: np.ndarray) -> np.ndarray:
    """Rotation of the axis-angle vector w (Rodrigues)."""
    theta = float(np.linalg.norm(w))
    if theta < 1e-12:
        return np.eye(3)
    k = w / theta
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K


def _normal_equations(
    moved: np.ndarray,
    index: "TargetIndex",
    dist: float,
    scale: float,
    target_normals: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray, int]:
    """One Gauss-Newton system of the moved source points (q, 3): (A (6, 6), b (6,),
    matched count), matches within ``dist``, Geman-McClure weights of scale ``scale``."""
    d, j = index.tree.query(moved, distance_upper_bound=dist)
    ok = np.isfinite(d)
    p, jj = moved[ok], j[ok]
    y = index.points[jj]
    n = target_normals[jj] if target_normals is not None else index.normals(jj)
    r = np.einsum("ij,ij->i", p - y, n)  # (K,) signed point-to-plane residuals
    w = (scale * scale / (scale * scale + r * r)) ** 2  # Geman-McClure
    J = np.concatenate([np.cross(p, n), n], axis=1)  # (K, 6): d r / d (omega, t)
    return J.T @ (J * w[:, None]), -J.T @ (w * r), int(ok.sum())


@dataclass
class IcpResult:
    T: np.ndarray  # (4, 4) target <- source
    fitness: float  # share of (subsampled) source points matched within min_distance
    rmse: float  # RMS point-to-point distance of those matches (m)
    iterations: int
    converged: bool


def point_to_plane_icp(
    source: np.ndarray,
    target: np.ndarray | TargetIndex,
    T_init: np.ndarray,
    max_distance: float,
    min_distance: float,
    iterations: int = 30,
    shrink_iterations: int = 6,
    target_normals: np.ndarray | None = None,
    max_source_points: int = 1000,
    tolerance: float = 1e-3,
    robust_scale: float = 1.0,
    final_robust_scale: float = 1.0 / 3.0,
    coarse_points: int = 500,
    coarse_radius: float = float("inf"),
    check: Callable[[], None] | None = None,
) -> IcpResult:
    """Refine ``T_init`` so that ``source`` (n, 3) aligns with ``target`` (m, 3).

    ``target`` is a point array or a ``TargetIndex`` (reused across calls). The match
    radius and robust scale shrink geometrically from ``max_distance`` to
    ``min_distance`` over ``shrink_iterations``; after that the loop stops when a step
    moves the pose by less than ``tolerance`` (rad, plus metres over the radius), at
    most ``iterations`` in all. The Geman-McClure scale is ``robust_scale`` times the
    match radius while it shrinks and ``final_robust_scale`` times it afterwards.
    ``max_source_points`` bounds the cost: a fixed-stride subset of the source is used.
    ``target_normals`` (m, 3), if given, replaces the lazily estimated ones.
    While the match radius is over ``coarse_radius``, only a fixed-stride subset of
    ``coarse_points`` of the (subsampled) source points is matched: matches that far
    apart are coarse anyway, and the iterations at small radii (all points) set the
    final pose. Their normals are reused later, as the subset is part of the full set.

    ``check`` (if given) runs before each iteration and may raise to stop the work
    (a request's deadline).

    The defaults (robust scale 1 while the radius shrinks and 1/3 after, 1000 source
    points, tolerance 1e-3) and the measurements behind them are in
    ``docs/decisions.md``.

    Shapes: source (n, 3), target (m, 3) -> ``IcpResult`` with T (4, 4).
    """
    src = np.asarray(source, np.float64)
    if len(src) > max_source_points:
        src = src[:: int(np.ceil(len(src) / max_source_points))]
    coarse = src
    if len(src) > coarse_points > 0:
        coarse = src[:: int(np.ceil(len(src) / coarse_points))]
    index = target if isinstance(target, TargetIndex) else TargetIndex(target)
    tree = index.tree
    R = np.asarray(T_init, np.float64)[:3, :3].copy()
    t = np.asarray(T_init, np.float64)[:3, 3].copy()
    shrinks = max_distance > min_distance
    shrink = max(1, min(shrink_iterations, iterations)) if shrinks else 0
    ratio = (min_distance / max_distance) ** (1.0 / shrink) if shrinks else 1.0
    dist = max(max_distance, min_distance)
    converged = False
    it = 0
    for it in range(1, iterations + 1):
        if check is not None:
            check()
        final = it > shrink  # the phase by count: rounding must not add a shrinking step
        use_coarse = dist > coarse_radius and not final and coarse is not src
        scale = dist * (final_robust_scale if final else robust_scale)
        A, b, count = _normal_equations((coarse if use_coarse else src) @ R.T + t, index, dist, scale, target_normals)
        if count < 6 and use_coarse:  # too few matches in the subset: all points may have enough
            A, b, count = _normal_equations(src @ R.T + t, index, dist, scale, target_normals)
        if count < 6:
            break
        A += np.eye(6) * (1e-6 * np.trace(A) / 6 + 1e-12)
        delta = np.linalg.solve(A, b)
        dR = _skew_rotation(delta[:3])
        R = dR @ R
        t = dR @ t + delta[3:]
        step = np.linalg.norm(delta[:3]) + np.linalg.norm(delta[3:]) / max(dist, 1e-9)
        if not final:
            dist = min_distance if it == shrink else max(min_distance, dist * ratio)
        elif step < tolerance:
            converged = True
            break
    T = make_transform(R, t)
    d, _ = tree.query(src @ R.T + t, distance_upper_bound=min_distance)
    ok = np.isfinite(d)
    fitness = float(ok.mean()) if len(d) else 0.0
    rmse = float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else float("nan")
    return IcpResult(T, fitness, rmse, it, converged)
