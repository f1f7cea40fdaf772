"""Fast Point Feature Histograms (Rusu et al., ICRA 2009), vectorised numpy + scipy.

A classical, training-free local descriptor: for a point p with normal n_p and each
neighbour q within ``radius`` (normal n_q), the Darboux frame u = n_s, v = d x u / |d x u|,
w = u x v of the pair (s = the point whose normal makes the smaller angle with the
line d between them, so the pair's feature does not depend on its order) gives

    alpha = v . n_t,   phi = u . d / |d|,   theta = atan2(w . n_t, u . n_t)

binned into 11 bins each (SPFH: 33 values, each part summing to 100). The FPFH of p is
its SPFH plus the 1/|d|^2-weighted mean of its neighbours' SPFHs (each 11-bin part of
that mean normalised to 100): Open3D's definition, which this reproduces to float32
rounding when given the same normals (``tests/model/test_fpfh.py``).

Neighbourhoods are the ``max_neighbours`` nearest points within ``radius`` (Open3D's
hybrid search), so the cost is bounded, O(m k), however dense the cloud.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

__all__ = ["fpfh", "BINS"]

BINS = 11


def _bins(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return np.clip(((values - lo) * (BINS / (hi - lo))).astype(np.int64), 0, BINS - 1)


def fpfh(
    points: np.ndarray,
    normals: np.ndarray,
    radius: float,
    max_neighbours: int = 32,
    tree: cKDTree | None = None,
) -> np.ndarray:
    """FPFH descriptors (m, 33) float32 of ``points`` (m, 3) with unit ``normals`` (m, 3).

    A point without neighbours within ``radius`` gets zeros.
    """
    P = np.asarray(points, np.float64)
    m = len(P)
    if m < 2:  # no pairs at all
        return np.zeros((m, 3 * BINS), np.float32)
    tree = tree if tree is not None else cKDTree(P)
    k = min(max_neighbours + 1, m)
    dist, nb = tree.query(P, k=k, distance_upper_bound=radius)  # (m, k), the point itself first
    dist, nb = dist[:, 1:].ravel(), nb[:, 1:].ravel()
    row = np.repeat(np.arange(m), k - 1)
    keep = np.isfinite(dist) & (dist > 0)  # in radius; coincident points carry no direction
    i, j, dist = row[keep], nb[keep], dist[keep]  # directed pairs p_i -> p_j, (E,)
    # np.take: faster than fancy indexing for these (E, 3) row gathers
    d = (np.take(P, j, axis=0) - np.take(P, i, axis=0)) / dist[
        :, None
    ]  # (E, 3) unit directions (float64: the swap below is a near-tie on planes)
    n = np.asarray(normals, np.float64)
    ni, nj = np.take(n, i, axis=0), np.take(n, j, axis=0)

    # four scalars per pair give the three angles: with a1 = n_i.d, a2 = n_j.d,
    # c = n_i.n_j, tr = d.(n_i x n_j), the swap making phi = a1 | -a2 and d.n_t = a2 | -a1,
    # s = |d x u| = sqrt(1 - phi^2): alpha = tr / s, theta = atan2((d.n_t - phi c) / s, c)
    a1 = np.einsum("ed,ed->e", d, ni)
    a2 = np.einsum("ed,ed->e", d, nj)
    c = np.einsum("ed,ed->e", ni, nj)
    tr = np.einsum("ed,ed->e", d, np.cross(ni, nj))
    swap = np.abs(a1) < np.abs(a2)
    phi = np.where(swap, -a2, a1)
    dnt = np.where(swap, -a1, a2)
    sin = np.sqrt(np.maximum(1.0 - phi * phi, 0.0))
    ok = sin > 1e-6  # d along the normal: the frame is undefined, the pair is skipped
    sin = np.where(ok, sin, 1.0)
    alpha = tr / sin
    theta = np.arctan2((dnt - phi * c) / sin, c)

    # SPFH: each point's histogram over its neighbours, each part summing to 100
    io = i[ok]
    count = np.bincount(io, minlength=m)
    w_pair = (100.0 / np.maximum(count, 1))[io]
    spfh = np.zeros((m, 3 * BINS))
    for part, (vals, lo, hi) in enumerate(((theta, -np.pi, np.pi), (alpha, -1.0, 1.0), (phi, -1.0, 1.0))):
        spfh[:, part * BINS : (part + 1) * BINS] = np.bincount(
            io * BINS + _bins(vals[ok], lo, hi), weights=w_pair, minlength=m * BINS
        ).reshape(m, BINS)

    # FPFH: own SPFH + normalised 1/d^2-weighted sum of the neighbours' SPFHs
    # the pairs come grouped by i (the query's rows), each (i, j) once: CSR directly,
    # its columns sorted as the COO route sorts them (same sums, bit for bit; cheaper
    # than that route, whose sort is most of its cost)
    indptr = np.zeros(m + 1, np.int64)
    np.cumsum(np.bincount(i, minlength=m), out=indptr[1:])
    W = sparse.csr_matrix((1.0 / (dist * dist), j, indptr), shape=(m, m))
    W.sort_indices()
    parts = (W @ spfh).reshape(m, 3, BINS)
    sums = parts.sum(axis=2, keepdims=True)
    parts = np.where(sums > 0, 100.0 * parts / np.where(sums > 0, sums, 1.0), 0.0)
    return (spfh + parts.reshape(m, 3 * BINS)).astype(np.float32)
