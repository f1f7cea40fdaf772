"""The pair's local frame: where the pipeline voxelises, samples, solves, refines and scores.

A caller's coordinates may lie anywhere (map frames up to 1e6 m out). The pipeline
works in a local float64-anchored frame that moves with the clouds, so that shifting
both clouds by one vector changes nothing but the final mapping back:

1. ``local_frame``: the local frame's origin of each cloud in the caller's frame. The
   target's origin is the mean of its valid points; the source shares it, so both are
   voxelised on one grid (the same place in both scans gets the same voxel keys, hence
   the same sample). Decision: a source whose own mean lies more than
   ``SHARED_FRAME_RADIUS_M`` from the target's gets its own mean instead. Reason: a
   scan in its sensor frame sent against a map in world coordinates would otherwise sit
   kilometres out in float32 local coordinates (6 cm steps at 1e6 m); the two clouds are
   then in different frames anyway, so a shared grid buys nothing.
2. ``model.geometry.preprocess.prepare_cloud(..., frame_origin=...)``: each cloud's valid
   points minus its origin, in float64, before voxelising; everything after is float32 in
   the local frame (``PreparedCloud.local_voxels``).
3. Solvers, ICP and scoring work on local poses; ``PreparedPair.from_local`` maps the
   result back: ``T_target_source = Trans(o_t) @ T_local @ Trans(-o_s)`` in float64.

Both origins are functions of the clouds only (not of the caller's frame), so a common
shift ``v`` moves them by ``v`` and leaves every local coordinate as it was, up to the
float64 rounding of the caller's own coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.geometry.preprocess import valid_mean

__all__ = ["SHARED_FRAME_RADIUS_M", "LocalFrame", "local_frame", "frame_from_means"]

#: a source mean within this distance of the target's shares the target's origin (m)
SHARED_FRAME_RADIUS_M = 1000.0


@dataclass(frozen=True)
class LocalFrame:
    """The origins (3,) float64 of the source's and the target's local frames, in their
    caller's frames (equal when the pair shares one)."""

    source_origin: np.ndarray
    target_origin: np.ndarray

    @property
    def shared(self) -> bool:
        """Whether both clouds are voxelised on one grid."""
        return bool(np.array_equal(self.source_origin, self.target_origin))


def local_frame(source: np.ndarray, target: np.ndarray) -> LocalFrame:
    """The local frame of a pair (module docstring, step 1).

    Args:
        source, target: (n, 3) / (m, 3) clouds in the caller's frames (any float dtype;
            float64 is read as float64).

    Returns:
        The origins; a cloud without a valid point gets (0, 0, 0) (preprocessing then
        refuses it with too few points).

    Raises:
        ValueError: not an (n, 3) numeric array.
    """
    return frame_from_means(valid_mean(source), valid_mean(target))


def frame_from_means(source_mean: np.ndarray, target_mean: np.ndarray) -> LocalFrame:
    """The local frame from the clouds' valid-point means (3,) (module docstring, step 1)."""
    o_t = np.asarray(target_mean, np.float64).reshape(3).copy()
    m_s = np.asarray(source_mean, np.float64).reshape(3)
    o_s = o_t if np.linalg.norm(m_s - o_t) <= SHARED_FRAME_RADIUS_M else m_s
    return LocalFrame(o_s.copy(), o_t)
