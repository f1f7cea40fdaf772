"""The refine stage: point-to-plane ICP of the voxelised source onto the voxelised target.

The first match radius is ``start_spacings`` sample spacings of the network points (the
solver's pose is good to about that), the last ``end_voxels`` profile voxels; while the
radius is over ``coarse_radius_voxels`` only a subset of the source is matched
(``model.geometry.icp.point_to_plane_icp``). ICP iterations check the deadline.
"""

from __future__ import annotations

import numpy as np

from model.geometry.icp import IcpResult, point_to_plane_icp
from model.geometry.preprocess import PreparedPair

from .config import IcpConfig
from .pair_cache import PairCache

__all__ = ["refine"]


def refine(pair: PreparedPair, T: np.ndarray, cache: PairCache, config: IcpConfig) -> IcpResult:
    """ICP from ``T`` (4, 4); the result's ``T`` is the refined pose."""
    vs = pair.profile.voxel_size
    return point_to_plane_icp(
        pair.source.local_voxels,
        cache.target_index,
        T,
        max_distance=config.start_spacings * cache.source_spacing,
        min_distance=config.end_voxels * vs,
        coarse_radius=config.coarse_radius_voxels * vs,
        coarse_points=config.coarse_points,
        max_source_points=config.max_source_points,
        iterations=config.iterations,
        shrink_iterations=config.shrink_iterations,
        tolerance=config.tolerance,
        robust_scale=config.robust_scale,
        final_robust_scale=config.final_robust_scale,
        check=cache.deadline.checker("refine (ICP)"),
    )
