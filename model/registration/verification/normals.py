"""Normal agreement: surfaces that a right pose lays on each other face the same way.

For the source's inliers and their nearest target voxels, the mean of |n_s . n_t| with
n_s rotated into the target frame (normals are unsigned: a voxel's normal has no
outside). Wrong poses that fit within tau often do so across surfaces (a wall against
a floor), which this catches where fitness does not.
"""

from __future__ import annotations

import numpy as np

from model.geometry.icp import TargetIndex

__all__ = ["normal_agreement"]


def normal_agreement(
    T: np.ndarray, source: TargetIndex, target: TargetIndex, source_rows: np.ndarray, target_rows: np.ndarray
) -> float:
    """Mean |cos| between the normals of matched voxels, in [0, 1] (0 without matches).

    Args:
        T: (4, 4) maps source into target.
        source, target: the voxels' indices (they compute and cache normals).
        source_rows, target_rows: (k,) matched rows.
    """
    if len(source_rows) == 0:
        return 0.0
    ns = source.normals(source_rows) @ np.asarray(T, np.float64)[:3, :3].T
    nt = target.normals(target_rows)
    return float(np.mean(np.abs(np.sum(ns * nt, axis=1))))
