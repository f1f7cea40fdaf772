"""A pose graph from the service's answers, optimised with GTSAM; the merged map.

What ``equigspr odometry --loop-closures`` runs after the sequential steps:

1. ``loop_candidates``: pairs of scans far apart in the sequence whose chained odometry
   poses lie within a radius (where place recognition would propose a loop);
2. each candidate is registered with the chained relative pose as ``initial_guess`` and
   the gate; a refusal (``guess_mismatch``, or any other 4xx) drops the candidate, so a
   wrong loop proposal never reaches the graph;
3. ``optimise``: one ``gtsam.BetweenFactorPose3(target, source, T_target_source, noise)``
   per answer, its noise the answer's ``covariance`` (GTSAM ``Pose3`` local coordinates,
   the service's convention: docs/information.md); loop edges under a Cauchy kernel, so
   a wrong one that passed the gate is down-weighted rather than bending the map; a
   prior fixes scan 0 at the identity; Levenberg-Marquardt from the chained poses;
4. ``merged_map``: every scan voxelised, moved by its optimised pose, merged on one grid.

``gtsam`` is imported only here and only when a graph is built (the client extra pins it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

__all__ = ["Edge", "edge_of", "loop_candidates", "optimise", "merged_map", "WEAK_COVARIANCE"]

#: the noise of a step the service did not answer (the odometry kept the previous motion):
#: 1 rad and 10 m standard deviation, so the graph stays connected but the step holds nothing
WEAK_COVARIANCE = np.diag([1.0, 1.0, 1.0, 100.0, 100.0, 100.0])
#: Cauchy kernel width of loop edges, in standard deviations of their own noise
LOOP_KERNEL = 3.0


@dataclass(frozen=True)
class Edge:
    """One constraint: ``T`` maps scan ``source``'s points into scan ``target``'s frame."""

    target: int
    source: int
    T: np.ndarray  #: (4, 4) T_target_source
    covariance: np.ndarray  #: (6, 6) in GTSAM Pose3 local coordinates (rotation first)
    loop: bool = False


def edge_of(target: int, source: int, response, loop: bool = False) -> Edge:
    """The edge of a ``RegistrationResponse`` (its covariance, or ``WEAK_COVARIANCE``
    where the answer has none: a service that does not send it, or a free direction)."""
    cov = getattr(response, "covariance", None)
    cov = WEAK_COVARIANCE if cov is None else np.asarray(cov, np.float64)
    return Edge(target, source, np.asarray(response.T_target_source, np.float64), cov, loop)


def loop_candidates(poses: np.ndarray, min_gap: int, radius: float) -> list[tuple[int, int]]:
    """(i, j), i < j - min_gap + 1, whose poses (n, 4, 4) lie within ``radius`` m: for each j,
    the nearest such i (one proposal per scan)."""
    out = []
    p = np.asarray(poses, np.float64)[:, :3, 3]
    for j in range(len(p)):
        i_max = j - min_gap
        if i_max < 0:
            continue
        d = np.linalg.norm(p[: i_max + 1] - p[j], axis=1)
        i = int(np.argmin(d))
        if d[i] <= radius:
            out.append((i, j))
    return out


def _noise(gtsam, cov: np.ndarray, loop: bool):
    cov = 0.5 * (cov + cov.T)
    base = gtsam.noiseModel.Gaussian.Covariance(cov)
    if not loop:
        return base
    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(LOOP_KERNEL), base)


def optimise(initial: np.ndarray, edges: Iterable[Edge], prior_sigma: float = 1e-6) -> tuple[np.ndarray, float]:
    """(optimised poses (n, 4, 4), final graph error) from ``initial`` (n, 4, 4) poses
    (scan frame -> scan 0's frame) and the edges; scan 0 held at ``initial[0]``."""
    import gtsam

    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k, P in enumerate(np.asarray(initial, np.float64)):
        values.insert(k, gtsam.Pose3(P))
    graph.add(
        gtsam.PriorFactorPose3(
            0, gtsam.Pose3(np.asarray(initial[0], np.float64)), gtsam.noiseModel.Isotropic.Sigma(6, prior_sigma)
        )
    )
    for e in edges:
        graph.add(gtsam.BetweenFactorPose3(e.target, e.source, gtsam.Pose3(e.T), _noise(gtsam, e.covariance, e.loop)))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    poses = np.stack([result.atPose3(k).matrix() for k in range(len(initial))])
    return poses, float(graph.error(result))


def merged_map(scans: Sequence[np.ndarray], poses: np.ndarray, voxel: float) -> np.ndarray:
    """(m, 3) float32: every scan voxelised at ``voxel`` m, moved by its pose, and the
    union voxelised again (one point per occupied voxel: its centroid)."""
    from model.geometry.preprocess import voxel_downsample

    parts = []
    for pts, P in zip(scans, poses):
        pts = np.asarray(pts, np.float64)
        pts = pts[np.isfinite(pts).all(axis=1) & (pts != 0).any(axis=1)]
        if not len(pts):
            continue
        o = pts.mean(axis=0)  # the grid's anchor; centroids come back relative to it
        v = voxel_downsample(pts, voxel, origin=o)[0].astype(np.float64) + o
        parts.append(v @ P[:3, :3].T + P[:3, 3])
    if not parts:
        return np.zeros((0, 3), np.float32)
    merged = np.concatenate(parts)
    o = merged.mean(axis=0)
    return (voxel_downsample(merged, voxel, origin=o)[0].astype(np.float64) + o).astype(np.float32)
