"""Analytic scene primitives (box, elliptic cylinder, ellipsoid, infinite plane) and the
small rigid-motion helpers the scene builders and sensors share (numpy only).

A primitive carries its sensor attributes (dropout, LiDAR reflectivity, porosity of
foliage), so that one scene serves every simulated sensor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from model.geometry.transforms import yaw_rotation

KINDS = ("box", "cylinder", "ellipsoid", "plane")


def apply_transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """T (4, 4) applied to points (n, 3), float64. Same maths as
    ``transforms.transform_points``, but through einsum: a BLAS matmul of an (n, 3)
    array starts OpenBLAS threads, which stall on a machine whose cores are busy."""
    T = np.asarray(T, np.float64)
    return np.einsum("ij,nj->ni", T[:3, :3], np.asarray(points, np.float64)) + T[:3, 3]


def rotate_frames(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """R (F, 3, 3) applied to vectors v (F, n, 3), frame by frame (column arithmetic:
    einsum's generic loop is slower here and BLAS threads stall on a busy machine)."""
    return np.stack(
        [v[..., 0] * R[:, None, i, 0] + v[..., 1] * R[:, None, i, 1] + v[..., 2] * R[:, None, i, 2] for i in range(3)],
        axis=-1,
    )


@dataclass(frozen=True)
class Primitive:
    """One analytic surface.

    kind: ``box`` (size = half extents), ``cylinder`` (size = (radius_x, radius_y,
    half height), axis = local z, capped), ``ellipsoid`` (size = semi-axes), ``plane``
    (infinite; ``center`` is a point on it, its normal is ``rotation[:, 2]``, size unused).
    ``rotation`` maps local to world axes; ``center`` is in the world.
    A ray starting inside a box, cylinder or ellipsoid hits its inside (the room box).
    Sensor attributes: ``dropout`` = share of hits that return nothing (glass, black
    screens, dark paint), ``reflectivity`` (LiDAR link budget), ``porosity`` (ellipsoids
    and boxes: share of rays passing through, e.g. foliage) with ``penetration`` (mean
    depth, m, at which a non-passing ray returns inside the volume).
    """

    kind: str
    center: np.ndarray
    rotation: np.ndarray
    size: np.ndarray
    dropout: float = 0.0
    reflectivity: float = 0.5
    porosity: float = 0.0
    penetration: float = 0.0
    label: str = ""

    def moved(self, R: np.ndarray, t: np.ndarray) -> "Primitive":
        """This primitive after the rigid motion x -> R x + t."""
        return Primitive(
            self.kind,
            R @ self.center + t,
            R @ self.rotation,
            self.size,
            self.dropout,
            self.reflectivity,
            self.porosity,
            self.penetration,
            self.label,
        )

    def bounding_radius(self) -> float:
        if self.kind == "plane":
            return math.inf
        if self.kind == "cylinder":
            return float(math.hypot(max(self.size[0], self.size[1]), self.size[2]))
        if self.kind == "ellipsoid":
            return float(np.max(self.size))
        return float(np.linalg.norm(self.size))


def _prim(kind: str, center: Any, size: Any, R: np.ndarray | None = None, **attrs: Any) -> Primitive:
    return Primitive(
        kind,
        np.asarray(center, np.float64),
        np.eye(3) if R is None else np.asarray(R, np.float64),
        np.asarray(size, np.float64),
        **attrs,
    )


def box(center: Any, dims: Any, yaw: float = 0.0, R: np.ndarray | None = None, **attrs: Any) -> Primitive:
    """A box of full dimensions ``dims`` (x, y, z) rotated by ``yaw`` (or ``R``)."""
    return _prim("box", center, np.asarray(dims, np.float64) / 2.0, yaw_rotation(yaw) if R is None else R, **attrs)


def cylinder(center: Any, radius: float, height: float, R: np.ndarray | None = None, **attrs: Any) -> Primitive:
    """A capped circular cylinder, axis along ``R``'s z (vertical by default)."""
    return _prim("cylinder", center, (radius, radius, height / 2.0), R, **attrs)


def ellipsoid(center: Any, semi_axes: Any, yaw: float = 0.0, **attrs: Any) -> Primitive:
    return _prim("ellipsoid", center, semi_axes, yaw_rotation(yaw), **attrs)


def plane(point: Any, normal: Any, **attrs: Any) -> Primitive:
    n = np.asarray(normal, np.float64)
    n = n / np.linalg.norm(n)
    # any orthonormal frame whose z is the normal
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(a, n)
    x /= np.linalg.norm(x)
    return _prim("plane", point, (0.0, 0.0, 0.0), np.stack([x, np.cross(n, x), n], axis=1), **attrs)


def place(prims: list[Primitive], yaw: float, pos: Any) -> list[Primitive]:
    R = yaw_rotation(yaw)
    t = np.asarray(pos, np.float64)
    return [p.moved(R, t) for p in prims]


def rot_xyz(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    return yaw_rotation(yaw) @ Ry @ Rx
