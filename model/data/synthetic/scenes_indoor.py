"""Indoor scenes: procedurally furnished rooms, floor at z = 0 (numpy only).

"room" (3DMatch-like, 3-8 m): walls, floor and ceiling as one enclosing box; pillars,
doors, windows, pictures and a TV on the walls; shelves with books, cabinets, counters
with wall cupboards, sofas, tables and desks with legs, chairs, lamps, bins, plants;
clutter on tables, shelves and the floor.
"""

from __future__ import annotations

import math

import numpy as np

from model.data.synthetic.furniture import Support, clutter, furniture
from model.data.synthetic.primitives import Primitive, box, place
from model.data.synthetic.raycast import Scene
from model.geometry.transforms import yaw_rotation


class IndoorScene(Scene):
    """A furnished rectangular room, floor at z = 0, centred at the origin.

    Attributes: ``room`` (length x, width y, height), ``free_half`` (the half extents of
    the central region kept clear for the camera path).
    """

    room: np.ndarray
    free_half: np.ndarray

    @classmethod
    def random(cls, rng: np.random.Generator) -> "IndoorScene":
        Lx, Ly = sorted([rng.uniform(3.2, 8.0), rng.uniform(3.0, 6.5)], reverse=True)
        H = rng.uniform(2.4, 3.1)
        hx, hy = Lx / 2, Ly / 2
        prims: list[Primitive] = [box((0, 0, H / 2), (Lx, Ly, H), label="room")]
        supports: list[Support] = []
        occupied: list[tuple[float, float, float, float]] = []  # footprint AABBs

        def free(x0: float, y0: float, x1: float, y1: float) -> bool:
            return all(x1 < a0 or x0 > a1 or y1 < b0 or y0 > b1 for a0, b0, a1, b1 in occupied)

        # walls: (inward normal, tangent, half length, offset)
        walls = [
            (np.array([-1.0, 0]), np.array([0.0, 1]), hy, hx),
            (np.array([1.0, 0]), np.array([0.0, -1]), hy, hx),
            (np.array([0.0, -1]), np.array([-1.0, 0]), hx, hy),
            (np.array([0.0, 1]), np.array([1.0, 0]), hx, hy),
        ]

        def wall_slot(width: float, depth: float, tries: int = 12):
            """(yaw, centre xy) of a footprint w x d with its back (+y local) on a wall."""
            for _ in range(tries):
                n_in, tan, half_len, off = walls[rng.integers(4)]
                if width > 2 * half_len - 0.2:
                    continue
                s = rng.uniform(-half_len + width / 2 + 0.05, half_len - width / 2 - 0.05)
                c = -n_in * off + tan * s + n_in * (depth / 2 + 0.01)
                yaw = math.atan2(n_in[0], -n_in[1])
                ext = np.abs(yaw_rotation(yaw)[:2, :2]) @ np.array([width / 2, depth / 2])
                box2 = (c[0] - ext[0], c[1] - ext[1], c[0] + ext[0], c[1] + ext[1])
                if free(*box2):
                    occupied.append(box2)
                    return yaw, c
            return None

        # wall furniture
        n_wall = rng.integers(5, 13)
        for _ in range(n_wall):
            kind = rng.choice(["shelf", "shelf", "cabinet", "cabinet", "counter", "sofa", "desk", "desk", "wardrobe"])
            piece, sup, (w, d) = furniture(rng, kind)
            slot = wall_slot(w, d)
            if slot is None:
                continue
            yaw, c = slot
            prims += place(piece, yaw, (c[0], c[1], 0.0))
            R = yaw_rotation(yaw)
            for s in sup:
                supports.append(Support(R @ s.center + (c[0], c[1], 0), s.yaw + yaw, s.half, s.max_height))
            if kind in ("counter", "desk") and rng.random() < 0.6:  # cupboards / board above
                cw = min(w, rng.uniform(0.6, 2.5))
                cup = box((0, d / 2 - 0.18, rng.uniform(1.75, 1.95)), (cw, 0.35, rng.uniform(0.5, 0.75)))
                prims += place([cup], yaw, (c[0], c[1], 0.0))

        # pillars / wall protrusions break the room's symmetry
        for _ in range(rng.integers(0, 3)):
            w = rng.uniform(0.25, 0.6)
            slot = wall_slot(w, rng.uniform(0.2, 0.5))
            if slot is not None:
                yaw, c = slot
                prims.append(box((c[0], c[1], H / 2), (w, w, H), yaw))

        # free-standing: tables with chairs, lamps, bins, plants, boxes
        for _ in range(rng.integers(2, 8)):
            kind = rng.choice(
                ["table", "table", "table", "lamp", "bin", "plant", "boxes", "chair", "chair", "armchair"]
            )
            piece, sup, (w, d) = furniture(rng, kind)
            for _ in range(10):
                c = np.array([rng.uniform(-hx + 0.4, hx - 0.4), rng.uniform(-hy + 0.4, hy - 0.4)])
                yaw = rng.choice([0.0, np.pi / 2]) + rng.normal(0, 0.15)
                ext = np.abs(yaw_rotation(yaw)[:2, :2]) @ np.array([w / 2 + 0.3, d / 2 + 0.3])
                box2 = (c[0] - ext[0], c[1] - ext[1], c[0] + ext[0], c[1] + ext[1])
                if box2[0] > -hx and box2[2] < hx and box2[1] > -hy and box2[3] < hy and free(*box2):
                    occupied.append(box2)
                    prims += place(piece, yaw, (c[0], c[1], 0.0))
                    R = yaw_rotation(yaw)
                    for s in sup:
                        supports.append(Support(R @ s.center + (c[0], c[1], 0), s.yaw + yaw, s.half, s.max_height))
                    break

        # wall decorations: door, windows (glass: no depth), pictures, boards, a TV
        for item in ["door"] + ["window"] * int(rng.integers(0, 3)) + ["picture"] * int(rng.integers(1, 5)):
            n_in, tan, half_len, off = walls[rng.integers(4)]
            yaw = math.atan2(n_in[0], -n_in[1])
            if item == "door":
                w, h, z0, depth, attrs = rng.uniform(0.8, 1.0), rng.uniform(2.0, 2.1), 0.0, 0.05, {}
            elif item == "window":
                w, h = rng.uniform(0.8, 2.0), rng.uniform(0.9, 1.5)
                z0, depth, attrs = rng.uniform(0.8, 1.0), 0.06, {"dropout": 0.97}
            else:
                w, h = rng.uniform(0.3, 1.4), rng.uniform(0.3, 1.0)
                z0, depth = rng.uniform(0.9, 1.6), rng.uniform(0.02, 0.06)
                attrs = {"dropout": 0.7} if rng.random() < 0.2 else {}  # a TV / screen
            if w > 2 * half_len - 0.4 or z0 + h > H - 0.1:
                continue
            s = rng.uniform(-half_len + w / 2 + 0.1, half_len - w / 2 - 0.1)
            c = -n_in * off + tan * s + n_in * (depth / 2 - 0.01)
            prims.append(box((c[0], c[1], z0 + h / 2), (w, depth, h), yaw, **attrs))

        # clutter on tables, shelves, counters and the floor
        for s in supports:
            k = rng.poisson(1.5 + 4.0 * s.half[0] * s.half[1] / 0.25)
            prims += clutter(rng, s, int(min(k, 8)))
        floor = Support(np.zeros(3), 0.0, (hx - 0.3, hy - 0.3), 0.5)
        for o in clutter(rng, floor, int(rng.integers(2, 10))):
            xy = np.array([o.center[0], o.center[1]])
            if free(xy[0] - 0.2, xy[1] - 0.2, xy[0] + 0.2, xy[1] + 0.2):
                prims.append(o)

        scene = cls(prims)
        scene.room = np.array([Lx, Ly, H])
        scene.free_half = np.array([max(hx - 0.9, 0.3), max(hy - 0.9, 0.3)])
        return scene
