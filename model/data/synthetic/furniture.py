"""Indoor furniture pieces and clutter, built in a local frame and placed by the scene
builders (``scenes_indoor``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.data.synthetic.primitives import Primitive, box, cylinder, ellipsoid, place
from model.geometry.transforms import yaw_rotation


@dataclass
class Support:
    """A horizontal surface that clutter can stand on (world frame)."""

    center: np.ndarray  # (x, y, z_top)
    yaw: float
    half: tuple[float, float]
    max_height: float = 0.35


def clutter(rng: np.random.Generator, s: Support, n: int) -> list[Primitive]:
    """Small objects (books, boxes, cups, bottles, balls, tins) on a support surface."""
    out: list[Primitive] = []
    R = yaw_rotation(s.yaw)
    for _ in range(n):
        kind = rng.choice(["box", "box", "cylinder", "cylinder", "ellipsoid", "lying"])
        lx = rng.uniform(-1, 1) * s.half[0]
        ly = rng.uniform(-1, 1) * s.half[1]
        base = s.center + R @ np.array([lx, ly, 0.0])
        hmax = s.max_height
        if kind == "box":
            dims = np.array([rng.uniform(0.06, 0.35), rng.uniform(0.06, 0.3), rng.uniform(0.02, min(0.3, hmax))])
            dims[:2] = np.minimum(dims[:2], 2 * np.array(s.half) + 0.02)
            out.append(
                box(
                    base + [0, 0, dims[2] / 2],
                    dims,
                    s.yaw + rng.uniform(-0.6, 0.6),
                    dropout=rng.choice([0.0, 0.0, 0.3]),
                )
            )
        elif kind == "cylinder":
            r = rng.uniform(0.025, 0.09)
            h = rng.uniform(0.06, min(0.32, hmax))
            out.append(cylinder(base + [0, 0, h / 2], r, h, dropout=rng.choice([0.0, 0.0, 0.5])))
        elif kind == "ellipsoid":
            r = rng.uniform(0.03, min(0.13, hmax / 2))
            out.append(ellipsoid(base + [0, 0, r], (r, r, r)))
        else:  # a bottle or tube lying on its side
            r = rng.uniform(0.02, 0.05)
            h = rng.uniform(0.1, 0.3)
            Rl = yaw_rotation(rng.uniform(0, np.pi)) @ np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
            out.append(cylinder(base + [0, 0, r], r, h, R=Rl))
    return out


def furniture(rng: np.random.Generator, kind: str) -> tuple[list[Primitive], list[Support], tuple[float, float]]:
    """Primitives of one piece in its local frame (footprint centred at the origin on the
    floor, width along x, back toward +y), its support surfaces and its footprint (w, d)."""
    P: list[Primitive] = []
    S: list[Support] = []
    if kind in ("table", "desk"):
        w, d = rng.uniform(0.8, 1.8), rng.uniform(0.6, 0.95)
        h, th = rng.uniform(0.7, 0.78), rng.uniform(0.025, 0.05)
        P.append(box((0, 0, h - th / 2), (w, d, th)))
        inset = rng.uniform(0.03, 0.08)
        round_legs = rng.random() < 0.5
        leg = rng.uniform(0.02, 0.035)
        for sx in (-1, 1):
            for sy in (-1, 1):
                at = (sx * (w / 2 - inset), sy * (d / 2 - inset), (h - th) / 2)
                P.append(cylinder(at, leg, h - th) if round_legs else box(at, (2 * leg, 2 * leg, h - th)))
        S.append(Support(np.array([0, 0, h]), 0.0, (w / 2 - 0.05, d / 2 - 0.05)))
        if kind == "desk":
            if rng.random() < 0.7:  # drawer unit
                P.append(box((w / 2 - 0.22, 0, (h - th) / 2), (0.4, d - 0.1, h - th)))
            sw = rng.uniform(0.45, 0.7)
            P.append(
                box(
                    (rng.uniform(-0.2, 0.2), d / 2 - 0.15, h + 0.12 + 0.18),
                    (sw, 0.03, rng.uniform(0.28, 0.4)),
                    dropout=0.5,
                )
            )  # monitor
            P.append(box((0, d / 2 - 0.15, h + 0.06), (0.06, 0.06, 0.12)))  # stand
            P.append(box((0, -d / 2 + 0.15, h + 0.012), (0.45, 0.15, 0.024)))  # keyboard
        else:
            for _ in range(rng.integers(0, 5)):  # chairs around a table
                side = rng.integers(4)
                seat = rng.uniform(0.4, 0.5)
                cp, _, _ = furniture(rng, "chair")
                if side < 2:
                    pos = (rng.uniform(-w / 2 + 0.25, w / 2 - 0.25), (-1) ** side * (d / 2 + seat * 0.35), 0)
                    yaw = 0.0 if side == 1 else np.pi
                else:
                    pos = ((-1) ** side * (w / 2 + seat * 0.35), rng.uniform(-0.1, 0.1), 0)
                    yaw = -np.pi / 2 if side == 2 else np.pi / 2
                P += place(cp, yaw + rng.normal(0, 0.2), pos)
        return P, S, (w, d)
    if kind == "chair":
        s, hs = rng.uniform(0.4, 0.5), rng.uniform(0.42, 0.48)
        P.append(box((0, 0, hs), (s, s, rng.uniform(0.04, 0.08))))
        P.append(box((0, s / 2 - 0.02, hs + 0.25), (s, 0.04, rng.uniform(0.35, 0.5))))
        if rng.random() < 0.5:  # four legs
            for sx in (-1, 1):
                for sy in (-1, 1):
                    P.append(cylinder((sx * (s / 2 - 0.03), sy * (s / 2 - 0.03), hs / 2), 0.015, hs))
        else:  # office chair: column and star base
            P.append(cylinder((0, 0, hs / 2), 0.03, hs))
            P.append(box((0, 0, 0.05), (0.6, 0.06, 0.05), rng.uniform(0, np.pi)))
            P.append(box((0, 0, 0.05), (0.06, 0.6, 0.05), rng.uniform(0, np.pi)))
        return P, S, (s, s)
    if kind == "shelf":
        w, d, h = rng.uniform(0.6, 1.6), rng.uniform(0.25, 0.45), rng.uniform(1.0, 2.2)
        t = 0.02
        P.append(box((0, d / 2 - 0.005, h / 2), (w, 0.01, h)))  # back panel
        for sx in (-1, 1):
            P.append(box((sx * (w / 2 - t / 2), 0, h / 2), (t, d, h)))
        n = int(rng.integers(2, 6))
        levels = np.linspace(0.05, h - t / 2, n + 1)
        for z in levels:
            P.append(box((0, 0, z), (w - 2 * t, d, t)))
        gap = levels[1] - levels[0]
        for z in levels[:-1]:
            x = -w / 2 + t
            while x < w / 2 - t - 0.05:  # rows of books of random width and height
                bw = rng.uniform(0.05, 0.4)
                bw = min(bw, w / 2 - t - x)
                if rng.random() < 0.75:
                    bh = rng.uniform(0.4, 0.9) * (gap - t)
                    bd = rng.uniform(0.6, 0.95) * d
                    P.append(box((x + bw / 2, d / 2 - 0.01 - bd / 2, z + t / 2 + bh / 2), (bw, bd, bh)))
                x += bw + rng.uniform(0.0, 0.1)
        S.append(Support(np.array([0, 0, h]), 0.0, (w / 2 - 0.05, d / 2 - 0.05), 0.4))
        return P, S, (w, d)
    if kind in ("cabinet", "wardrobe"):
        w = rng.uniform(0.6, 1.8)
        d = rng.uniform(0.4, 0.6)
        h = rng.uniform(0.5, 1.2) if kind == "cabinet" else rng.uniform(1.7, 2.2)
        P.append(box((0, 0.01, h / 2), (w, d - 0.02, h)))
        P.append(box((0, -d / 2 + 0.01, h / 2 + 0.03), (w - 0.01, 0.02, h - 0.08)))  # doors
        if kind == "cabinet":
            S.append(Support(np.array([0, 0, h]), 0.0, (w / 2 - 0.05, d / 2 - 0.05)))
        return P, S, (w, d)
    if kind == "counter":
        w, d, h = rng.uniform(1.2, 3.5), 0.6, rng.uniform(0.86, 0.92)
        P.append(box((0, 0.04, (h - 0.04) / 2 + 0.0), (w, d - 0.08, h - 0.04)))  # cabinets (toe recess)
        P.append(box((0, 0, h - 0.02), (w + 0.02, d + 0.02, 0.04)))  # worktop
        if rng.random() < 0.6:  # an appliance
            aw = rng.uniform(0.4, 0.6)
            P.append(box((rng.uniform(-w / 2 + aw, w / 2 - aw), 0.05, h + 0.15), (aw, 0.4, 0.3), dropout=0.2))
        S.append(Support(np.array([0, 0, h]), 0.0, (w / 2 - 0.05, d / 2 - 0.1)))
        return P, S, (w, d)
    if kind in ("sofa", "armchair"):
        w = rng.uniform(1.5, 2.4) if kind == "sofa" else rng.uniform(0.7, 1.0)
        d = rng.uniform(0.8, 1.0)
        hs, hb, arm = rng.uniform(0.38, 0.46), rng.uniform(0.75, 0.95), rng.uniform(0.12, 0.25)
        P.append(box((0, 0, hs / 2), (w, d, hs)))
        P.append(box((0, d / 2 - 0.1, hb / 2), (w, 0.2, hb)))
        for sx in (-1, 1):
            P.append(box((sx * (w / 2 - arm / 2), 0, 0.3), (arm, d, 0.6)))
        for i in range(int(rng.integers(0, 3))):  # cushions
            P.append(box((rng.uniform(-w / 3, w / 3), d / 2 - 0.3, hs + 0.18), (0.4, 0.15, 0.35), rng.normal(0, 0.3)))
        return P, S, (w, d)
    if kind == "lamp":
        hp = rng.uniform(1.3, 1.8)
        P.append(cylinder((0, 0, 0.015), rng.uniform(0.12, 0.18), 0.03))
        P.append(cylinder((0, 0, hp / 2), 0.015, hp))
        P.append(cylinder((0, 0, hp + 0.12), rng.uniform(0.15, 0.25), 0.28))
        return P, S, (0.5, 0.5)
    if kind == "bin":
        r, h = rng.uniform(0.12, 0.25), rng.uniform(0.3, 0.7)
        P.append(cylinder((0, 0, h / 2), r, h))
        return P, S, (2 * r, 2 * r)
    if kind == "plant":
        r, h = rng.uniform(0.12, 0.22), rng.uniform(0.25, 0.5)
        P.append(cylinder((0, 0, h / 2), r, h))
        cr = rng.uniform(0.25, 0.5)
        P.append(ellipsoid((0, 0, h + cr * 0.9), (cr, cr, cr * rng.uniform(0.8, 1.5)), porosity=0.3, penetration=0.08))
        return P, S, (2 * cr, 2 * cr)
    if kind == "boxes":  # a stack of cardboard boxes
        z = 0.0
        w0 = rng.uniform(0.3, 0.7)
        for _ in range(int(rng.integers(1, 4))):
            b = np.array([w0, rng.uniform(0.3, 0.6), rng.uniform(0.2, 0.45)])
            P.append(box((rng.normal(0, 0.03), rng.normal(0, 0.03), z + b[2] / 2), b, rng.normal(0, 0.2)))
            z += b[2]
            w0 *= rng.uniform(0.7, 1.0)
        S.append(Support(np.array([0, 0, z]), 0.0, (0.1, 0.1), 0.3))
        return P, S, (0.7, 0.7)
    raise ValueError(kind)
