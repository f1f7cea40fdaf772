"""Overlap in both directions, and the residual distribution of the overlap.

One-way fitness (the share of the source within tau of the target) cannot reject a small
source laid on a large target: it fits somewhere. The reverse direction can, if it is
asked locally: of the target's voxels around the aligned source (inside the source's
box grown by tau, and within ``reach_taus`` tau of a source voxel), the share that the source explains
within tau. The whole target is not asked, so a scan on a large map (scan-to-map) still
passes where it is right.

The residuals of the source's inliers say how tight the fit is: after ICP a right pose
leaves residuals well under tau, a wrong pose that touches surfaces here and there
leaves them spread over the whole tau ball.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from model.geometry.transforms import invert_transform, transform_points

__all__ = ["Overlap", "overlap", "thin"]


@dataclass(frozen=True)
class Overlap:
    """The two-way overlap cues of one pose (all in [0, 1])."""

    fitness: float  #: share of source voxels within tau of the target
    reverse: float  #: share of the target voxels around the aligned source within tau of it
    residual_median: float  #: median inlier residual / tau (NaN without inliers)
    tight_share: float  #: share of the inliers within tau / 4
    source_rows: np.ndarray  #: (k,) source voxel rows of the inliers
    target_rows: np.ndarray  #: (k,) their nearest target voxel rows


def thin(n: int, most: int) -> np.ndarray:
    """At most ``most`` rows of ``n``, an even stride (voxels are in lexicographic order)."""
    return np.arange(0, n, int(np.ceil(n / most)) if n > most else 1)


def overlap(
    source: np.ndarray,
    target: np.ndarray,
    T: np.ndarray,
    tau: float,
    target_tree: cKDTree,
    source_tree: cKDTree,
    max_points: int = 3000,
    reach_taus: float = 3.0,
) -> Overlap:
    """The overlap cues of pose ``T`` (4, 4) (module docstring).

    Args:
        source, target: (n, 3), (m, 3) voxels in their own frames.
        T: maps source into target.
        tau: the profile's inlier distance.
        target_tree, source_tree: KD-trees of ``target`` and ``source``.
        max_points: voxels asked per direction (an even stride).
        reach_taus: how far around the aligned source the reverse direction looks.
    """
    rows = thin(len(source), max_points)
    d, j = target_tree.query(transform_points(T, source[rows]), distance_upper_bound=tau)
    inl = np.isfinite(d)
    fitness = float(inl.mean()) if len(rows) else 0.0
    res = d[inl] / tau
    # the target around the source, in the source's frame
    trows = thin(len(target), max_points)
    back = transform_points(invert_transform(T), target[trows])
    lo, hi = source.min(axis=0) - tau, source.max(axis=0) + tau  # a flat source's box has a thickness
    inside = np.all((back >= lo) & (back <= hi), axis=1)
    dt, _ = source_tree.query(back[inside], distance_upper_bound=reach_taus * tau)
    near = np.isfinite(dt)
    reverse = float((dt[near] <= tau).mean()) if near.any() else 0.0
    return Overlap(
        fitness=fitness,
        reverse=reverse,
        residual_median=float(np.median(res)) if len(res) else float("nan"),
        tight_share=float((res <= 0.25).mean()) if len(res) else 0.0,
        source_rows=rows[inl],
        target_rows=j[inl],
    )
