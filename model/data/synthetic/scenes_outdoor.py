"""Outdoor scenes on a sloped ground plane, world z up (numpy only).

"street" (KITTI-like urban canyon): a ground plane with a random slope, raised sidewalks
with driveway gaps, building blocks on both sides with gaps, balconies and awnings, a
second row of buildings behind, hedges and walls, poles with lamp arms and signs, trees
as trunk + porous crowns, bushes, parked cars as body + cabin + wheel axles.

"suburb": a narrower road between lots of detached houses (gable or flat roofs, garages,
porches) set back 4-12 m, fences and hedges between lots, many trees and bushes in the
yards, cars in driveways and at the kerb, street trees and lamps.

"park": open, sloped ground (up to 8 %) with mounds, a path, clusters of trees
(deciduous and conifers), scattered bushes and rocks, benches and lamps along the path,
sparse structures (pavilions, sheds, a fence), sometimes buildings at the edge.

Every scene runs along the world x axis with its road or path centred at y = 0.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from model.data.synthetic.outdoor_objects import (
    Ground,
    bench,
    bush,
    fence,
    house,
    lamp_post,
    pavilion,
    rock,
    shed,
    tree,
)
from model.data.synthetic.primitives import Primitive, box, cylinder, ellipsoid, place, plane, rot_xyz
from model.data.synthetic.raycast import Scene


class OutdoorScene(Scene):
    """A street along the world x axis, road centre at y = 0, ground plane through the
    origin with a random slope. Buildings and poles stand vertical; the sidewalks and the
    parked cars follow the ground.

    Attributes: ``ground_rotation`` (maps flat-street axes to the sloped ground),
    ``road_half_width``, ``lane_half_width`` (a car drives within |y| below it, clear of
    the parked cars), ``walk_half_width`` (a pedestrian walks within |y| below it), ``open_ground`` (whether
    a pedestrian walks in any direction, or along the road).
    """

    ground_rotation: np.ndarray
    road_half_width: float
    lane_half_width: float
    walk_half_width: float
    open_ground: bool = False

    @classmethod
    def random(cls, rng: np.random.Generator) -> "OutdoorScene":
        # sloped ground: up to ~6 % along the road, ~2 % across
        Rg = rot_xyz(rng.normal(0, 0.01), rng.uniform(-0.06, 0.06), 0.0)
        n_g = Rg[:, 2]

        def ground_z(x: float, y: float) -> float:
            return float(-(n_g[0] * x + n_g[1] * y) / n_g[2])

        def on_ground(p: Primitive) -> Primitive:  # ground-following (sidewalks, cars)
            return p.moved(Rg, np.zeros(3))

        road = rng.uniform(3.5, 7.5)
        walk = rng.uniform(1.5, 4.0)
        extent = 130.0
        prims: list[Primitive] = [plane((0, 0, 0), n_g, reflectivity=0.3, label="ground")]
        for side in (-1, 1):
            # sidewalk segments (curb 10-16 cm) with driveway / crossing gaps
            x = -extent
            curb = rng.uniform(0.1, 0.16)
            while x < extent:
                seg = rng.uniform(10, 60)
                prims.append(
                    on_ground(
                        box((x + seg / 2, side * (road + walk / 2), curb / 2), (seg, walk, curb), reflectivity=0.3)
                    )
                )
                x += seg + (rng.uniform(3, 8) if rng.random() < 0.5 else 0.0)
            # building blocks with gaps, facades set back from the sidewalk
            x = -extent
            while x < extent:
                w = rng.uniform(6, 35)
                if rng.random() < 0.25:  # a gap: alley, cross street, open lot
                    x += rng.uniform(4, 20)
                    continue
                setback = rng.uniform(0.0, 8.0)
                depth, height = rng.uniform(8, 20), rng.uniform(4, 25)
                yf = side * (road + walk + setback)
                cx, cy = x + w / 2, yf + side * depth / 2
                z0 = ground_z(cx, cy)
                yaw = rng.normal(0, 0.03)
                prims.append(
                    box(
                        (cx, cy, z0 + height / 2 - 1.0),
                        (w, depth, height + 2.0),
                        yaw,
                        reflectivity=rng.uniform(0.2, 0.7),
                    )
                )
                if rng.random() < 0.4:  # balconies / awning / bay
                    for _ in range(int(rng.integers(1, 4))):
                        bw = rng.uniform(1.5, min(6.0, w - 0.5))
                        zb = z0 + rng.uniform(2.5, max(2.6, height - 1.0))
                        prims.append(
                            box(
                                (cx + rng.uniform(-w / 2 + bw / 2, w / 2 - bw / 2), yf - side * 0.6, zb),
                                (bw, 1.2, rng.uniform(0.15, 1.0)),
                                yaw,
                            )
                        )
                if setback > 2.0 and rng.random() < 0.75:  # hedge, fence or wall in the front yard
                    hh = rng.uniform(0.6, 2.0)
                    hedge = rng.random() < 0.5
                    at = (cx, yf - side * rng.uniform(0.5, setback - 0.5), ground_z(cx, yf) + hh / 2 - 0.2)
                    prims.append(
                        box(
                            at,
                            (w * rng.uniform(0.6, 1.0), rng.uniform(0.2, 1.0), hh + 0.4),
                            yaw,
                            porosity=0.2 if hedge else 0.0,
                            penetration=0.15 if hedge else 0.0,
                        )
                    )
                for _ in range(int(rng.integers(0, 4)) if setback > 3.0 else 0):  # yard shrubs
                    r = rng.uniform(0.5, 1.8)
                    bx, by = x + rng.uniform(0, w), yf - side * rng.uniform(r, max(setback - 0.5, r + 0.1))
                    prims.append(
                        ellipsoid(
                            (bx, by, ground_z(bx, by) + r * 0.7),
                            (r, r * rng.uniform(0.7, 1.3), r),
                            rng.uniform(0, np.pi),
                            porosity=0.3,
                            penetration=0.3,
                        )
                    )
                x += w
            # a second row behind, seen through the gaps
            x = -extent
            while x < extent:
                w = rng.uniform(10, 40)
                cy = side * (road + walk + rng.uniform(25, 45))
                h = rng.uniform(6, 35)
                prims.append(
                    box(
                        (x + w / 2, cy, ground_z(x, cy) + h / 2 - 1),
                        (w, rng.uniform(10, 25), h + 2),
                        rng.normal(0, 0.05),
                    )
                )
                x += w + rng.uniform(0, 15)
            # poles: street lights (with arm), signs, posts
            x = -extent + rng.uniform(0, 10)
            while x < extent:
                yp = side * (road + rng.uniform(0.3, 0.8))
                hp = rng.uniform(2.5, 9.0)
                r = rng.uniform(0.05, 0.15)
                z0 = ground_z(x, yp)
                prims.append(cylinder((x, yp, z0 + hp / 2 - 0.5), r, hp + 1.0, reflectivity=0.4))
                if hp > 5 and rng.random() < 0.7:  # lamp arm over the road
                    arm = rng.uniform(1.0, 3.0)
                    prims.append(
                        cylinder(
                            (x, yp - side * arm / 2, z0 + hp),
                            0.05,
                            arm,
                            R=np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),
                        )
                    )
                    prims.append(box((x, yp - side * arm, z0 + hp - 0.1), (0.6, 0.3, 0.15)))
                elif rng.random() < 0.5:  # a sign
                    prims.append(
                        box(
                            (x, yp, z0 + hp - 0.4),
                            (rng.uniform(0.05, 0.7), 0.05, rng.uniform(0.4, 0.9)),
                            rng.uniform(-1.7, 1.7),
                            reflectivity=0.9,
                        )
                    )
                x += rng.uniform(8, 35)
            # trees: trunk + porous crown of 1-3 ellipsoids; some bushes
            x = -extent + rng.uniform(0, 10)
            while x < extent:
                yt = side * (road + walk * rng.uniform(0.4, 0.9) + (rng.uniform(0, 6) if rng.random() < 0.4 else 0))
                z0 = ground_z(x, yt)
                if rng.random() < 0.25:  # bush
                    r = rng.uniform(0.5, 1.5)
                    prims.append(
                        ellipsoid(
                            (x, yt, z0 + r * 0.6),
                            (r, r * rng.uniform(0.7, 1.3), r * 0.8),
                            rng.uniform(0, np.pi),
                            porosity=0.25,
                            penetration=0.3,
                        )
                    )
                else:
                    ht = rng.uniform(1.8, 4.0)
                    rt = rng.uniform(0.1, 0.35)
                    prims.append(cylinder((x, yt, z0 + ht / 2 - 0.3), rt, ht + 0.6 + 1.0, reflectivity=0.4))
                    cr = rng.uniform(1.5, 4.5)
                    for _ in range(int(rng.integers(1, 4))):
                        c = (
                            x + rng.normal(0, cr * 0.3),
                            yt + rng.normal(0, cr * 0.3),
                            z0 + ht + cr * rng.uniform(0.7, 1.1),
                        )
                        ax = cr * rng.uniform(0.7, 1.1, 3)
                        prims.append(
                            ellipsoid(c, ax, rng.uniform(0, np.pi), porosity=0.35, penetration=0.5, reflectivity=0.6)
                        )
                x += rng.uniform(4, 20)
            # parked cars along the curb (not in front of the sensor's lane)
            x = -70 + rng.uniform(0, 6)
            while x < 70:
                if rng.random() < 0.65:
                    L, W = rng.uniform(3.8, 4.9), rng.uniform(1.65, 1.9)
                    yc = side * (road - W / 2 - rng.uniform(0.1, 0.5))
                    prims += [
                        on_ground(p)
                        for p in car(
                            rng, L, W, (x + L / 2, yc), rng.normal(0, 0.04) + (0.0 if rng.random() < 0.8 else np.pi)
                        )
                    ]
                    x += L + rng.uniform(0.5, 3.0)
                else:
                    x += rng.uniform(3.0, 15.0)

        scene = cls(prims)
        scene.ground_rotation = Rg
        scene.road_half_width = road
        scene.lane_half_width = max(road - 2.4 - 1.0, 0.0)
        scene.walk_half_width = road + walk - 0.3
        return scene


def car(rng: np.random.Generator, L: float, W: float, xy: Any, yaw: float) -> list[Primitive]:
    """A parked car on flat ground: body, glazed cabin, two wheel axles."""
    hb0, hb1 = rng.uniform(0.25, 0.35), rng.uniform(0.85, 1.05)
    hc = rng.uniform(1.35, 1.6)
    paint = {"reflectivity": rng.uniform(0.1, 0.9), "dropout": rng.choice([0.0, 0.0, 0.2])}
    local = [
        box((0, 0, (hb0 + hb1) / 2), (L, W, hb1 - hb0), **paint),
        box(
            (rng.uniform(-0.3, 0.1) * L, 0, (hb1 + hc) / 2),
            (L * rng.uniform(0.45, 0.6), W - 0.1, hc - hb1),
            dropout=0.5,
            reflectivity=0.2,
        ),  # windows: glass returns little
    ]
    rw = rng.uniform(0.3, 0.36)
    axle = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # local z -> y: axis across the car
    for sx in (-1, 1):
        local.append(cylinder((sx * (L / 2 - 0.8), 0, rw), rw, W - 0.05, R=axle, reflectivity=0.1))
    return place(local, yaw, (xy[0], xy[1], 0.0))


class SuburbScene(OutdoorScene):
    """Detached houses along a road (x axis); attributes as ``OutdoorScene``."""

    @classmethod
    def random(cls, rng: np.random.Generator) -> "SuburbScene":
        g = Ground.random(rng, 0.05, 0.02)
        road = rng.uniform(3.0, 4.5)
        extent = 110.0
        prims: list[Primitive] = [g.primitive()]
        walks = []
        for side in (-1, 1):
            walk = rng.uniform(1.2, 2.0) if rng.random() < 0.5 else 0.0
            walks.append(walk)
            if walk:
                prims.append(
                    g.follow(box((0, side * (road + walk / 2), 0.06), (2 * extent, walk, 0.12), reflectivity=0.3))
                )
            edge = road + walk
            x = -extent
            while x < extent:
                lot = rng.uniform(14, 30)
                setback = rng.uniform(4, 12)
                yaw = (0.0 if side > 0 else np.pi) + rng.normal(0, 0.05)
                fx = x + lot / 2 + rng.uniform(-2, 2)
                parts, w, d = house(rng, g, fx, side * (edge + setback), yaw)
                prims += parts
                back = edge + setback + d
                if lot > w + 3.5 and rng.random() < 0.6:  # a car in the driveway
                    cx = x + lot / 2 + (w / 2 + 1.5) * rng.choice([-1.0, 1.0])
                    cy = side * (edge + rng.uniform(1.5, max(setback - 2.5, 1.6)))
                    prims += [
                        g.follow(p)
                        for p in car(
                            rng, rng.uniform(3.8, 4.9), rng.uniform(1.65, 1.9), (cx, cy), np.pi / 2 + rng.normal(0, 0.1)
                        )
                    ]
                if rng.random() < 0.6:  # a fence or hedge between lots, toward the back yard
                    y0, y1 = side * (edge + rng.uniform(0.5, setback)), side * (back + rng.uniform(3, 10))
                    if rng.random() < 0.7:
                        prims += fence(rng, g, x, y0, x, y1)
                    else:
                        hh = rng.uniform(0.8, 2.2)
                        prims.append(
                            box(
                                (x, (y0 + y1) / 2, g.z(x, (y0 + y1) / 2) + hh / 2 - 0.2),
                                (rng.uniform(0.4, 1.0), abs(y1 - y0), hh + 0.4),
                                porosity=0.2,
                                penetration=0.15,
                            )
                        )
                if rng.random() < 0.4:  # along the road
                    yf = side * (edge + rng.uniform(0.3, 1.0))
                    prims += fence(rng, g, x + 1.0, yf, x + lot - 1.0, yf)
                for _ in range(int(rng.integers(1, 6))):  # yard trees, front and back
                    tx = x + rng.uniform(0, lot)
                    ty = side * (
                        edge
                        + (
                            rng.uniform(1.5, setback - 1.0)
                            if rng.random() < 0.5 and setback > 3
                            else back + rng.uniform(2, 12)
                        )
                    )
                    prims += tree(rng, g, tx, ty, rng.uniform(0.6, 1.3), conifer=rng.random() < 0.25)
                for _ in range(int(rng.integers(0, 5))):
                    prims.append(bush(rng, g, x + rng.uniform(0, lot), side * (edge + rng.uniform(0.8, setback))))
                x += lot
            # street trees and lamps at the kerb, cars parked on the road edge
            x = -extent + rng.uniform(0, 10)
            while x < extent:
                if rng.random() < 0.5:
                    prims += tree(rng, g, x, side * (road + 0.6 + walk * 0.5), rng.uniform(0.7, 1.2))
                x += rng.uniform(8, 25)
            x = -extent + rng.uniform(0, 20)
            while x < extent:
                prims += lamp_post(rng, g, x, side * (road + 0.4), -side if rng.random() < 0.5 else 0.0)
                x += rng.uniform(25, 45)
            x = -60 + rng.uniform(0, 8)
            while x < 60:
                if rng.random() < 0.3:
                    L, W = rng.uniform(3.8, 4.9), rng.uniform(1.65, 1.9)
                    prims += [
                        g.follow(p)
                        for p in car(rng, L, W, (x + L / 2, side * (road - W / 2 - 0.2)), rng.normal(0, 0.04))
                    ]
                    x += L + rng.uniform(1.0, 6.0)
                else:
                    x += rng.uniform(5.0, 20.0)
        scene = cls(prims)
        scene.ground_rotation = g.rotation
        scene.road_half_width = road
        scene.lane_half_width = max(road - 2.4 - 1.0, 0.0)
        scene.walk_half_width = road + min(walks) + 2.0
        return scene


class ParkScene(OutdoorScene):
    """Open sloped ground with mounds, vegetation and sparse structures around a path (x
    axis); attributes as ``OutdoorScene``, ``open_ground`` true."""

    open_ground = True

    @classmethod
    def random(cls, rng: np.random.Generator) -> "ParkScene":
        g = Ground.random(rng, 0.08, 0.05)
        path = rng.uniform(1.2, 2.5)
        extent = 100.0
        prims: list[Primitive] = [
            g.primitive(),
            g.follow(box((0, 0, 0.02), (2 * extent, 2 * path, 0.04), reflectivity=0.25)),
        ]
        half_y = 70.0

        def spot(min_abs_y: float = 0.0) -> tuple[float, float]:
            while True:
                x, y = rng.uniform(-extent, extent), rng.uniform(-half_y, half_y)
                if abs(y) >= min_abs_y:
                    return x, y

        for _ in range(int(rng.integers(2, 7))):  # mounds: caps of flat ellipsoids
            x, y = spot(path + 12.0)
            a, b, c = rng.uniform(6, 20), rng.uniform(5, 15), rng.uniform(1.0, 3.5)
            prims.append(
                ellipsoid(
                    (x, y, g.z(x, y) - c * rng.uniform(0.3, 0.7)), (a, b, c), rng.uniform(0, np.pi), reflectivity=0.35
                )
            )
        for _ in range(int(rng.integers(4, 11))):  # clusters of trees
            cx, cy = spot(path + 4.0)
            r = rng.uniform(3, 12)
            conifers = rng.random() < 0.3
            for _ in range(int(rng.integers(3, 12))):
                tx, ty = cx + rng.normal(0, r / 2), cy + rng.normal(0, r / 2)
                if abs(ty) > path + 2.0:
                    prims += tree(rng, g, tx, ty, rng.uniform(0.6, 1.4), conifer=conifers)
        if rng.random() < 0.5:  # an alley of trees along the path
            x = -extent + rng.uniform(0, 10)
            while x < extent:
                for side in (-1, 1):
                    prims += tree(rng, g, x, side * (path + rng.uniform(1.5, 3.0)), rng.uniform(0.8, 1.2))
                x += rng.uniform(8, 16)
        for _ in range(int(rng.integers(10, 35))):
            x, y = spot(path + 1.5)
            prims.append(bush(rng, g, x, y))
        for _ in range(int(rng.integers(3, 13))):
            x, y = spot(path + 1.0)
            prims.append(rock(rng, g, x, y))
        x = -extent + rng.uniform(0, 15)
        while x < extent:  # benches and lamps along the path
            side = rng.choice([-1.0, 1.0])
            if rng.random() < 0.5:
                prims += bench(rng, g, x, side * (path + 0.6), 0.0 if side > 0 else np.pi)
            else:
                prims += lamp_post(rng, g, x, side * (path + 0.5))
            x += rng.uniform(12, 35)
        for _ in range(int(rng.integers(0, 3))):
            x, y = spot(path + 6.0)
            prims += pavilion(rng, g, x, y)
        for _ in range(int(rng.integers(0, 4))):
            x, y = spot(path + 4.0)
            prims += shed(rng, g, x, y, rng.uniform(0, np.pi))
        if rng.random() < 0.5:  # a fence or low wall along one side
            yf = rng.choice([-1.0, 1.0]) * rng.uniform(path + 3, 25)
            prims += fence(rng, g, -extent, yf, extent, yf)
        if rng.random() < 0.5:  # the city's edge
            side = rng.choice([-1.0, 1.0])
            x = -extent
            while x < extent:
                w, h = rng.uniform(10, 40), rng.uniform(6, 30)
                cy = side * rng.uniform(half_y + 5, half_y + 30)
                prims.append(
                    box((x + w / 2, cy, g.z(x, cy) + h / 2 - 1), (w, rng.uniform(10, 25), h + 2), rng.normal(0, 0.05))
                )
                x += w + rng.uniform(0, 20)
        scene = cls(prims)
        scene.ground_rotation = g.rotation
        scene.road_half_width = path
        scene.lane_half_width = max(path - 1.0, 0.0)
        scene.walk_half_width = 40.0
        return scene
