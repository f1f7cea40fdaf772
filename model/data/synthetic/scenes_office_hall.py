"""Indoor scene types beyond the furnished room (numpy only); floor at z = 0, centred at
the origin, with the ``IndoorScene`` attributes (``room``, ``free_half``).

"office" (8-15 m x 6-11 m, for hand-held RGB-D): an open-plan office along a central
aisle (x axis): clusters of facing desks with partitions between them, office chairs,
monitors, pedestals, cabinets and shelves on the walls, windows, whiteboards, ceiling
light panels, sometimes pillars. The camera path keeps to the aisle (``free_half``).

"hall" (10-30 m across, 4-10 m high, for terrestrial laser scanners): a warehouse (rows of
pallet racks with loads, pallets and crates on the floor, pillars, roof trusses, roller
doors), a lobby (pillars, reception desk, seating groups, plants, a stair block, a
mezzanine with a railing) or a large open-plan office (desk clusters, glazed meeting
rooms, cabinets). Furniture counts grow with the floor area, capped for speed
(``MAX_GROUPS``, ``MAX_DESK_CLUSTERS``).
"""

from __future__ import annotations

import numpy as np

from model.data.synthetic.furniture import Support, clutter, furniture
from model.data.synthetic.primitives import Primitive, box, cylinder, place
from model.data.synthetic.scenes_indoor import IndoorScene
from model.geometry.transforms import yaw_rotation

#: Most furniture groups (rack rows, seating groups, pallets, ...) in one hall.
MAX_GROUPS = 24
#: Most desk clusters (two facing rows of up to 4 desks) in one open-plan hall.
MAX_DESK_CLUSTERS = 8


class _Floor:
    """Footprints taken so far (axis-aligned boxes), for placing pieces without overlap."""

    def __init__(self, hx: float, hy: float) -> None:
        self.hx, self.hy = hx, hy
        self.taken: list[tuple[float, float, float, float]] = []

    def free(self, x0: float, y0: float, x1: float, y1: float) -> bool:
        inside = x0 > -self.hx and x1 < self.hx and y0 > -self.hy and y1 < self.hy
        return inside and all(x1 < a0 or x0 > a1 or y1 < b0 or y0 > b1 for a0, b0, a1, b1 in self.taken)

    def take(self, cx: float, cy: float, yaw: float, w: float, d: float, margin: float = 0.0) -> bool:
        """Take the footprint w x d at (cx, cy) rotated by yaw, if free (with margin)."""
        ext = np.abs(yaw_rotation(yaw)[:2, :2]) @ np.array([w / 2 + margin, d / 2 + margin])
        b = (cx - ext[0], cy - ext[1], cx + ext[0], cy + ext[1])
        if self.free(*b):
            self.taken.append(b)
            return True
        return False


def _shell(Lx: float, Ly: float, H: float) -> list[Primitive]:
    return [box((0, 0, H / 2), (Lx, Ly, H), label="room")]


def _desk(rng: np.random.Generator, w: float, d: float) -> tuple[list[Primitive], list[Support]]:
    """An office desk in its local frame (user side toward -y): top, panel legs, monitor(s),
    pedestal, an office chair."""
    h = rng.uniform(0.72, 0.76)
    P = [box((0, 0, h - 0.015), (w, d, 0.03))]
    for sx in (-1, 1):
        P.append(box((sx * (w / 2 - 0.03), 0, (h - 0.03) / 2), (0.04, d - 0.1, h - 0.03)))
    for _ in range(int(rng.integers(1, 3))):
        P.append(
            box((rng.uniform(-w / 4, w / 4), d / 2 - 0.2, h + 0.3), (rng.uniform(0.45, 0.65), 0.03, 0.32), dropout=0.5)
        )
    if rng.random() < 0.7:
        P.append(box((w / 2 - 0.25, 0.0, 0.3), (0.4, 0.55, 0.6)))
    chair, _, _ = furniture(rng, "chair")
    P += place(chair, np.pi + rng.normal(0, 0.4), (rng.uniform(-0.2, 0.2), -d / 2 - rng.uniform(0.2, 0.5), 0.0))
    return P, [Support(np.array([0.0, -0.05, h]), 0.0, (w / 2 - 0.1, d / 2 - 0.25))]


def _desk_cluster(rng: np.random.Generator, n: int, w: float, d: float) -> tuple[list[Primitive], list[Support], float]:
    """Two rows of ``n`` facing desks along local y, a partition between them (along y).
    Returns (primitives, supports, length along y). Footprint x: 2 d + 1.4 (chairs)."""
    P: list[Primitive] = []
    S: list[Support] = []
    L = n * w
    ph = rng.uniform(1.05, 1.6)
    P.append(box((0, 0, ph / 2), (0.05, L, ph), reflectivity=rng.uniform(0.2, 0.6)))
    for side in (-1, 1):
        for i in range(n):
            y = -L / 2 + (i + 0.5) * w
            piece, sup = _desk(rng, w - 0.02, d)
            yaw = -side * np.pi / 2  # the desk's back (+y local) against the partition
            at = (side * (d / 2 + 0.03), y, 0.0)
            P += place(piece, yaw, at)
            R = yaw_rotation(yaw)
            S += [Support(R @ s.center + at, s.yaw + yaw, s.half, 0.3) for s in sup]
    return P, S, L


def _ceiling_panels(rng: np.random.Generator, Lx: float, Ly: float, H: float, pitch: float) -> list[Primitive]:
    out = []
    w, length = (0.6, 0.6) if rng.random() < 0.5 else (0.3, 1.2)
    for x in np.arange(-Lx / 2 + pitch / 2, Lx / 2, pitch):
        for y in np.arange(-Ly / 2 + pitch / 2, Ly / 2, pitch):
            out.append(box((x, y, H - 0.03), (w, length, 0.06), reflectivity=0.8))
    return out


def _wall_items(
    rng: np.random.Generator, Lx: float, Ly: float, H: float, n_windows: int, n_boards: int, n_doors: int
) -> list[Primitive]:
    """Windows (glass: no return), whiteboards and doors on the four walls."""
    out = []
    walls = [
        ((Lx / 2, 0.0), np.pi / 2, Ly),
        ((-Lx / 2, 0.0), -np.pi / 2, Ly),
        ((0.0, Ly / 2), np.pi, Lx),
        ((0.0, -Ly / 2), 0.0, Lx),
    ]
    items = ["window"] * n_windows + ["board"] * n_boards + ["door"] * n_doors
    for item in items:
        (cx, cy), yaw, length = walls[rng.integers(4)]
        if item == "window":
            w, h, z0, attrs = rng.uniform(1.2, 3.0), rng.uniform(1.0, min(2.0, H - 1.2)), 0.9, {"dropout": 0.97}
        elif item == "board":
            w, h, z0, attrs = rng.uniform(1.0, 2.4), rng.uniform(0.8, 1.2), 0.9, {"reflectivity": 0.9}
        else:
            w, h, z0, attrs = rng.uniform(0.9, 2.0), rng.uniform(2.0, 2.4), 0.0, {}
        if w > length - 0.6:
            continue
        s = rng.uniform(-length / 2 + w / 2 + 0.2, length / 2 - w / 2 - 0.2)
        R = yaw_rotation(yaw)
        c = np.array([cx, cy, 0.0]) + R @ np.array([s, 0.0, 0.0])
        out.append(box((c[0], c[1], z0 + h / 2), (w, 0.08, h), yaw, **attrs))
    return out


def _wall_furniture(
    rng: np.random.Generator, floor: _Floor, Lx: float, Ly: float, n: int, kinds: tuple[str, ...]
) -> tuple[list[Primitive], list[Support]]:
    """Up to ``n`` pieces of ``kinds`` with their backs on a wall."""
    P: list[Primitive] = []
    S: list[Support] = []
    for _ in range(n):
        kind = str(rng.choice(kinds))
        piece, sup, (w, d) = furniture(rng, kind)
        side = rng.integers(4)
        yaw = (np.pi, 0.0, -np.pi / 2, np.pi / 2)[side]  # local +y toward the wall
        half = Lx / 2 if side < 2 else Ly / 2
        along = rng.uniform(-half + w / 2 + 0.1, half - w / 2 - 0.1) if 2 * half > w + 0.3 else 0.0
        if side == 0:
            c = (along, -Ly / 2 + d / 2 + 0.01)
        elif side == 1:
            c = (along, Ly / 2 - d / 2 - 0.01)
        elif side == 2:
            c = (-Lx / 2 + d / 2 + 0.01, along)
        else:
            c = (Lx / 2 - d / 2 - 0.01, along)
        if not floor.take(c[0], c[1], yaw, w, d):
            continue
        P += place(piece, yaw, (c[0], c[1], 0.0))
        R = yaw_rotation(yaw)
        S += [Support(R @ s.center + (c[0], c[1], 0), s.yaw + yaw, s.half, s.max_height) for s in sup]
    return P, S


def _clutter_on(rng: np.random.Generator, supports: list[Support], cap: int) -> list[Primitive]:
    out: list[Primitive] = []
    for s in supports:
        k = rng.poisson(1.0 + 3.0 * s.half[0] * s.half[1] / 0.25)
        out += clutter(rng, s, int(min(k, 5)))
        if len(out) > cap:
            break
    return out


def _desk_area(
    rng: np.random.Generator,
    floor: _Floor,
    x0: float,
    x1: float,
    y0: float,
    y1: float,
    max_clusters: int,
    max_desks: int = 8,
) -> tuple[list[Primitive], list[Support]]:
    """Desk clusters (partition along y, up to ``max_desks`` desks a row) side by side along
    x in [x0, x1] x [y0, y1]."""
    P: list[Primitive] = []
    S: list[Support] = []
    w, d = rng.uniform(1.2, 1.6), rng.uniform(0.7, 0.8)
    n = min(int((y1 - y0 - 0.2) // w), max_desks)
    pitch = 2 * d + rng.uniform(1.8, 2.6)  # desks plus chair space on both sides
    if n < 1:
        return P, S
    x = x0 + pitch / 2
    count = 0
    while x + pitch / 2 <= x1 and count < max_clusters:
        piece, sup, L = _desk_cluster(rng, int(rng.integers(max(1, n - 1), n + 1)), w, d)
        cy = (y0 + y1) / 2 + rng.uniform(-1, 1) * max(0.0, (y1 - y0 - L) / 2 - 0.1)
        if floor.take(x, cy, 0.0, 2 * d + 1.2, L):
            P += place(piece, 0.0, (x, cy, 0.0))
            S += [Support(s.center + (x, cy, 0), s.yaw, s.half, s.max_height) for s in sup]
            count += 1
        x += pitch
    return P, S


class OfficeScene(IndoorScene):
    """An open-plan office along a central aisle; see the module docstring."""

    @classmethod
    def random(cls, rng: np.random.Generator) -> "OfficeScene":
        Lx, Ly, H = rng.uniform(8.0, 15.0), rng.uniform(6.0, 11.0), rng.uniform(2.6, 3.2)
        hx, hy = Lx / 2, Ly / 2
        aisle = rng.uniform(1.6, 2.4)
        floor = _Floor(hx, hy)
        floor.taken.append((-hx, -aisle / 2, hx, aisle / 2))  # the aisle stays clear
        prims = _shell(Lx, Ly, H)
        S: list[Support] = []
        for side in (-1, 1):  # desk zones either side of the aisle, then wall furniture around them
            y0, y1 = (aisle / 2 + 0.3, hy - 0.2) if side > 0 else (-hy + 0.2, -aisle / 2 - 0.3)
            P2, S2 = _desk_area(rng, floor, -hx + 0.6, hx - 0.6, y0, y1, 6)
            prims += P2
            S += S2
        P, S2 = _wall_furniture(
            rng,
            floor,
            Lx,
            Ly,
            int(rng.integers(4, 10)),
            ("cabinet", "cabinet", "shelf", "wardrobe", "counter", "plant", "bin"),
        )
        prims += P
        S += S2
        for _ in range(int(rng.integers(0, 3))):  # pillars at the aisle's edge
            x = rng.uniform(-hx + 1, hx - 1)
            y = rng.choice([-1.0, 1.0]) * (aisle / 2 + 0.3)
            if floor.take(x, y, 0.0, 0.5, 0.5):
                prims.append(box((x, y, H / 2), (0.45, 0.45, H)))
        prims += _wall_items(rng, Lx, Ly, H, int(rng.integers(1, 5)), int(rng.integers(0, 3)), 1)
        prims += _ceiling_panels(rng, Lx, Ly, H, rng.uniform(1.8, 3.0))
        prims += _clutter_on(rng, S, 120)
        scene = cls(prims)
        scene.room = np.array([Lx, Ly, H])
        scene.free_half = np.array([max(hx - 1.0, 0.3), max(aisle / 2 - 0.35, 0.2)])
        return scene


def _rack_row(rng: np.random.Generator, L: float, depth: float, levels: int, level_h: float) -> list[Primitive]:
    """A double pallet rack along local x: uprights every bay on both faces, a shelf slab
    per level, loads (boxes, some wrapped) in most bays."""
    P: list[Primitive] = []
    bay = rng.uniform(2.4, 3.0)
    n_bays = max(int(L // bay), 1)
    L = n_bays * bay
    top = levels * level_h
    for i in range(n_bays + 1):
        x = -L / 2 + i * bay
        for sy in (-1, 1):
            P.append(box((x, sy * (depth / 2 - 0.05), top / 2), (0.1, 0.1, top), reflectivity=0.6))
    for k in range(1, levels + 1):
        P.append(box((0, 0, k * level_h - 0.05), (L, depth, 0.1), reflectivity=0.4))
    for k in range(levels):
        for i in range(n_bays):
            for sy in (-1, 1):
                if rng.random() < 0.65:
                    hgt = rng.uniform(0.4, level_h - 0.25)
                    P.append(
                        box(
                            (
                                -L / 2 + (i + 0.5) * bay + rng.normal(0, 0.1),
                                sy * depth / 4,
                                k * level_h + 0.15 + hgt / 2 + (0.0 if k == 0 else 0.0),
                            ),
                            (bay * rng.uniform(0.5, 0.85), depth / 2 * rng.uniform(0.7, 0.95), hgt),
                            dropout=rng.choice([0.0, 0.0, 0.3]),
                            reflectivity=rng.uniform(0.2, 0.8),
                        )
                    )
    return P


class HallScene(IndoorScene):
    """A large hall for a terrestrial scanner; see the module docstring. Extra attribute
    ``hall_kind``: warehouse, lobby or open-office."""

    hall_kind: str

    @classmethod
    def random(cls, rng: np.random.Generator) -> "HallScene":
        Lx = rng.uniform(10.0, 30.0)
        Ly = rng.uniform(8.0, min(Lx, 25.0))
        kind = str(rng.choice(["warehouse", "lobby", "open-office"]))
        H = rng.uniform(6.0, 10.0) if kind == "warehouse" else rng.uniform(4.0, 8.0)
        hx, hy = Lx / 2, Ly / 2
        area = Lx * Ly
        groups = min(int(area / 25.0) + 2, MAX_GROUPS)
        floor = _Floor(hx, hy)
        prims = _shell(Lx, Ly, H)
        supports: list[Support] = []
        if kind == "warehouse":
            depth, levels = rng.uniform(1.8, 2.4), int(rng.integers(2, 5))
            level_h = min(rng.uniform(1.4, 2.0), (H - 0.8) / levels)
            aisle = rng.uniform(2.8, 3.8)
            L = rng.uniform(0.5, 0.8) * Lx
            y = -hy + 1.0 + depth / 2
            n_rows = 0
            while y + depth / 2 < hy - 1.0 and n_rows < groups // 3 + 1:
                x = rng.uniform(-hx + L / 2 + 0.5, hx - L / 2 - 0.5) if Lx - L > 1.0 else 0.0
                if floor.take(x, y, 0.0, L, depth, 0.2):
                    prims += place(_rack_row(rng, L, depth, levels, level_h), 0.0, (x, y, 0.0))
                    n_rows += 1
                y += depth + aisle
            for _ in range(groups):  # pallets and crate stacks in the free floor
                x, y = rng.uniform(-hx + 1, hx - 1), rng.uniform(-hy + 1, hy - 1)
                piece, _, (w, d) = furniture(rng, "boxes")
                pallet = box((0, 0, 0.07), (1.2, 1.0, 0.14))
                if floor.take(x, y, 0.0, 1.3, 1.3, 0.4):
                    prims += place(
                        [pallet] + [p.moved(np.eye(3), np.array([0, 0, 0.14])) for p in piece],
                        rng.uniform(0, np.pi),
                        (x, y, 0.0),
                    )
            for x in np.arange(-hx + 3, hx, rng.uniform(4, 8)):  # roof trusses
                prims.append(box((x, 0, H - 0.4), (0.3, Ly - 0.1, 0.6), reflectivity=0.5))
            prims += _wall_items(rng, Lx, Ly, H, int(rng.integers(0, 4)), 0, int(rng.integers(1, 4)))
        elif kind == "lobby":
            for _ in range(2 * groups):  # two tries a group
                x, y = rng.uniform(-hx + 2, hx - 2), rng.uniform(-hy + 2, hy - 2)
                group = str(rng.choice(["seating", "seating", "plant", "table", "kiosk"]))
                if group == "seating":
                    sofa, _, (w, d) = furniture(rng, "sofa")
                    table, sup, _ = furniture(rng, "table")
                    parts = place(sofa, 0.0, (0, 0.9, 0)) + place(table, 0.0, (0, -0.3, 0))
                    if rng.random() < 0.6:
                        arm, _, _ = furniture(rng, "armchair")
                        parts += place(arm, np.pi / 2, (-w / 2 - 0.6, -0.2, 0))
                    size = (w + 1.6, d + 2.0)
                elif group == "kiosk":
                    parts, size = [box((0, 0, 1.1), (rng.uniform(1, 2.5), rng.uniform(0.6, 1.2), 2.2))], (2.5, 1.2)
                else:
                    parts, _, (w, d) = furniture(rng, group)
                    size = (w, d)
                yaw = rng.choice([0.0, np.pi / 2, np.pi, -np.pi / 2])
                if floor.take(x, y, yaw, size[0], size[1], 0.5):
                    prims += place(parts, yaw, (x, y, 0.0))
            # reception desk against a wall, a stair block and a mezzanine along one side
            rw = rng.uniform(2.5, 5.0)
            if floor.take(0.0, -hy + 2.0, 0.0, rw, 0.8, 0.3):
                prims += [box((0, -hy + 2.0, 0.55), (rw, 0.8, 1.1)), box((0, -hy + 2.0, 1.12), (rw + 0.1, 1.0, 0.04))]
            if rng.random() < 0.7 and H > 4.5:
                zm = rng.uniform(3.2, min(4.5, H - 1.2))
                dm = rng.uniform(2.5, min(6.0, Ly / 3))
                ym = hy - dm / 2
                floor.taken.append((-hx, hy - dm - 0.3, hx, hy))
                prims.append(box((0, ym, zm), (Lx, dm, 0.3)))
                prims.append(box((0, hy - dm + 0.05, zm + 0.55), (Lx, 0.06, 0.8), porosity=0.5, penetration=0.02))
                steps = int(zm / 0.18)
                sx = rng.uniform(-hx + 3, hx - 3)
                run = steps * 0.28
                for i in range(0, steps, 3):  # a stair block in flights of three steps
                    prims.append(
                        box(
                            (sx + 0.7, hy - dm - run + i * 0.28 + 0.42, (i + 3) * 0.18 / 2), (1.4, 0.84, (i + 3) * 0.18)
                        )
                    )
            prims += _wall_items(rng, Lx, Ly, H, int(rng.integers(2, 7)), 0, int(rng.integers(1, 4)))
        else:  # open-plan office
            aisle = rng.uniform(1.8, 2.6)
            floor.taken.append((-hx, -aisle / 2, hx, aisle / 2))
            for side in (-1, 1):
                y0, y1 = (aisle / 2 + 0.6, hy - 1.0) if side > 0 else (-hy + 1.0, -aisle / 2 - 0.6)
                P, S = _desk_area(rng, floor, -hx + 1.0, hx - 1.0, y0, y1, MAX_DESK_CLUSTERS // 2, 4)
                prims += P
                supports += S
            for _ in range(int(rng.integers(0, 3))):  # glazed meeting rooms in a corner
                w, d = rng.uniform(3, 6), rng.uniform(3, 5)
                x = rng.choice([-1.0, 1.0]) * (hx - w / 2 - 0.05)
                y = rng.choice([-1.0, 1.0]) * (hy - d / 2 - 0.05)
                if floor.take(x, y, 0.0, w, d):
                    for sx, sy, bw, bd in ((0, -1, w, 0.05), (0, 1, w, 0.05), (-1, 0, 0.05, d), (1, 0, 0.05, d)):
                        prims.append(box((x + sx * w / 2, y + sy * d / 2, H / 2), (bw, bd, H), dropout=0.9))
                    table, sup, _ = furniture(rng, "table")
                    prims += place(table, 0.0, (x, y, 0.0))
            P, S = _wall_furniture(
                rng,
                floor,
                Lx,
                Ly,
                min(int(rng.integers(4, 12)), groups),
                ("cabinet", "shelf", "wardrobe", "plant", "counter"),
            )
            prims += P
            supports += S
            prims += _wall_items(rng, Lx, Ly, H, int(rng.integers(2, 8)), int(rng.integers(0, 4)), 2)
            prims += _ceiling_panels(rng, Lx, Ly, H, rng.uniform(2.4, 3.6))
        if kind != "open-office":  # a grid of pillars, where the floor is free
            pitch = rng.uniform(6.0, 10.0)
            round_p = rng.random() < 0.5
            for x in np.arange(-hx + pitch, hx - 0.5, pitch):
                for y in np.arange(-hy + pitch, hy - 0.5, pitch):
                    if floor.take(x, y, 0.0, 0.6, 0.6, 0.3):
                        prims.append(cylinder((x, y, H / 2), 0.3, H) if round_p else box((x, y, H / 2), (0.5, 0.5, H)))
        prims += _clutter_on(rng, supports, 100)
        scene = cls(prims)
        scene.room = np.array([Lx, Ly, H])
        scene.free_half = np.array([hx - 1.0, hy - 1.0])
        scene.hall_kind = kind
        return scene
