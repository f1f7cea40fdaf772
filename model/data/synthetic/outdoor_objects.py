"""Outdoor objects for the suburb and park scenes, placed on a sloped ground plane: trees,
bushes, lamp posts, fences, houses with gable roofs, benches, rocks, sheds."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from model.data.synthetic.primitives import Primitive, box, cylinder, ellipsoid, plane, rot_xyz
from model.geometry.transforms import yaw_rotation

_ACROSS_Y = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # local z -> world y


@dataclass(frozen=True)
class Ground:
    """A ground plane through the origin whose normal is ``rotation[:, 2]``."""

    rotation: np.ndarray

    @classmethod
    def random(cls, rng: np.random.Generator, max_slope: float, max_cross: float) -> "Ground":
        """Slope up to ``max_slope`` along x and ``max_cross`` along y (rise over run)."""
        return cls(rot_xyz(rng.uniform(-max_cross, max_cross), rng.uniform(-max_slope, max_slope), 0.0))

    def z(self, x: float, y: float) -> float:
        n = self.rotation[:, 2]
        return float(-(n[0] * x + n[1] * y) / n[2])

    def primitive(self) -> Primitive:
        return plane((0, 0, 0), self.rotation[:, 2], reflectivity=0.3, label="ground")

    def follow(self, p: Primitive) -> Primitive:
        """A primitive built on flat ground, tilted with the slope (paths, kerbs, cars)."""
        return p.moved(self.rotation, np.zeros(3))


def tree(
    rng: np.random.Generator, g: Ground, x: float, y: float, scale: float = 1.0, conifer: bool = False
) -> list[Primitive]:
    """A trunk with a porous crown of 1-3 ellipsoids (deciduous) or a tall narrow one."""
    z0 = g.z(x, y)
    ht = rng.uniform(1.5, 4.0) * scale
    rt = rng.uniform(0.08, 0.35) * scale
    out = [cylinder((x, y, z0 + ht / 2 - 0.3), rt, ht + 1.6, reflectivity=0.4)]
    if conifer:
        cr = rng.uniform(1.0, 2.5) * scale
        hc = cr * rng.uniform(2.0, 3.5)
        out.append(
            ellipsoid((x, y, z0 + ht + hc * 0.6), (cr, cr, hc), 0.0, porosity=0.25, penetration=0.4, reflectivity=0.5)
        )
        return out
    cr = rng.uniform(1.5, 4.5) * scale
    for _ in range(int(rng.integers(1, 4))):
        c = (x + rng.normal(0, cr * 0.3), y + rng.normal(0, cr * 0.3), z0 + ht + cr * rng.uniform(0.7, 1.1))
        out.append(
            ellipsoid(
                c,
                cr * rng.uniform(0.7, 1.1, 3),
                rng.uniform(0, np.pi),
                porosity=0.35,
                penetration=0.5,
                reflectivity=0.6,
            )
        )
    return out


def bush(rng: np.random.Generator, g: Ground, x: float, y: float, r: float | None = None) -> Primitive:
    r = rng.uniform(0.4, 1.6) if r is None else r
    return ellipsoid(
        (x, y, g.z(x, y) + r * 0.6),
        (r, r * rng.uniform(0.7, 1.3), r * rng.uniform(0.6, 0.9)),
        rng.uniform(0, np.pi),
        porosity=0.25,
        penetration=0.3,
    )


def lamp_post(rng: np.random.Generator, g: Ground, x: float, y: float, arm_dir: float = 0.0) -> list[Primitive]:
    """A pole 3-8 m tall, with an arm and lamp toward ``arm_dir`` (+-1 along y, 0 = none)."""
    h = rng.uniform(3.0, 8.0)
    z0 = g.z(x, y)
    out = [cylinder((x, y, z0 + h / 2 - 0.5), rng.uniform(0.05, 0.12), h + 1.0, reflectivity=0.4)]
    if arm_dir:
        arm = rng.uniform(0.8, 2.0)
        out.append(cylinder((x, y + arm_dir * arm / 2, z0 + h), 0.04, arm, R=_ACROSS_Y))
        out.append(box((x, y + arm_dir * arm, z0 + h - 0.1), (0.5, 0.3, 0.15)))
    else:
        out.append(ellipsoid((x, y, z0 + h + 0.15), (0.2, 0.2, 0.25)))
    return out


def fence(rng: np.random.Generator, g: Ground, x0: float, y0: float, x1: float, y1: float) -> list[Primitive]:
    """A fence from (x0, y0) to (x1, y1): solid boards, a picket fence (porous) or a
    post-and-rail fence (posts every 2-3 m and two rails)."""
    L = math.hypot(x1 - x0, y1 - y0)
    if L < 0.5:
        return []
    yaw = math.atan2(y1 - y0, x1 - x0)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    z0 = g.z(cx, cy)
    kind = rng.choice(["boards", "picket", "rails"])
    h = rng.uniform(0.8, 1.9)
    if kind == "boards":
        return [
            box(
                (cx, cy, z0 + h / 2 - 0.2),
                (L, rng.uniform(0.03, 0.08), h + 0.4),
                yaw,
                reflectivity=rng.uniform(0.2, 0.6),
            )
        ]
    if kind == "picket":
        return [box((cx, cy, z0 + h / 2 - 0.2), (L, 0.05, h + 0.4), yaw, porosity=0.4, penetration=0.02)]
    out: list[Primitive] = []
    d = np.array([math.cos(yaw), math.sin(yaw)])
    n_posts = max(int(L / rng.uniform(2.0, 3.0)), 1) + 1
    for s in np.linspace(-L / 2, L / 2, n_posts):
        px, py = cx + s * d[0], cy + s * d[1]
        out.append(box((px, py, g.z(px, py) + h / 2 - 0.2), (0.1, 0.1, h + 0.4), yaw))
    for zr in (0.4 * h, 0.9 * h):
        out.append(box((cx, cy, z0 + zr), (L, 0.04, 0.1), yaw))
    return out


def house(
    rng: np.random.Generator, g: Ground, fx: float, fy: float, yaw: float
) -> tuple[list[Primitive], float, float]:
    """A detached house whose front wall (local -y) is centred at (fx, fy): walls (1-2
    storeys) with a gable or flat roof, sometimes a garage and a porch. Returns
    (primitives, width along the street, depth)."""
    w, d = rng.uniform(8, 16), rng.uniform(7, 12)
    h = rng.uniform(2.8, 3.2) * rng.integers(1, 3)
    R = yaw_rotation(yaw)
    x, y = np.array([fx, fy]) + R[:2, :2] @ np.array([0.0, d / 2])
    z0 = g.z(x, y)
    out = [box((x, y, z0 + h / 2 - 0.5), (w, d, h + 1.0), yaw, reflectivity=rng.uniform(0.2, 0.7))]
    top = z0 + h
    if rng.random() < 0.8:  # gable roof: two slabs meeting above the ridge (along the width)
        pitch = math.radians(rng.uniform(20, 45))
        over = rng.uniform(0.2, 0.6)
        half = d / 2 + over
        slab = half / math.cos(pitch)
        rise = half * math.tan(pitch)
        for s in (-1, 1):
            Rs = R @ rot_xyz(-s * pitch, 0.0, 0.0)
            c = np.array([x, y, top + rise / 2]) + R @ np.array([0.0, s * half / 2, 0.0])
            out.append(box(c, (w + 2 * over, slab, 0.2), R=Rs, reflectivity=rng.uniform(0.1, 0.5)))
        # the gable ends: a box up to half the rise (a coarse triangle)
        out.append(box((x, y, top + rise / 4), (w, d / 2, rise / 2), yaw))
    else:  # flat roof with a parapet
        out.append(box((x, y, top + 0.3), (w + 0.3, d + 0.3, 0.6), yaw))
    if rng.random() < 0.5:  # garage beside
        gw = rng.uniform(3.5, 6.5)
        c = np.array([x, y, 0.0]) + R @ np.array([(w + gw) / 2 + 0.05, -rng.uniform(0, 2), 0.0])
        out.append(box((c[0], c[1], g.z(c[0], c[1]) + 1.3 - 0.5), (gw, rng.uniform(5.5, 7), 3.6), yaw))
        w += gw
    if rng.random() < 0.5:  # porch roof on posts at the front (-y local)
        pw = rng.uniform(2, 5)
        c = np.array([x, y, 0.0]) + R @ np.array([rng.uniform(-w / 4, w / 4), -d / 2 - 1.0, 0.0])
        out.append(box((c[0], c[1], z0 + 2.6), (pw, 2.0, 0.15), yaw))
        for sx in (-1, 1):
            p = c + R @ np.array([sx * (pw / 2 - 0.1), -0.9, 0.0])
            out.append(box((p[0], p[1], z0 + 1.3), (0.12, 0.12, 2.6), yaw))
    return out, w, d


def bench(rng: np.random.Generator, g: Ground, x: float, y: float, yaw: float) -> list[Primitive]:
    L = rng.uniform(1.4, 2.2)
    z0 = g.z(x, y)
    R = yaw_rotation(yaw)
    out = [box((x, y, z0 + 0.45), (L, 0.45, 0.06), yaw)]
    back = np.array([x, y, 0.0]) + R @ np.array([0.0, 0.22, 0.0])
    out.append(box((back[0], back[1], z0 + 0.75), (L, 0.05, 0.4), yaw))
    for sx in (-1, 1):
        p = np.array([x, y, 0.0]) + R @ np.array([sx * (L / 2 - 0.15), 0.0, 0.0])
        out.append(box((p[0], p[1], z0 + 0.22), (0.06, 0.45, 0.45), yaw))
    return out


def rock(rng: np.random.Generator, g: Ground, x: float, y: float) -> Primitive:
    r = rng.uniform(0.3, 1.5)
    return ellipsoid(
        (x, y, g.z(x, y) + r * rng.uniform(0.0, 0.4)),
        r * rng.uniform(0.6, 1.4, 3),
        rng.uniform(0, np.pi),
        reflectivity=rng.uniform(0.2, 0.6),
    )


def shed(rng: np.random.Generator, g: Ground, x: float, y: float, yaw: float) -> list[Primitive]:
    """A kiosk, shed or toilet block: a box with a flat overhanging roof."""
    w, d, h = rng.uniform(2, 6), rng.uniform(2, 4), rng.uniform(2.2, 3.2)
    z0 = g.z(x, y)
    return [
        box((x, y, z0 + h / 2 - 0.3), (w, d, h + 0.6), yaw, reflectivity=rng.uniform(0.2, 0.7)),
        box((x, y, z0 + h + 0.1), (w + 0.6, d + 0.6, 0.2), yaw),
    ]


def pavilion(rng: np.random.Generator, g: Ground, x: float, y: float) -> list[Primitive]:
    """Pillars under a roof slab (a bandstand, a shelter)."""
    s = rng.uniform(3, 7)
    h = rng.uniform(2.5, 3.5)
    z0 = g.z(x, y)
    yaw = rng.uniform(0, np.pi)
    R = yaw_rotation(yaw)
    out = [box((x, y, z0 + h + 0.15), (s + 0.8, s + 0.8, 0.3), yaw)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            p = np.array([x, y, 0.0]) + R @ np.array([sx * s / 2, sy * s / 2, 0.0])
            out.append(cylinder((p[0], p[1], z0 + h / 2), rng.uniform(0.1, 0.2), h))
    return out
