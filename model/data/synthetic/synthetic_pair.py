"""The result type of the generator (``SyntheticPair``) and how its overlap is measured."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from scipy.spatial import cKDTree

from model.data.synthetic.primitives import apply_transform
from model.geometry.preprocess import voxel_downsample

Profile = Literal["indoor", "outdoor"]


#: Overlap = share of source points with a target point within this distance after the
#: ground truth, both clouds voxel-downsampled at OVERLAP_VOXEL first. Indoor: 5 cm, the
#: 3DMatch benchmark's rule; outdoor: 30 cm, the same "distance = voxel size" rule at the
#: outdoor profile's voxel (also the check in shared/data/README.md).
OVERLAP_DISTANCE: dict[str, float] = {"indoor": 0.05, "outdoor": 0.30}
OVERLAP_VOXEL: dict[str, float] = {"indoor": 0.05, "outdoor": 0.30}


@dataclass
class SyntheticPair:
    """One registration pair with exact ground truth.

    ``source``/``target``: (n, 3)/(m, 3) float32 in their own sensor frames;
    ``T_target_source`` (4, 4) float64 maps source points into the target frame;
    ``overlap``: share of source points (voxelised at OVERLAP_VOXEL) with a target point
    within OVERLAP_DISTANCE after the ground truth; ``source_origin``/``target_origin``:
    sensor centres in their own frames (zeros: LiDAR centre, fragment's first camera).
    ``info``: generation details (poses, frame gap, attempts, counts), for diagnostics.
    """

    source: np.ndarray
    target: np.ndarray
    T_target_source: np.ndarray
    overlap: float
    profile: Profile
    seed: int
    source_origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    target_origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    info: dict[str, Any] = field(default_factory=dict)


def overlap_ratio(source: np.ndarray, target: np.ndarray, T_target_source: np.ndarray, profile: str) -> float:
    """Share of the voxelised source within the profile's distance of the voxelised target."""
    vs = OVERLAP_VOXEL[profile]
    src, _ = voxel_downsample(source, vs)
    tgt, _ = voxel_downsample(target, vs)
    return overlap_voxels(src, tgt, T_target_source, profile)


def overlap_voxels(src: np.ndarray, tgt: np.ndarray, T_target_source: np.ndarray, profile: str) -> float:
    if len(src) == 0 or len(tgt) == 0:
        return 0.0
    d, _ = cKDTree(tgt).query(
        apply_transform(T_target_source, src), k=1, distance_upper_bound=OVERLAP_DISTANCE[profile] * 1.01
    )
    return float(np.mean(d <= OVERLAP_DISTANCE[profile]))
