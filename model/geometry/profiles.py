"""Sensor profiles: the paper's per-dataset settings, in one place.

indoor  = 3DMatch-like RGB-D fragments; outdoor = KITTI-like LiDAR sweeps. Voxel sizes,
graph kinds, success thresholds (RE, TE) and the correspondence threshold tau are the
paper's (Experiments section).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

ProfileName = Literal["indoor", "outdoor"]


@dataclass(frozen=True)
class Profile:
    name: ProfileName
    voxel_size: float  # m, voxel-grid downsampling before sampling N points
    graph: Literal["ball", "knn"]
    radius: float  # m, ball-query radius (indoor); a scale hint for knn
    max_re_deg: float  # success threshold on rotation error
    max_te_m: float  # success threshold on translation error
    tau: float  # m, correspondence / inlier threshold for F1, RMSE, fitness

    def success(self, re_deg: float, te_m: float) -> bool:
        return bool(re_deg < self.max_re_deg and te_m < self.max_te_m)


PROFILES: dict[str, Profile] = {
    "indoor": Profile("indoor", 0.05, "ball", 0.30, 15.0, 0.30, 0.10),
    "outdoor": Profile("outdoor", 0.30, "knn", 1.80, 5.0, 0.60, 0.60),
}


def get_profile(name: str) -> Profile:
    """The profile called ``name``; ValueError naming the choices otherwise."""
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown profile {name!r}; expected one of {sorted(PROFILES)}") from None
