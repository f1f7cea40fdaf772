"""Dense local shape descriptors of the network's keypoints (numpy + scipy, no torch).

The network sees only N = 1024 sampled points, a few per square metre of surface. Each
keypoint therefore gets a descriptor computed on the *whole* voxelised cloud around it,
which the network's graph layers then refine (the paper's "supplied descriptor" path,
its ablation rows 1-2). The descriptor is intrinsic: it needs no sensor origin and no
global frame, so it does not change with where the caller's frame is, how the scan is
rotated or which sensor made it (densities above the support grid are averaged away).

Per keypoint p (``keypoint_descriptors``):
1. Support: the voxel centroids re-voxelised on a grid of ``SUPPORT_GRID`` profile voxels
   (an even surface sampling whatever the sensor's density), in a KD-tree.
2. Normals: smallest eigenvector of the ``NORMAL_NEIGHBOURS`` nearest support points, for
   p and for its support neighbours q (the up to ``NEIGHBOURS`` nearest within
   ``RADIUS`` profile voxels). p's normal n_p is oriented toward the centroid of its
   neighbours; each n_q is oriented to agree with n_p (n_p . n_q >= 0). Both are
   decided by the local geometry alone, hence rigid-motion invariant.
3. Histograms over the neighbours, with d = q - p, r = |d| / radius, h = n_p . d / radius:
   - a spin image (Johnson & Hebert 1999): radial distance from the normal axis
     sqrt(r^2 - h^2) in 6 bins x height h in 8 bins (48 values);
   - n_p . n_q in 8 bins (surface bending);
   - n_q . d / |d| in 8 bins (how the neighbour's surface faces p).
   Each of the three parts sums to 1; the descriptor is their element-wise square root
   (the Hellinger map: cosine similarity of the result is the Bhattacharyya coefficient
   of the histograms, which matches histograms better than their raw dot product; the
   measurement is in docs/training.md). A keypoint with no neighbour gets zeros.

Shapes: keypoints (N, 3), voxels (m, 3) in one frame (metres) -> (N, ``DIM``) float32.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .icp import smallest_eigenvectors

__all__ = ["DIM", "SUPPORT_GRID", "RADIUS", "NEIGHBOURS", "NORMAL_NEIGHBOURS", "keypoint_descriptors", "support_points"]

#: support grid, in profile voxels
SUPPORT_GRID = 3.0
#: neighbourhood radius, in profile voxels (0.9 m indoor, 5.4 m outdoor)
RADIUS = 18.0
#: most support neighbours per keypoint
NEIGHBOURS = 96
#: support points per normal estimate
NORMAL_NEIGHBOURS = 12
_RADIAL_BINS, _HEIGHT_BINS, _ANGLE_BINS = 6, 8, 8
DIM = _RADIAL_BINS * _HEIGHT_BINS + 2 * _ANGLE_BINS


def support_points(voxels: np.ndarray, voxel_size: float) -> np.ndarray:
    """The support cloud (s, 3) float64: centroids of ``voxels`` on the support grid."""
    from .preprocess import voxel_downsample  # preprocess imports this module

    return voxel_downsample(voxels, SUPPORT_GRID * voxel_size)[0].astype(np.float64)


def _normals(points: np.ndarray, tree: cKDTree, queries: np.ndarray) -> np.ndarray:
    k = min(NORMAL_NEIGHBOURS, len(points))
    _, idx = tree.query(queries, k=k)
    nb = points[idx.reshape(len(queries), k)]
    nb = nb - nb.mean(axis=1, keepdims=True)
    return smallest_eigenvectors(np.swapaxes(nb, 1, 2) @ nb)


def _histogram(
    rows: np.ndarray, values: np.ndarray, bins: int, lo: float, hi: float, weight: np.ndarray, m: int
) -> np.ndarray:
    b = np.clip(((values - lo) * (bins / (hi - lo))).astype(np.int64), 0, bins - 1)
    return np.bincount(rows * bins + b, weights=weight, minlength=m * bins).reshape(m, bins)


def keypoint_descriptors(keypoints: np.ndarray, voxels: np.ndarray, voxel_size: float) -> np.ndarray:
    """Descriptors (N, DIM) float32 of ``keypoints`` (N, 3) from the cloud ``voxels`` (m, 3).

    Args:
        keypoints: the points to describe, in the frame of ``voxels`` (any rigid frame).
        voxels: the voxelised cloud (the profile's voxels), the keypoints' support.
        voxel_size: the profile's voxel size in metres; every scale is a multiple of it.
    """
    Q = np.asarray(keypoints, np.float64)
    m = len(Q)
    out = np.zeros((m, DIM), np.float32)
    if m == 0 or len(voxels) < NORMAL_NEIGHBOURS:
        return out
    # a local frame for the arithmetic: distances in float64 about the cloud's centre
    centre = Q.mean(axis=0)
    S = support_points(np.asarray(voxels, np.float64) - centre, voxel_size)
    Q = Q - centre
    if len(S) < NORMAL_NEIGHBOURS:
        return out
    radius = RADIUS * voxel_size
    tree = cKDTree(S, balanced_tree=False)
    k = min(NEIGHBOURS, len(S))
    dist, nb = tree.query(Q, k=k, distance_upper_bound=radius)
    dist, nb = dist.reshape(m, k), nb.reshape(m, k)
    ok = np.isfinite(dist) & (dist > 1e-9 * voxel_size)  # (m, k)
    nb = np.where(ok, nb, 0)
    dist = np.where(ok, dist, radius)
    need = np.zeros(len(S), bool)
    need[nb[ok]] = True
    need = np.flatnonzero(need)
    n_support = np.zeros((len(S), 3))
    if len(need):
        n_support[need] = _normals(S, tree, np.take(S, need, axis=0))
    n_key = _normals(S, tree, Q)
    okf = ok.astype(np.float64)
    count = ok.sum(axis=1)
    w = okf / np.maximum(count, 1)[:, None]  # (m, k): each keypoint's histograms sum to 1
    nbS = np.take(S, nb, axis=0)  # (m, k, 3), dense: invalid slots carry weight 0
    centroid = np.einsum("mk,mkd->md", okf, nbS) / np.maximum(count, 1)[:, None]
    flip = np.einsum("ij,ij->i", n_key, centroid - Q) < 0
    n_key[flip] *= -1.0

    d = nbS - Q[:, None, :]
    nq = np.take(n_support, nb, axis=0)
    c = np.einsum("md,mkd->mk", n_key, nq)
    sign = np.where(c < 0, -1.0, 1.0)
    c = np.abs(c)
    h = np.einsum("md,mkd->mk", n_key, d) / radius
    r = dist / radius
    radial = np.sqrt(np.maximum(r * r - h * h, 0.0))
    facing = np.einsum("mkd,mkd->mk", nq, d) * sign / np.maximum(dist, 1e-12)
    rows = np.broadcast_to(np.arange(m)[:, None], ok.shape)
    rb = np.clip((radial * _RADIAL_BINS).astype(np.int64), 0, _RADIAL_BINS - 1)
    hb = np.clip(((h + 1.0) * (_HEIGHT_BINS / 2)).astype(np.int64), 0, _HEIGHT_BINS - 1)
    spin = np.bincount(
        (rows * (_RADIAL_BINS * _HEIGHT_BINS) + rb * _HEIGHT_BINS + hb).ravel(),
        weights=w.ravel(),
        minlength=m * _RADIAL_BINS * _HEIGHT_BINS,
    ).reshape(m, -1)
    bend = _histogram(rows.ravel(), c.ravel(), _ANGLE_BINS, 0.0, 1.0, w.ravel(), m)
    face = _histogram(rows.ravel(), facing.ravel(), _ANGLE_BINS, -1.0, 1.0, w.ravel(), m)
    out[:] = np.sqrt(np.concatenate([spin, bend, face], axis=1))
    return out
