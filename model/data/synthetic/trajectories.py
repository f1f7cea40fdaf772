"""Sensor mounts and poses: a hand-held RGB-D trajectory indoors; a car, a hand-held /
backpack LiDAR or a tripod, each with its height and tilt."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from model.data.synthetic.primitives import rot_xyz
from model.data.synthetic.scenes_indoor import IndoorScene
from model.data.synthetic.scenes_outdoor import OutdoorScene
from model.geometry.transforms import make_transform, yaw_rotation


@dataclass(frozen=True)
class Mount:
    """How a scanning sensor is carried.

    ``height``: sensor above the ground, drawn uniformly (m). ``max_tilt_deg``: with a
    vehicle, the tilt of the rigid mount, drawn once per pair (both scans share it);
    without, each scan's own tilt from the vertical, uniform in [0, max] about a random
    horizontal axis. ``vehicle``: an ego vehicle under the sensor (its roof shadow), driving
    along the road; otherwise the operator walks and points the sensor anywhere.
    ``max_yaw_deg``: the default largest heading difference between the two scans.
    """

    name: str
    height: tuple[float, float]
    max_tilt_deg: float
    vehicle: bool
    max_yaw_deg: float


#: The mounts presets refer to by name.
MOUNTS: dict[str, Mount] = {
    "car": Mount("car", (1.5, 2.0), 3.0, True, 20.0),
    "handheld": Mount("handheld", (1.0, 1.9), 20.0, False, 180.0),
    "tripod": Mount("tripod", (1.2, 1.8), 0.05, False, 180.0),
}

#: The pre-preset default of ``make_outdoor_pair``: KITTI's car (sensor 1.73 m up, level).
KITTI_CAR = Mount("car", (1.73, 1.73), 0.0, True, 20.0)


def tilt_rotation(rng: np.random.Generator, max_tilt_deg: float) -> np.ndarray:
    """A rotation by an angle uniform in [0, max_tilt_deg] about a random horizontal axis."""
    a = math.radians(rng.uniform(0.0, max_tilt_deg))
    phi = rng.uniform(0.0, 2 * np.pi)
    k = np.array([math.cos(phi), math.sin(phi), 0.0])
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


def camera_rotation(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """World-from-camera rotations (OpenCV axes) looking along yaw/pitch (world z up)."""
    f = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], -1)
    r = np.stack([np.sin(yaw), -np.cos(yaw), np.zeros_like(yaw)], -1)
    dn = np.cross(f, r)
    c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
    r, dn = c * r + s * dn, -s * r + c * dn  # roll about the optical axis
    return np.stack([r, dn, f], axis=-1)


def wave(rng: np.random.Generator, t: np.ndarray, f_lo: float, f_hi: float) -> np.ndarray:
    """sin(2 pi f t + phase), f uniform in [f_lo, f_hi] Hz, random phase."""
    return np.sin(2 * np.pi * rng.uniform(f_lo, f_hi) * t + rng.uniform(0, 2 * np.pi))


def hand_held_trajectory(rng: np.random.Generator, scene: IndoorScene, n: int, fps: float) -> np.ndarray:
    """Smooth world-from-camera poses (n, 4, 4): a slow wander through the room's free
    region (sums of low-frequency sines squashed by tanh), turning at 6-26 deg/s, looking
    slightly down, small roll."""
    t = np.arange(n) / fps
    half = scene.free_half
    pos = np.zeros((n, 3))
    for axis in range(2):
        raw = np.zeros(n)
        for _ in range(2):
            raw += rng.uniform(0.3, 1.0) * half[axis] * wave(rng, t, 0.015, 0.06)
        raw += rng.uniform(-0.6, 0.6) * half[axis]
        pos[:, axis] = half[axis] * np.tanh(raw / half[axis])
    pos[:, 2] = rng.uniform(1.2, 1.7) + 0.1 * wave(rng, t, 0.05, 0.2)
    rate = rng.uniform(0.1, 0.45) * rng.choice([-1.0, 1.0])
    yaw = rng.uniform(0, 2 * np.pi) + rate * t + rng.uniform(0.1, 0.7) * wave(rng, t, 0.03, 0.12)
    pitch = -rng.uniform(0.12, 0.55) + 0.12 * wave(rng, t, 0.05, 0.2)
    roll = rng.normal(0, 0.05) + 0.04 * wave(rng, t, 0.05, 0.2)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = camera_rotation(yaw, pitch, roll)
    poses[:, :3, 3] = pos
    return poses


def vehicle_pose(
    scene: OutdoorScene, x: float, y: float, yaw: float, rng: np.random.Generator, height: float
) -> np.ndarray:
    """World-from-sensor: on the sloped ground at (x, y), heading ``yaw`` in the street,
    ``height`` above the ground, small suspension pitch/roll."""
    Rg = scene.ground_rotation
    n = Rg[:, 2]
    # a point on the plane above (x, y) of the flat street frame
    p_ground = np.array([x, y, -(n[0] * x + n[1] * y) / n[2]])
    R = Rg @ rot_xyz(rng.normal(0, 0.004), rng.normal(0, 0.004), yaw)
    return make_transform(R, p_ground + height * n)


def ground_point(scene: OutdoorScene, x: float, y: float) -> np.ndarray:
    """The point of the scene's ground plane above (x, y)."""
    n = scene.ground_rotation[:, 2]
    return np.array([x, y, -(n[0] * x + n[1] * y) / n[2]])


def handheld_pose(
    scene: OutdoorScene, x: float, y: float, yaw: float, rng: np.random.Generator, height: float, max_tilt_deg: float
) -> np.ndarray:
    """World-from-sensor for a hand-held or backpack sensor: ``height`` above the ground at
    (x, y) along the vertical (the operator stands upright), heading ``yaw``, tilted from
    the vertical by up to ``max_tilt_deg`` in a random direction."""
    R = tilt_rotation(rng, max_tilt_deg) @ yaw_rotation(yaw)
    return make_transform(R, ground_point(scene, x, y) + np.array([0.0, 0.0, height]))
