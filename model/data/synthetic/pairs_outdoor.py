"""Outdoor pairs: two LiDAR scans of one scene from two poses, each in its own sensor frame.

A car drives along the road (the ego vehicle shadows the ground, the mount may be tilted a
few degrees); a hand-held or backpack sensor is carried by a pedestrian (no vehicle,
each scan tilted and turned on its own). Ground truth: ``T_target_source =
inv(P_world_target) @ P_world_source``, exact in float64.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from model.data.synthetic.lidars import SpinningLidar
from model.data.synthetic.primitives import apply_transform
from model.data.synthetic.scene_types import scene_type as get_scene_type
from model.data.synthetic.scenes_outdoor import OutdoorScene
from model.data.synthetic.seeds import rng_stream
from model.data.synthetic.synthetic_pair import SyntheticPair, overlap_ratio
from model.data.synthetic.trajectories import KITTI_CAR, Mount, ground_point, handheld_pose, tilt_rotation, vehicle_pose
from model.geometry.transforms import compose, invert_transform, make_transform

_POSE_TRIES = 6  # pose draws per scene before a new scene is built (hand-held)


def _yaw_difference(rng: np.random.Generator, min_yaw: float, max_yaw: float, normal: bool) -> float:
    """Heading change (rad): normal with sigma max/3 clipped to +-max (a car that follows the
    road) or a magnitude uniform in [min, max] with a random sign."""
    if normal and min_yaw == 0.0:
        return float(np.clip(rng.normal(0, max_yaw / 3), -max_yaw, max_yaw))
    return float(rng.uniform(min_yaw, max_yaw) * rng.choice([-1.0, 1.0]))


def _car_poses(
    scene: OutdoorScene,
    rng: np.random.Generator,
    mrng: np.random.Generator,
    m: Mount,
    min_distance: float,
    max_distance: float,
    min_yaw: float,
    max_yaw: float,
):
    """(P0, P1, sensor-from-vehicle rotation, yaw difference) of a car on the road, or None."""
    lane = scene.lane_half_width  # clear of cars parked at the curb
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
    dyaw = _yaw_difference(rng, min_yaw, max_yaw, normal=True)
    height = mrng.uniform(*m.height)
    V0 = vehicle_pose(scene, x0, y0, yaw0, rng, height)
    V1 = vehicle_pose(scene, x1, y1, yaw0 + dyaw, rng, height)
    # the ego vehicle (corners and centre of a 4.5 x 1.8 m body) must not stand in anything
    body = np.array([[sx * 2.25, sy * 0.9, -1.0] for sx in (-1, 0, 1) for sy in (-1, 0, 1)])
    if any(np.any(scene.inside(apply_transform(V, body), 0.1, ("ground",))) for V in (V0, V1)):
        return None
    if m.max_tilt_deg == 0.0:
        return V0, V1, None, dyaw
    M = make_transform(tilt_rotation(mrng, m.max_tilt_deg), np.zeros(3))  # vehicle-from-sensor
    return V0 @ M, V1 @ M, M[:3, :3].T, dyaw


def _handheld_poses(
    scene: OutdoorScene,
    rng: np.random.Generator,
    m: Mount,
    min_distance: float,
    max_distance: float,
    min_yaw: float,
    max_yaw: float,
    look_along_path: bool,
):
    """(P0, P1, None, yaw difference) of a pedestrian's sensor, or None where a pose is blocked."""
    walk = scene.walk_half_width
    x0, y0 = rng.uniform(-5, 5), rng.uniform(-walk, walk)
    dist = rng.uniform(min_distance, max_distance)
    if scene.open_ground:
        ang = rng.uniform(0, 2 * np.pi)
    else:  # along the street, either way, with some wandering
        ang = (0.0 if rng.random() < 0.5 else np.pi) + rng.normal(0, 0.3)
    x1, y1 = x0 + dist * math.cos(ang), y0 + dist * math.sin(ang)
    if abs(y1) > walk:
        return None
    yaw0 = ang + rng.normal(0, np.radians(15.0)) if look_along_path else rng.uniform(0, 2 * np.pi)
    dyaw = _yaw_difference(rng, min_yaw, max_yaw, normal=False)
    h0, h1 = rng.uniform(*m.height, 2)
    P0 = handheld_pose(scene, x0, y0, yaw0, rng, h0, m.max_tilt_deg)
    P1 = handheld_pose(scene, x1, y1, yaw0 + dyaw, rng, h1, m.max_tilt_deg)
    for (x, y), h in (((x0, y0), h0), ((x1, y1), h1)):  # the operator stands in free space
        g = ground_point(scene, x, y)
        body = g + np.array([[0, 0, h], [0, 0, 0.5 * h], [0, 0, 0.3]])
        if np.any(scene.inside(body, 0.3, ("ground",))):
            return None
    return P0, P1, None, dyaw


def make_outdoor_pair(
    seed: int,
    *,
    min_distance: float = 0.5,
    max_distance: float = 15.0,
    min_yaw_deg: float = 0.0,
    max_yaw_deg: float | None = None,
    lidar: Any | None = None,
    mount: Mount | None = None,
    sensor_height: float | None = None,
    max_tilt_deg: float | None = None,
    look_along_path: bool = False,
    scene_type: str = "street",
    min_overlap: float = 0.0,
    max_overlap: float = 1.0,
    max_attempts: int = 8,
) -> SyntheticPair:
    """Two LiDAR scans of a random outdoor scene from poses ``min_distance``-``max_distance``
    apart. Source = first pose, target = second.

    Args:
        lidar: a ``SpinningLidar`` (default HDL-64E) or any sensor with the same
            ``scan(scene, pose, rng, ego_rotation)``.
        mount: ``KITTI_CAR`` by default (1.73 m, level). A car drives along the road
            (either direction), lateral moves up to 1 m, headings differing by up to
            ``max_yaw_deg`` (normal, sigma = max/3, clipped; a magnitude uniform in
            [min_yaw_deg, max_yaw_deg] when min_yaw_deg > 0). A hand-held mount walks
            (along the street, or anywhere on open ground), turns by a magnitude uniform in
            [min_yaw_deg, max_yaw_deg], and tilts each scan; its sensor has no ego vehicle.
        sensor_height, max_tilt_deg: override the mount's height (fixed) and tilt.
        look_along_path: hand-held: the first scan looks where the operator walks (+-15
            deg) instead of anywhere (forward-looking sensors).
        max_yaw_deg: default the mount's.
        scene_type: an outdoor name in ``SCENES``.
        min_overlap, max_overlap: scans are redrawn until the overlap lies in range.

    Raises:
        ValueError: bad ranges or scene type. RuntimeError: no pair within
        ``max_attempts`` scenes.
    """
    m = mount or KITTI_CAR
    if sensor_height is not None:
        m = dataclasses.replace(m, height=(float(sensor_height),) * 2)
    if max_tilt_deg is not None:
        m = dataclasses.replace(m, max_tilt_deg=float(max_tilt_deg))
    max_yaw_deg = m.max_yaw_deg if max_yaw_deg is None else max_yaw_deg
    if not 0.0 <= min_distance <= max_distance:
        raise ValueError("need 0 <= min_distance <= max_distance")
    if not 0.0 <= min_yaw_deg <= max_yaw_deg <= 180.0:
        raise ValueError("need 0 <= min_yaw_deg <= max_yaw_deg <= 180")
    st = get_scene_type(scene_type, "outdoor")
    lid = lidar or SpinningLidar()
    if not m.vehicle and getattr(lid, "ego", ()):
        lid = dataclasses.replace(lid, ego=())
    min_yaw, max_yaw = np.radians(min_yaw_deg), np.radians(max_yaw_deg)
    for attempt in range(max_attempts):
        scene_key = [int(seed), 3, attempt]
        rng = rng_stream(*scene_key)  # builds the scene first, then draws the poses and the scans
        scene = st.build(rng)
        mrng = rng_stream(seed, 4, attempt)  # the car mount's height and tilt
        for _ in range(1 if m.vehicle else _POSE_TRIES):
            if m.vehicle:
                poses = _car_poses(scene, rng, mrng, m, min_distance, max_distance, min_yaw, max_yaw)
            else:
                poses = _handheld_poses(scene, rng, m, min_distance, max_distance, min_yaw, max_yaw, look_along_path)
            if poses is None:
                continue
            P0, P1, ego_R, dyaw = poses
            d_true = float(np.linalg.norm(P1[:3, 3] - P0[:3, 3]))
            if not (min_distance <= d_true <= max_distance):
                continue
            src = lid.scan(scene, P0, rng, ego_rotation=ego_R).points.astype(np.float32)
            tgt = lid.scan(scene, P1, rng, ego_rotation=ego_R).points.astype(np.float32)
            T = compose(invert_transform(P1), P0)
            ov = overlap_ratio(src, tgt, T, "outdoor")
            if min_overlap <= ov <= max_overlap:
                tilt = [float(np.degrees(np.arccos(np.clip(P[2, 2], -1, 1)))) for P in (P0, P1)]
                return SyntheticPair(
                    src,
                    tgt,
                    T,
                    ov,
                    "outdoor",
                    int(seed),
                    info={
                        "scene_key": scene_key,
                        "scene": st.name,
                        "mount": m.name,
                        "distance": d_true,
                        "yaw_deg": float(np.degrees(dyaw)),
                        "tilt_deg": tilt,
                        "height": [
                            float(P0[2, 3] - ground_point(scene, *P0[:2, 3])[2]),
                            float(P1[2, 3] - ground_point(scene, *P1[:2, 3])[2]),
                        ],
                        "attempts": attempt + 1,
                        "n_primitives": len(scene.primitives),
                        "P_world_source": P0.tolist(),
                        "P_world_target": P1.tolist(),
                    },
                )
    raise RuntimeError(f"no outdoor pair within overlap [{min_overlap}, {max_overlap}] for seed {seed}")
