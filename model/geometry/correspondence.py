"""Correspondence solver on per-point invariant features (numpy only).

The network's per-point features after the graph layers are SE(3)-invariant
descriptors. This module turns them into a pose:

1. ``mutual_matches``: cosine similarity, mutual nearest neighbours in feature space
   (topped up with the best one-way matches when too few are mutual).
2. ``consistent_pose``: robust weighted Kabsch with outlier rejection. Hypotheses come
   from two sources: seeds with their pairwise-length-consistent neighbourhoods
   (spatial compatibility, as in PointDSC / SC^2-PCR: a rigid motion preserves distances,
   so two true matches (i, j), (i', j') satisfy | |x_i - x_i'| - |y_j - y_j'| | < eps),
   and random minimal triplets (RANSAC). Each hypothesis is scored by its inlier count
   under ``inlier_threshold``; the best is refined by iteratively re-weighted Kabsch on
   its inliers. Everything is vectorised over hypotheses; the random part is seeded.
3. ``correspondence_pose``: both steps on the network's per-point features, with the
   inlier threshold set by the clouds' ``sample_spacing``.
"""

from __future__ import annotations

from concurrent.futures import Future
from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from .transforms import make_transform

__all__ = [
    "weighted_kabsch",
    "batched_kabsch",
    "mutual_matches",
    "consistent_pose",
    "PoseEstimate",
    "sample_spacing",
    "correspondence_pose",
]


def weighted_kabsch(src: np.ndarray, tgt: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """The rigid T (4, 4) minimising sum_i w_i |T src_i - tgt_i|^2 (proper rotation)."""
    return batched_kabsch(src[None], tgt[None], None if w is None else w[None])[0]


def batched_kabsch(src: np.ndarray, tgt: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """Kabsch for M problems at once: src, tgt (M, K, 3), w (M, K) -> T (M, 4, 4).

    Zero total weight gives the identity rotation about the centroid.
    """
    src = np.asarray(src, np.float64)
    tgt = np.asarray(tgt, np.float64)
    w = np.ones(src.shape[:2]) if w is None else np.asarray(w, np.float64)
    wsum = w.sum(axis=1, keepdims=True)  # (M, 1)
    wn = w / np.maximum(wsum, 1e-12)
    cs = np.einsum("mk,mkd->md", wn, src)  # (M, 3)
    ct = np.einsum("mk,mkd->md", wn, tgt)
    H = np.einsum("mk,mki,mkj->mij", wn, src - cs[:, None], tgt - ct[:, None])  # (M, 3, 3)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.swapaxes(Vt, 1, 2) @ np.swapaxes(U, 1, 2)))
    d = np.where(d == 0, 1.0, d)
    D = np.zeros_like(H)
    D[:, 0, 0] = 1.0
    D[:, 1, 1] = 1.0
    D[:, 2, 2] = d
    R = np.swapaxes(Vt, 1, 2) @ D @ np.swapaxes(U, 1, 2)
    t = ct - np.einsum("mij,mj->mi", R, cs)
    return make_transform(R, t)


def _normalise(f: np.ndarray) -> np.ndarray:
    f = np.asarray(f, np.float32)
    return f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-12)


def _best_partner(
    a: np.ndarray, b: np.ndarray, block_elems: int = 1 << 21, check: Callable[[], None] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """For each row of a (n, C): the row of b (m, C) with the largest dot product, and it.

    Row blocks keep each piece of the (n, m) product small enough to stay in cache;
    ``check`` (if given) runs before each block and may raise to stop the work.
    """
    best = np.empty(len(a), np.int64)
    value = np.empty(len(a), np.float32)
    step = max(1, block_elems // max(len(b), 1))
    for r0 in range(0, len(a), step):
        if check is not None:
            check()
        S = a[r0 : r0 + step] @ b.T  # (rows, m)
        jb = np.argmax(S, axis=1)
        best[r0 : r0 + len(S)] = jb
        value[r0 : r0 + len(S)] = S[np.arange(len(S)), jb]
    return best, value


#: up to this many similarities (4M: 16 MB) the mutual test takes one product
_ONE_PRODUCT_ELEMS = 1 << 22


def _mutual_in_one_product(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(mutual (n,) bool, best partner in b (n,), its score (n,)) from one (n, m) product,
    or None where a column's maximum is attained more than once (or is NaN).

    Where every column's maximum is attained by exactly one row, that row is the
    column's argmax, so row i is mutual iff its own best score is its partner column's
    maximum: the same answer as two argmaxes, for one product instead of two (a
    column-wise argmax is far slower than a column-wise max). Ties (e.g. padded,
    duplicated points) return None: the caller takes the exact two-product path.
    """
    if not len(a) or not len(b):
        return None
    S = a @ b.T  # (n, m)
    col_max = S.max(axis=0)  # (m,)
    # a NaN column counts 0 and a tied one 2 or more: check NaN on its own
    if np.isnan(col_max).any() or np.count_nonzero(S == col_max) != S.shape[1]:
        return None
    j_of_i = np.argmax(S, axis=1)
    score = S[np.arange(len(S)), j_of_i]
    return score == col_max[j_of_i], j_of_i, score


def mutual_matches(
    feat_src: np.ndarray,
    feat_tgt: np.ndarray,
    min_matches: int = 64,
    submit: Callable[..., Future] | None = None,
    check: Callable[[], None] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(i, j, score) of mutual nearest neighbours under cosine similarity.

    When fewer than ``min_matches`` are mutual, the best one-way matches (by score)
    are added so a pose can still be estimated; mutual ones always come first.
    ``submit`` (an executor's): the two directions run at once (matrix products and
    argmax release the GIL); worth it for thousands of rows, not for the network's 1024.
    ``check``: called between blocks of the products; it may raise to stop the work.

    Shapes: feat_src (n, C), feat_tgt (m, C) -> three (K,) arrays, best score first.
    """
    a, b = _normalise(feat_src), _normalise(feat_tgt)
    ns = len(a)
    mutual = _mutual_in_one_product(a, b) if submit is None and ns * len(b) <= _ONE_PRODUCT_ELEMS else None
    if mutual is None:
        # a second product beats an argmax down the columns
        backward = submit(_best_partner, b, a, check=check) if submit is not None else None
        j_of_i, score = _best_partner(a, b, check=check)
        i_of_j, _ = backward.result() if backward is not None else _best_partner(b, a, check=check)
        mutual = i_of_j[j_of_i] == np.arange(ns)
    else:
        mutual, j_of_i, score = mutual
    idx = np.flatnonzero(mutual)
    if len(idx) < min_matches:
        rest = np.flatnonzero(~mutual)
        rest = rest[np.argsort(-score[rest], kind="stable")][: min_matches - len(idx)]
        idx = np.concatenate([idx, rest])
    idx = idx[np.argsort(-score[idx], kind="stable")]
    return idx, j_of_i[idx], score[idx]


@dataclass
class PoseEstimate:
    T: np.ndarray  # (4, 4) target <- source
    inliers: np.ndarray  # (K,) bool over the input correspondences
    n_correspondences: int
    #: inliers of the best hypothesis that lies apart from the chosen one (more than
    #: 10 deg, or 3 inlier thresholds at the matches' centroid): the runner-up pose
    second_inliers: int = 0

    @property
    def inlier_ratio(self) -> float:
        return float(self.inliers.mean()) if self.n_correspondences else 0.0


def _count_inliers(T: np.ndarray, src: np.ndarray, tgt: np.ndarray, thr: float) -> np.ndarray:
    """T (M, 4, 4), src/tgt (K, 3) -> inlier mask (M, K)."""
    M = len(T)
    # one (K, 3) x (3, 3M) product moves src by every hypothesis at once
    Rt = np.swapaxes(T[:, :3, :3], 1, 2).transpose(1, 0, 2).reshape(3, 3 * M).astype(np.float32)
    moved = (src.astype(np.float32) @ Rt).reshape(len(src), M, 3)  # (K, M, 3)
    moved += T[None, :, :3, 3].astype(np.float32)
    moved -= tgt[:, None, :].astype(np.float32)
    return np.einsum("kmd,kmd->mk", moved, moved) < thr * thr


def _random_triplets(rng: np.random.Generator, K: int, n: int) -> np.ndarray:
    """n rows of three distinct indices in [0, K), uniformly (rejection of repeats)."""
    tri = rng.integers(0, K, size=(n, 3))
    while True:
        bad = (tri[:, 0] == tri[:, 1]) | (tri[:, 0] == tri[:, 2]) | (tri[:, 1] == tri[:, 2])
        if not bad.any():
            return tri
        tri[bad] = rng.integers(0, K, size=(int(bad.sum()), 3))


def consistent_pose(
    src: np.ndarray,
    tgt: np.ndarray,
    inlier_threshold: float,
    weights: np.ndarray | None = None,
    n_seeds: int = 64,
    n_random: int = 256,
    refine_iterations: int = 5,
    group_size: int = 10,
    seed: int = 0,
) -> PoseEstimate:
    """Robust rigid pose from putative correspondences src[k] <-> tgt[k] (K, 3).

    ``inlier_threshold`` (m) decides inliers and also the pairwise-length tolerance.
    ``weights`` (K,) ranks seeds (e.g. feature similarity); defaults to uniform.
    """
    src = np.asarray(src, np.float64)
    tgt = np.asarray(tgt, np.float64)
    K = len(src)
    if K < 3:
        return PoseEstimate(np.eye(4), np.zeros(K, bool), K)
    w = np.ones(K) if weights is None else np.asarray(weights, np.float64)
    hyps = []

    # spatial-compatibility hypotheses (SC^2-PCR style): true matches are consistent
    # with many others, so seeds are the best-connected correspondences; each seed's
    # hypothesis is fitted on the members of its consistent set that are themselves
    # most consistent with that set (second-order compatibility)
    ds = cdist(src, src)  # (K, K)
    dt = cdist(tgt, tgt)
    compat = (np.abs(ds - dt) < inlier_threshold).astype(np.float32)  # (K, K)
    degree = compat.sum(axis=1) * w
    seeds = np.argsort(-degree, kind="stable")[: min(n_seeds, K)]  # (S,)
    members = compat[seeds]  # (S, K) consistent with the seed
    second = (members @ compat) * members  # (S, K) consistency within the seed's set
    m = min(group_size, K)
    top = np.argsort(-second, axis=1, kind="stable")[:, :m]  # (S, m)
    hyps.append(batched_kabsch(src[top], tgt[top], w[top] * (np.take_along_axis(second, top, 1) > 0)))

    # random minimal triplets (RANSAC), drawn deterministically
    rng = np.random.default_rng(seed)
    tri = _random_triplets(rng, K, n_random) if n_random else None
    if tri is not None:
        hyps.append(batched_kabsch(src[tri], tgt[tri]))
    T_all = np.concatenate(hyps)
    inl = _count_inliers(T_all, src, tgt, inlier_threshold)  # (M, K)
    best = int(np.argmax((inl * w[None]).sum(axis=1)))
    T = T_all[best]
    mask = inl[best]
    second = _runner_up(T_all, best, inl.sum(axis=1), src.mean(axis=0), 3.0 * inlier_threshold)
    # local optimisation: re-fit on inliers with a shrinking Cauchy-like weight
    for it in range(refine_iterations):
        if mask.sum() < 3:
            break
        moved = src @ T[:3, :3].T + T[:3, 3]
        r2 = np.sum((moved - tgt) ** 2, axis=1)
        rw = w * mask / (1.0 + r2 / (inlier_threshold * inlier_threshold))
        T_new = weighted_kabsch(src, tgt, rw)
        mask_new = _count_inliers(T_new[None], src, tgt, inlier_threshold)[0]
        if mask_new.sum() < mask.sum():
            break
        T, mask = T_new, mask_new
    return PoseEstimate(T, mask, K, second)


def _runner_up(T_all: np.ndarray, best: int, counts: np.ndarray, at: np.ndarray, apart_m: float) -> int:
    """Most inliers among the hypotheses (M, 4, 4) that lie apart from ``T_all[best]``:
    rotated more than 10 deg from it, or moving the point ``at`` more than ``apart_m``
    away from where it puts it (0 when every hypothesis agrees with the best)."""
    Rb = T_all[best, :3, :3]
    cos = (np.einsum("mij,ij->m", T_all[:, :3, :3], Rb) - 1.0) / 2.0  # trace(R_m^T R_b) form
    moved = T_all[:, :3, :3] @ at + T_all[:, :3, 3]
    shift = np.linalg.norm(moved - moved[best], axis=1)
    apart = (cos < np.cos(np.radians(10.0))) | (shift > apart_m)
    return int(counts[apart].max()) if apart.any() else 0


def sample_spacing(points: np.ndarray) -> float:
    """Median nearest-neighbour distance of the points (m), coincident ones left out.

    Shapes: points (n, 3) -> a scalar (0 when every point coincides).
    """
    d, _ = cKDTree(points).query(points, k=2)
    pos = d[:, 1][d[:, 1] > 0]
    return float(np.median(pos)) if len(pos) else 0.0


def correspondence_pose(
    source_points: np.ndarray,
    target_points: np.ndarray,
    source_features: np.ndarray,
    target_features: np.ndarray,
    voxel_size: float,
    spacing: float | None = None,
) -> tuple[np.ndarray, dict]:
    """Pose from per-point features of the N network points (any common frame pair).

    Mutual matches of the features, then ``consistent_pose`` with inliers within 1.5
    sample spacings: the two clouds are sampled independently, so true partners lie up
    to about a spacing apart.

    Args:
        source_points, target_points: (N, 3) the points the features belong to.
        source_features, target_features: (N, C) per-point invariant features.
        voxel_size: the profile's voxel; the spacing used is at least this.
        spacing: the source's sample spacing, if known (else computed here).

    Returns:
        (T_target_source (4, 4), {"n_correspondences", "inlier_ratio", "second_inliers"}).
    """
    i, j, sim = mutual_matches(source_features, target_features)
    spacing = max(sample_spacing(source_points) if spacing is None else spacing, voxel_size)
    est = consistent_pose(
        source_points[i], target_points[j], inlier_threshold=1.5 * spacing, weights=np.maximum(sim, 1e-3)
    )
    return est.T, {
        "n_correspondences": est.n_correspondences,
        "inlier_ratio": est.inlier_ratio,
        "second_inliers": est.second_inliers,
    }
