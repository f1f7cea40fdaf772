"""Outdoor pairs: two LiDAR sweeps of one scene from two poses, each in its own sensor frame.

Ground truth: ``T_target_source = inv(P_world_target) @ P_world_source``, exact in float64.
"""

from __future__ import annotations

import math

import numpy as np

from model.data.synthetic.lidars import SpinningLidar
from model.data.synthetic.primitives import apply_transform
from model.data.synthetic.scenes_outdoor import OutdoorScene
from model.data.synthetic.seeds import rng_stream
from model.data.synthetic.synthetic_pair import SyntheticPair, overlap_ratio
from model.data.synthetic.trajectories import vehicle_pose
from model.geometry.transforms import compose, invert_transform


def make_outdoor_pair(
    seed: int,
    *,
    min_distance: float = 0.5,
    max_distance: float = 15.0,
    max_yaw_deg: float = 20.0,
    sensor_height: float = 1.73,
    lidar: SpinningLidar | None = None,
    min_overlap: float = 0.0,
    max_overlap: float = 1.0,
    max_attempts: int = 8,
) -> SyntheticPair:
    """Two LiDAR sweeps of a random street from poses ``min_distance``-``max_distance``
    apart along the road (either direction), headings differing by up to ``max_yaw_deg``
    (normal, sigma = max/3, clipped), lateral moves up to 1 m (lane keeping / change).
    Source = first pose, target = second. Optionally resampled until the overlap is in
    [min_overlap, max_overlap]."""
    lid = lidar or SpinningLidar()
    for attempt in range(max_attempts):
        scene_key = [int(seed), 3, attempt]
        rng = rng_stream(*scene_key)  # builds the scene first, then draws the poses and the scans
        scene = OutdoorScene.random(rng)
        lane = max(scene.road_half_width - 2.4 - 1.0, 0.0)  # clear of cars parked at the curb
        heading = 0.0 if rng.random() < 0.5 else np.pi
        x0, y0 = rng.uniform(-5, 5), rng.uniform(-lane, lane)
        dist = rng.uniform(min_distance, max_distance)
        direction = heading + (0.0 if rng.random() < 0.5 else np.pi)
        dy = float(np.clip(rng.normal(0, 0.4), -1.0, 1.0))
        dy = float(np.clip(y0 + dy, -lane, lane) - y0)
        # distance in the ground plane ~ distance in space (slope < 6 %): solve for dx
        dx = math.sqrt(max(dist**2 - dy**2, 0.0))
        x1, y1 = x0 + math.cos(direction) * dx, y0 + dy
        yaw0 = heading + rng.normal(0, np.radians(2.0))
        max_yaw = np.radians(max_yaw_deg)
        yaw1 = yaw0 + float(np.clip(rng.normal(0, max_yaw / 3), -max_yaw, max_yaw))
        P0 = vehicle_pose(scene, x0, y0, yaw0, rng, sensor_height)
        P1 = vehicle_pose(scene, x1, y1, yaw1, rng, sensor_height)
        d_true = float(np.linalg.norm(P1[:3, 3] - P0[:3, 3]))
        if not (min_distance <= d_true <= max_distance):
            continue
        # the ego vehicle (corners and centre of a 4.5 x 1.8 m body) must not stand in anything
        body = np.array([[sx * 2.25, sy * 0.9, -1.0] for sx in (-1, 0, 1) for sy in (-1, 0, 1)])
        if any(np.any(scene.inside(apply_transform(P, body), 0.1, ("ground",))) for P in (P0, P1)):
            continue
        src = lid.scan(scene, P0, rng).points.astype(np.float32)
        tgt = lid.scan(scene, P1, rng).points.astype(np.float32)
        T = compose(invert_transform(P1), P0)
        ov = overlap_ratio(src, tgt, T, "outdoor")
        if min_overlap <= ov <= max_overlap:
            return SyntheticPair(
                src, tgt, T, ov, "outdoor", int(seed),
                info={"scene_key": scene_key, "distance": d_true, "attempts": attempt + 1,
                      "n_primitives": len(scene.primitives),
                      "P_world_source": P0.tolist(), "P_world_target": P1.tolist()},
            )
    raise RuntimeError(f"no outdoor pair within overlap [{min_overlap}, {max_overlap}] for seed {seed}")
