"""Synthetic registration pairs: procedural scenes scanned by simulated sensors (numpy only).

Two profiles, matching the real data the network must generalise to (DESIGN.md,
``shared/data/README.md``):

indoor (3DMatch-like RGB-D fragments)
    A procedurally furnished room (walls, floor and ceiling as one enclosing box; pillars,
    doors, windows, pictures and a TV on the walls; shelves with books, cabinets,
    counters with wall cupboards, sofas, tables and desks with legs, chairs, lamps,
    bins, plants; clutter on tables, shelves and the floor) is scanned by a simulated
    Kinect-like depth camera (pinhole 640x480, fx = fy = 585, depth 0.3-4 m) moving along
    a smooth hand-held trajectory at 30 Hz. A fragment is the union of the back-projected
    points of ``frames_per_fragment`` (default 50) consecutive frames, expressed in the
    frame of the fragment's first camera (OpenCV axes: x right, y down, z forward),
    as 3DMatch builds them. Two fragments of one trajectory form a pair; the gap
    between them is chosen so that the overlap lands in ``[min_overlap, max_overlap]``.

    Simulated: per-pixel depth noise along the ray growing with depth (Kinect model of
    Nguyen et al. 2012, sigma = 0.0012 + 0.0019 (z - 0.4)^2 m); the projector shadow (the
    IR projector sits ``baseline`` = 7.5 cm beside the camera: surface points that the
    projector cannot see get no depth, which cuts the band beside every depth edge that
    real Kinect images show); dropouts at grazing incidence (beyond about 70 deg),
    on dark / glass / screen surfaces (per-primitive ``dropout``), and at random; the
    depth range. Density varies with range because rays spread with depth.
    Simplified: each frame is rendered on a regular lattice of every ``pixel_step``-th
    pixel (default 10, 64 x 48 rays) at a random sub-pixel offset, so that 50 frames
    together sample the full-resolution image plane at a tenth of the cost; fusion is
    a voxel-centroid average at ``voxel_size`` (default 1.5 cm) in the fragment frame
    instead of TSDF integration + marching cubes (both average the noise of the frames
    that see a surface; the centroid does not fill holes or remove outliers). The
    fragments are returned already voxel-downsampled at that size (3DMatch fragments are
    about 6 mm apart; every consumer here downsamples to 5 cm anyway). No disparity
    quantisation, lateral noise, flying pixels, motion blur or camera pose drift:
    ground truth is exact.

outdoor (KITTI-like LiDAR sweeps)
    A street (ground plane with a random slope, raised sidewalks with driveway gaps,
    building blocks on both sides with gaps, balconies and awnings, a second row of
    buildings behind, hedges and walls, poles with lamp arms and signs, trees as trunk
    + porous crowns, bushes, parked cars as body + cabin + wheel axles) scanned by a
    simulated HDL-64E (64 lasers at the datasheet's elevations, +2 to -24.8 deg, two
    blocks of 1/3 and about 1/2 deg spacing; ``n_azimuth`` = 2000 steps; 1.73 m above the
    ground; range 100 m) from two poses 0.5-15 m apart along the road. Each scan is in its
    own sensor frame (x forward, y left, z up).

    Simulated: exact ring structure (concentric rings on the ground, the nearest at
    3.75 m), occlusion, the shadow of the ego vehicle's roof (no ground closer than
    3.75 m beside the car, 4.4 m ahead, 5.3 m behind, as in KITTI), range noise (2 cm),
    return probability from a simple link budget (reflectivity, incidence, 1/r^2: the
    ground at grazing incidence thins out beyond about 30 m, as in KITTI), glass (car windows)
    returning little, foliage that lets rays through or returns from inside the crown,
    random dropouts. Simplified: no motion distortion within a sweep (KITTI's scans are
    not de-skewed; here the ground truth stays exact), no per-laser origin offsets (so
    elevation rings are sharper than in KITTI's calibrated points), no intensity, no
    moving objects.

Ray casting is vectorised numpy. Primitives are boxes (slab test), elliptic
cylinders (quadratic + caps), ellipsoids (quadratic) in their local frames and
infinite planes. Rays are grouped into small tiles that share an origin; each
primitive's bounding sphere is tested against each tile's cone once, and only the
surviving (ray, primitive) pairs are intersected, all at once per primitive kind,
the nearest hit per ray taken with ``np.minimum.at``. No Python loop over rays or
primitives (loops run over the four kinds and memory chunks only).

Ground truth: each scan is produced in the world and expressed in its sensor's frame
``P_world_sensor``; ``T_target_source = inv(P_world_target) @ P_world_source``, exact
in float64. Deterministic by seed: all randomness comes from ``numpy.random.Generator``
streams derived from the seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from scipy.spatial import cKDTree

from model.geometry.preprocess import voxel_downsample
from model.geometry.transforms import (
    compose,
    invert_transform,
    make_transform,
    yaw_rotation,
)

__all__ = [
    "GENERATOR_VERSION",
    "OVERLAP_DISTANCE",
    "OVERLAP_VOXEL",
    "HDL64E_ELEVATIONS_DEG",
    "Primitive",
    "Hits",
    "RayCaster",
    "Scene",
    "IndoorScene",
    "OutdoorScene",
    "DepthCamera",
    "SpinningLidar",
    "LidarScan",
    "SyntheticPair",
    "overlap_ratio",
    "make_indoor_pair",
    "make_outdoor_pair",
    "make_pair",
    "rebuild_scene",
    "box",
    "cylinder",
    "ellipsoid",
    "plane",
]

#: Bump when a change alters the pairs a seed produces (cache keys include it).
GENERATOR_VERSION = "1"

Profile = Literal["indoor", "outdoor"]

#: Overlap = share of source points with a target point within this distance after the
#: ground truth, both clouds voxel-downsampled at OVERLAP_VOXEL first. Indoor: 5 cm, the
#: 3DMatch benchmark's rule; outdoor: 30 cm, the same "distance = voxel size" rule at the
#: outdoor profile's voxel (also the check in shared/data/README.md).
OVERLAP_DISTANCE: dict[str, float] = {"indoor": 0.05, "outdoor": 0.30}
OVERLAP_VOXEL: dict[str, float] = {"indoor": 0.05, "outdoor": 0.30}

#: Velodyne HDL-64E S2 elevations (datasheet: 26.8 deg vertical FOV, +2 to -24.8 deg):
#: upper block of 32 lasers at 1/3 deg spacing, lower block of 32 at about 1/2 deg.
HDL64E_ELEVATIONS_DEG = np.concatenate(
    [np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.8, 32)]
)

_KINDS = ("box", "cylinder", "ellipsoid", "plane")
_T_EPS = 1e-4  # m; hits closer than this along a ray are ignored (self-intersection)
_MAX_PAIRS_PER_CHUNK = 131_072  # bounds the temporaries of one batched intersection


def _apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """T (4, 4) applied to points (n, 3), float64. Same maths as
    ``transforms.transform_points``, but through einsum: a BLAS matmul of an (n, 3)
    array starts OpenBLAS threads, which stall (10-30x) on this shared 2-core machine."""
    T = np.asarray(T, np.float64)
    return np.einsum("ij,nj->ni", T[:3, :3], np.asarray(points, np.float64)) + T[:3, 3]


def _rotate_frames(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """R (F, 3, 3) applied to vectors v (F, n, 3), frame by frame (column arithmetic:
    einsum's generic loop is 5x slower here and BLAS threads stall on a busy machine)."""
    return np.stack([v[..., 0] * R[:, None, i, 0] + v[..., 1] * R[:, None, i, 1] + v[..., 2] * R[:, None, i, 2]
                     for i in range(3)], axis=-1)


# --------------------------------------------------------------------------------------
# Primitives and the ray caster
# --------------------------------------------------------------------------------------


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
            self.kind, R @ self.center + t, R @ self.rotation, self.size, self.dropout,
            self.reflectivity, self.porosity, self.penetration, self.label,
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
        kind, np.asarray(center, np.float64), np.eye(3) if R is None else np.asarray(R, np.float64),
        np.asarray(size, np.float64), **attrs,
    )


def box(center: Any, dims: Any, yaw: float = 0.0, R: np.ndarray | None = None, **attrs: Any) -> Primitive:
    """A box of full dimensions ``dims`` (x, y, z) rotated by ``yaw`` (or ``R``)."""
    return _prim("box", center, np.asarray(dims, np.float64) / 2.0,
                 yaw_rotation(yaw) if R is None else R, **attrs)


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


@dataclass
class Hits:
    """Nearest hit per ray: ``t`` (inf where none), primitive index (-1 where none),
    unit normal in the world (facing the ray) and |cos| of the incidence angle."""

    t: np.ndarray
    prim: np.ndarray
    normal: np.ndarray
    cos_incidence: np.ndarray


def _intersect(kind: str, o: np.ndarray, d: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(t_hit, t_exit) of rays o + t d with primitives of half sizes s, all in the
    primitives' local frames, structure-of-arrays float32 of shape (3, n) (row-wise
    element operations on 1-D arrays are an order of magnitude faster than reductions
    over a short last axis); inf where missed. A ray starting inside hits the inside
    (t_hit = exit distance)."""
    inf = np.float32(np.inf)
    eps = np.float32(_T_EPS)
    if kind == "box":
        tn = tf = None
        with np.errstate(divide="ignore", invalid="ignore"):
            for j in range(3):
                inv = np.float32(1.0) / d[j]
                a = (-s[j] - o[j]) * inv
                b = (s[j] - o[j]) * inv
                lo, hi = np.fmin(a, b), np.fmax(a, b)  # fmin/fmax drop the NaN of 0 * inf
                tn = lo if tn is None else np.fmax(tn, lo)
                tf = hi if tf is None else np.fmin(tf, hi)
        hit = tf >= np.maximum(tn, eps)
        t = np.where(tn > eps, tn, tf)
        return np.where(hit, t, inf), np.where(hit, tf, inf)
    if kind == "ellipsoid":
        o = o / s
        d = d / s
        a = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
        b = o[0] * d[0] + o[1] * d[1] + o[2] * d[2]
        c = o[0] * o[0] + o[1] * o[1] + o[2] * o[2] - np.float32(1.0)
        disc = b * b - a * c
        ok = disc >= 0
        sq = np.sqrt(np.where(ok, disc, 0))
        t0 = (-b - sq) / a
        t1 = (-b + sq) / a
        hit = ok & (t1 > eps)
        t = np.where(t0 > eps, t0, t1)
        return np.where(hit, t, inf), np.where(hit, t1, inf)
    if kind == "cylinder":
        # side: ((ox + t dx) / rx)^2 + ((oy + t dy) / ry)^2 = 1, |oz + t dz| <= hz; caps
        ox, oy, oz = o[0] / s[0], o[1] / s[1], o[2]
        dx, dy, dz = d[0] / s[0], d[1] / s[1], d[2]
        hz = s[2]
        a = dx * dx + dy * dy
        b = ox * dx + oy * dy
        c = ox * ox + oy * oy - np.float32(1.0)
        disc = b * b - a * c
        ok = (disc >= 0) & (a > 1e-12)
        sq = np.sqrt(np.where(ok, disc, 0))
        best = np.full(len(ox), inf, np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            for root in ((-b - sq) / a, (-b + sq) / a):
                valid = ok & (root > eps) & (np.abs(oz + root * dz) <= hz) & (root < best)
                best = np.where(valid, root, best)
            for cap in (-hz, hz):
                tc = (cap - oz) / dz
                px, py = ox + tc * dx, oy + tc * dy
                valid = (tc > eps) & (px * px + py * py <= 1.0) & (tc < best)
                best = np.where(valid, tc, best)
        return best, best
    raise ValueError(kind)


class RayCaster:
    """Batched nearest-hit ray casting against a fixed list of primitives."""

    def __init__(self, primitives: list[Primitive]) -> None:
        self.primitives = list(primitives)
        n = len(self.primitives)
        self.dropout = np.array([p.dropout for p in self.primitives], np.float64).reshape(n)
        self.reflectivity = np.array([p.reflectivity for p in self.primitives], np.float64).reshape(n)
        self.porosity = np.array([p.porosity for p in self.primitives], np.float64).reshape(n)
        self.penetration = np.array([p.penetration for p in self.primitives], np.float64).reshape(n)
        self.kind_of = np.array([_KINDS.index(p.kind) for p in self.primitives], np.int64).reshape(n)
        self.center = np.array([p.center for p in self.primitives], np.float64).reshape(n, 3)
        self.rotation = np.array([p.rotation for p in self.primitives], np.float64).reshape(n, 3, 3)
        self.size = np.array([p.size for p in self.primitives], np.float64).reshape(n, 3)
        self.radius = np.array([p.bounding_radius() for p in self.primitives], np.float64).reshape(n)
        self._bounded = np.flatnonzero(self.kind_of != _KINDS.index("plane"))
        self._planes = np.flatnonzero(self.kind_of == _KINDS.index("plane"))
        # float32 per-primitive rows for the batched kernels: R_ij in row 3 i + j, then the
        # half sizes (12, P)
        self._rs32 = np.concatenate(
            [self.rotation.reshape(n, 9).T, self.size.T], axis=0).astype(np.float32)

    def cast(
        self,
        tile_origin: np.ndarray,
        dirs: np.ndarray,
        tile_start: np.ndarray,
        tile_count: np.ndarray,
        rng: np.random.Generator,
        max_range: float = math.inf,
    ) -> Hits:
        """Nearest hits of rays grouped into tiles.

        ``dirs`` (N, 3) unit directions, ordered by tile: tile k owns rays
        ``tile_start[k] : tile_start[k] + tile_count[k]``, all starting at
        ``tile_origin[k]``. Tiles should be angularly small (a few degrees): each
        primitive's bounding sphere is tested against each tile's cone, and only the
        surviving (ray, primitive) pairs are intersected. ``rng`` draws the
        pass-through and penetration of porous primitives.
        """
        N = len(dirs)
        origin_of_ray = np.repeat(tile_origin, tile_count, axis=0)
        best_t = np.full(N, np.inf)
        best_p = np.full(N, -1, np.int64)
        best_n = np.zeros((3, N))  # world normal at the nearest hit (sign fixed below)
        best_cos = np.zeros(N)  # |cos| of the incidence angle there

        # planes: few and unbounded, every ray
        for q in self._planes:
            n = self.rotation[q][:, 2]
            denom = np.einsum("ij,j->i", dirs, n)
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.einsum("ij,j->i", self.center[q] - origin_of_ray, n) / denom
            t = np.where(np.isfinite(t) & (t > _T_EPS), t, np.inf)
            better = t < best_t
            best_t[better] = t[better]
            best_p[better] = q
            best_n[:, better] = n[:, None]
            best_cos[better] = np.abs(denom[better])

        if len(self._bounded):
            cand_tile, cand_prim = self._cull(tile_origin, dirs, tile_start, tile_count, max_range)
            d32 = np.ascontiguousarray(dirs.T, dtype=np.float32)  # (3, N)
            state = (best_t, best_p, best_n, best_cos)
            for kind in ("box", "cylinder", "ellipsoid"):
                sel = self.kind_of[cand_prim] == _KINDS.index(kind)
                if np.any(sel):
                    self._cast_kind(kind, cand_tile[sel], cand_prim[sel], tile_origin,
                                    d32, tile_start, tile_count, state, rng)

        best_t[best_t > max_range] = np.inf
        miss = ~np.isfinite(best_t)
        best_p[miss] = -1
        best_cos[miss] = 0.0
        best_n[:, miss] = 0.0
        # normals face the ray
        best_n *= np.where(np.einsum("ij,ji->i", dirs, best_n) > 0, -1.0, 1.0)
        return Hits(best_t, best_p, best_n.T, best_cos)

    def _cull(self, tile_origin, dirs, tile_start, tile_count, max_range):
        """(tile, primitive) pairs whose bounding sphere meets the tile's cone."""
        axis = np.add.reduceat(dirs, tile_start, axis=0)
        axis /= np.sqrt(np.einsum("ij,ij->i", axis, axis))[:, None]
        cos_beta = np.minimum.reduceat(np.einsum("ij,ij->i", dirs, np.repeat(axis, tile_count, 0)), tile_start)
        beta = np.arccos(np.clip(cos_beta, -1.0, 1.0)) + 1e-3  # tile half-angle, rad
        P = self._bounded
        c = self.center[P].T
        # (T, P) arrays, one per coordinate (reductions over a length-3 axis are slow)
        vx = c[0][None, :] - tile_origin[:, 0:1]
        vy = c[1][None, :] - tile_origin[:, 1:2]
        vz = c[2][None, :] - tile_origin[:, 2:3]
        D = np.sqrt(vx * vx + vy * vy + vz * vz)
        r = self.radius[P][None, :]
        with np.errstate(divide="ignore", invalid="ignore"):
            cos_theta = (vx * axis[:, 0:1] + vy * axis[:, 1:2] + vz * axis[:, 2:3]) / D
            alpha = np.arcsin(np.clip(r / D, 0.0, 1.0))
        theta = np.arccos(np.clip(cos_theta, -1.0, 1.0))
        cand = (D <= r) | (theta <= alpha + beta[:, None])
        cand &= (D - r) <= max_range
        ct, cp = np.nonzero(cand)
        return ct, P[cp]

    def _cast_kind(self, kind, cand_tile, cand_prim, tile_origin, d32, tile_start, tile_count, state, rng):
        best_t, best_p, best_n, best_cos = state
        counts = tile_count[cand_tile]
        # candidate-level rows: local-frame origin R^T (o - c) (3), R (9), half sizes (3)
        oc = tile_origin[cand_tile] - self.center[cand_prim]
        o_loc = np.einsum("ci,cij->jc", oc, self.rotation[cand_prim]).astype(np.float32)
        rows = np.concatenate([o_loc, self._rs32[:, cand_prim]], axis=0)  # (15, C)
        porous = self.porosity[cand_prim] > 0
        # chunks of whole candidates, bounded pair counts
        ends = np.cumsum(counts)
        bounds = [0]
        while bounds[-1] < len(counts):
            base = ends[bounds[-1] - 1] if bounds[-1] else 0
            nxt = int(np.searchsorted(ends, base + _MAX_PAIRS_PER_CHUNK, side="right"))
            bounds.append(max(nxt, bounds[-1] + 1))
        for a, b in zip(bounds[:-1], bounds[1:]):
            cnt = counts[a:b]
            total = int(cnt.sum())
            first = np.cumsum(cnt) - cnt
            ray = np.arange(total) - np.repeat(first - tile_start[cand_tile[a:b]], cnt)
            pr = np.repeat(rows[:, a:b], cnt, axis=1)  # (15, n)
            o, Rm, s = pr[0:3], pr[3:12], pr[12:15]
            dw = [np.take(d32[k], ray) for k in range(3)]
            # d_local_j = sum_i d_i R_ij (R is row-major in Rm: R_ij = Rm[3 i + j])
            d = np.stack([dw[0] * Rm[j] + dw[1] * Rm[3 + j] + dw[2] * Rm[6 + j] for j in range(3)])
            t, t_exit = _intersect(kind, o, d, s)
            t = t.astype(np.float64)
            pair_porous = np.repeat(porous[a:b], cnt)
            if np.any(pair_porous):
                # foliage-like volume: some rays pass, the others return from inside it
                idx = np.flatnonzero(pair_porous & np.isfinite(t))
                p = np.repeat(cand_prim[a:b], cnt)[idx]
                passes = rng.random(len(idx)) < self.porosity[p]
                depth = rng.exponential(1.0, len(idx)) * self.penetration[p]
                inner = np.minimum(t[idx] + depth, t_exit[idx].astype(np.float64))
                t[idx] = np.where(passes, np.inf, inner)
            local = np.full(len(best_t), np.inf)
            np.minimum.at(local, ray, t)
            improved = local < best_t
            win = np.flatnonzero(np.isfinite(t) & (t == local[ray]) & improved[ray])
            best_t[improved] = local[improved]
            # the winning pair's primitive: the candidate that owns pair index `win`
            owner = np.searchsorted(np.cumsum(cnt), win, side="right")
            wp = cand_prim[a:b][owner]
            wr = ray[win]
            best_p[wr] = wp
            # normal and incidence at the winners, from the local hit point
            dl = d[:, win]
            n_loc = _local_normal(kind, o[:, win] + t[win].astype(np.float32) * dl, s[:, win])
            Rw = Rm[:, win]
            best_n[:, wr] = [Rw[3 * i] * n_loc[0] + Rw[3 * i + 1] * n_loc[1] + Rw[3 * i + 2] * n_loc[2]
                             for i in range(3)]
            cos = np.abs(n_loc[0] * dl[0] + n_loc[1] * dl[1] + n_loc[2] * dl[2])
            if np.any(pair_porous):  # returns from inside foliage: leaves of random orientation
                wporous = self.porosity[wp] > 0
                cos[wporous] = rng.uniform(0.2, 1.0, int(wporous.sum()))
            best_cos[wr] = cos


def _local_normal(kind: str, x: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Unit outward normals (3, n) at local surface points x (3, n) of half sizes s."""
    with np.errstate(divide="ignore", invalid="ignore"):
        if kind == "box":  # the face whose |x / h| is largest
            q = np.abs(x / s)
            ax = np.where(q[0] >= q[1], np.where(q[0] >= q[2], 0, 2), np.where(q[1] >= q[2], 1, 2))
            n = np.zeros_like(x)
            n[ax, np.arange(x.shape[1])] = np.sign(x[ax, np.arange(x.shape[1])])
            return n
        if kind == "cylinder":  # cap where |z| / hz exceeds the radial coordinate, else radial
            qx, qy = x[0] / s[0], x[1] / s[1]
            cap = np.abs(x[2] / s[2]) > np.hypot(qx, qy)
            n = np.stack([np.where(cap, 0, qx / s[0]), np.where(cap, 0, qy / s[1]),
                          np.where(cap, np.sign(x[2]), 0)]).astype(np.float32)
        else:  # ellipsoid: gradient of sum (x / s)^2
            n = x / (s * s)
        return n / np.maximum(np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]), np.float32(1e-12))


def _grid_tiles(rows: int, cols: int, tile_rows: int, tile_cols: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For a rows x cols ray grid: a permutation putting rays in tile order, and per tile
    its start and count in that order."""
    r, c = np.divmod(np.arange(rows * cols), cols)
    n_tc = -(-cols // tile_cols)
    tile = (r // tile_rows) * n_tc + (c // tile_cols)
    order = np.argsort(tile, kind="stable")
    counts = np.bincount(tile)
    counts = counts[counts > 0]
    starts = np.cumsum(counts) - counts
    return order, starts, counts


# --------------------------------------------------------------------------------------
# Scenes
# --------------------------------------------------------------------------------------


@dataclass
class Scene:
    """A static scene: a list of primitives in the world frame (z up, metres)."""

    primitives: list[Primitive]
    _caster: RayCaster | None = field(default=None, init=False, repr=False)

    @property
    def caster(self) -> RayCaster:
        if self._caster is None:
            self._caster = RayCaster(self.primitives)
        return self._caster

    def inside(self, points: np.ndarray, margin: float = 0.0, skip_labels: tuple[str, ...] = ()) -> np.ndarray:
        """Which points lie inside (the local bounding box of) a bounded primitive, dilated
        by ``margin``; primitives whose label is in ``skip_labels`` are ignored."""
        out = np.zeros(len(points), bool)
        for p in self.primitives:
            if p.kind == "plane" or p.label in skip_labels:
                continue
            loc = np.einsum("nj,ji->ni", points - p.center, p.rotation)
            out |= np.all(np.abs(loc) <= p.size + margin, axis=1)
        return out


def _place(prims: list[Primitive], yaw: float, pos: Any) -> list[Primitive]:
    R = yaw_rotation(yaw)
    t = np.asarray(pos, np.float64)
    return [p.moved(R, t) for p in prims]


@dataclass
class _Support:
    """A horizontal surface that clutter can stand on (world frame)."""

    center: np.ndarray  # (x, y, z_top)
    yaw: float
    half: tuple[float, float]
    max_height: float = 0.35


def _clutter(rng: np.random.Generator, s: _Support, n: int) -> list[Primitive]:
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
            out.append(box(base + [0, 0, dims[2] / 2], dims, s.yaw + rng.uniform(-0.6, 0.6),
                           dropout=rng.choice([0.0, 0.0, 0.3])))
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
        supports: list[_Support] = []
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
            kind = rng.choice(["shelf", "shelf", "cabinet", "cabinet", "counter", "sofa", "desk", "desk",
                               "wardrobe"])
            piece, sup, (w, d) = _furniture(rng, kind)
            slot = wall_slot(w, d)
            if slot is None:
                continue
            yaw, c = slot
            prims += _place(piece, yaw, (c[0], c[1], 0.0))
            R = yaw_rotation(yaw)
            for s in sup:
                supports.append(_Support(R @ s.center + (c[0], c[1], 0), s.yaw + yaw, s.half, s.max_height))
            if kind in ("counter", "desk") and rng.random() < 0.6:  # cupboards / board above
                cw = min(w, rng.uniform(0.6, 2.5))
                cup = box((0, d / 2 - 0.18, rng.uniform(1.75, 1.95)), (cw, 0.35, rng.uniform(0.5, 0.75)))
                prims += _place([cup], yaw, (c[0], c[1], 0.0))

        # pillars / wall protrusions break the room's symmetry
        for _ in range(rng.integers(0, 3)):
            w = rng.uniform(0.25, 0.6)
            slot = wall_slot(w, rng.uniform(0.2, 0.5))
            if slot is not None:
                yaw, c = slot
                prims.append(box((c[0], c[1], H / 2), (w, w, H), yaw))

        # free-standing: tables with chairs, lamps, bins, plants, boxes
        for _ in range(rng.integers(2, 8)):
            kind = rng.choice(["table", "table", "table", "lamp", "bin", "plant", "boxes", "chair", "chair",
                               "armchair"])
            piece, sup, (w, d) = _furniture(rng, kind)
            for _ in range(10):
                c = np.array([rng.uniform(-hx + 0.4, hx - 0.4), rng.uniform(-hy + 0.4, hy - 0.4)])
                yaw = rng.choice([0.0, np.pi / 2]) + rng.normal(0, 0.15)
                ext = np.abs(yaw_rotation(yaw)[:2, :2]) @ np.array([w / 2 + 0.3, d / 2 + 0.3])
                box2 = (c[0] - ext[0], c[1] - ext[1], c[0] + ext[0], c[1] + ext[1])
                if box2[0] > -hx and box2[2] < hx and box2[1] > -hy and box2[3] < hy and free(*box2):
                    occupied.append(box2)
                    prims += _place(piece, yaw, (c[0], c[1], 0.0))
                    R = yaw_rotation(yaw)
                    for s in sup:
                        supports.append(_Support(R @ s.center + (c[0], c[1], 0), s.yaw + yaw, s.half, s.max_height))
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
            prims += _clutter(rng, s, int(min(k, 8)))
        floor = _Support(np.zeros(3), 0.0, (hx - 0.3, hy - 0.3), 0.5)
        for o in _clutter(rng, floor, int(rng.integers(2, 10))):
            xy = np.array([o.center[0], o.center[1]])
            if free(xy[0] - 0.2, xy[1] - 0.2, xy[0] + 0.2, xy[1] + 0.2):
                prims.append(o)

        scene = cls(prims)
        scene.room = np.array([Lx, Ly, H])
        scene.free_half = np.array([max(hx - 0.9, 0.3), max(hy - 0.9, 0.3)])
        return scene


def _furniture(rng: np.random.Generator, kind: str) -> tuple[list[Primitive], list[_Support], tuple[float, float]]:
    """Primitives of one piece in its local frame (footprint centred at the origin on the
    floor, width along x, back toward +y), its support surfaces and its footprint (w, d)."""
    P: list[Primitive] = []
    S: list[_Support] = []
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
        S.append(_Support(np.array([0, 0, h]), 0.0, (w / 2 - 0.05, d / 2 - 0.05)))
        if kind == "desk":
            if rng.random() < 0.7:  # drawer unit
                P.append(box((w / 2 - 0.22, 0, (h - th) / 2), (0.4, d - 0.1, h - th)))
            sw = rng.uniform(0.45, 0.7)
            P.append(box((rng.uniform(-0.2, 0.2), d / 2 - 0.15, h + 0.12 + 0.18),
                         (sw, 0.03, rng.uniform(0.28, 0.4)), dropout=0.5))  # monitor
            P.append(box((0, d / 2 - 0.15, h + 0.06), (0.06, 0.06, 0.12)))  # stand
            P.append(box((0, -d / 2 + 0.15, h + 0.012), (0.45, 0.15, 0.024)))  # keyboard
        else:
            for _ in range(rng.integers(0, 5)):  # chairs around a table
                side = rng.integers(4)
                seat = rng.uniform(0.4, 0.5)
                cp, _, _ = _furniture(rng, "chair")
                if side < 2:
                    pos = (rng.uniform(-w / 2 + 0.25, w / 2 - 0.25), (-1) ** side * (d / 2 + seat * 0.35), 0)
                    yaw = 0.0 if side == 1 else np.pi
                else:
                    pos = ((-1) ** side * (w / 2 + seat * 0.35), rng.uniform(-0.1, 0.1), 0)
                    yaw = -np.pi / 2 if side == 2 else np.pi / 2
                P += _place(cp, yaw + rng.normal(0, 0.2), pos)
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
        S.append(_Support(np.array([0, 0, h]), 0.0, (w / 2 - 0.05, d / 2 - 0.05), 0.4))
        return P, S, (w, d)
    if kind in ("cabinet", "wardrobe"):
        w = rng.uniform(0.6, 1.8)
        d = rng.uniform(0.4, 0.6)
        h = rng.uniform(0.5, 1.2) if kind == "cabinet" else rng.uniform(1.7, 2.2)
        P.append(box((0, 0.01, h / 2), (w, d - 0.02, h)))
        P.append(box((0, -d / 2 + 0.01, h / 2 + 0.03), (w - 0.01, 0.02, h - 0.08)))  # doors
        if kind == "cabinet":
            S.append(_Support(np.array([0, 0, h]), 0.0, (w / 2 - 0.05, d / 2 - 0.05)))
        return P, S, (w, d)
    if kind == "counter":
        w, d, h = rng.uniform(1.2, 3.5), 0.6, rng.uniform(0.86, 0.92)
        P.append(box((0, 0.04, (h - 0.04) / 2 + 0.0), (w, d - 0.08, h - 0.04)))  # cabinets (toe recess)
        P.append(box((0, 0, h - 0.02), (w + 0.02, d + 0.02, 0.04)))  # worktop
        if rng.random() < 0.6:  # an appliance
            aw = rng.uniform(0.4, 0.6)
            P.append(box((rng.uniform(-w / 2 + aw, w / 2 - aw), 0.05, h + 0.15), (aw, 0.4, 0.3), dropout=0.2))
        S.append(_Support(np.array([0, 0, h]), 0.0, (w / 2 - 0.05, d / 2 - 0.1)))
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
        P.append(ellipsoid((0, 0, h + cr * 0.9), (cr, cr, cr * rng.uniform(0.8, 1.5)),
                           porosity=0.3, penetration=0.08))
        return P, S, (2 * cr, 2 * cr)
    if kind == "boxes":  # a stack of cardboard boxes
        z = 0.0
        w0 = rng.uniform(0.3, 0.7)
        for _ in range(int(rng.integers(1, 4))):
            b = np.array([w0, rng.uniform(0.3, 0.6), rng.uniform(0.2, 0.45)])
            P.append(box((rng.normal(0, 0.03), rng.normal(0, 0.03), z + b[2] / 2), b, rng.normal(0, 0.2)))
            z += b[2]
            w0 *= rng.uniform(0.7, 1.0)
        S.append(_Support(np.array([0, 0, z]), 0.0, (0.1, 0.1), 0.3))
        return P, S, (0.7, 0.7)
    raise ValueError(kind)


class OutdoorScene(Scene):
    """A street along the world x axis, road centre at y = 0, ground plane through the
    origin with a random slope. Buildings and poles stand vertical; the sidewalks and the
    parked cars follow the ground.

    Attributes: ``ground_rotation`` (maps flat-street axes to the sloped ground),
    ``road_half_width``.
    """

    ground_rotation: np.ndarray
    road_half_width: float

    @classmethod
    def random(cls, rng: np.random.Generator) -> "OutdoorScene":
        # sloped ground: up to ~6 % along the road, ~2 % across
        Rg = _rot_xyz(rng.normal(0, 0.01), rng.uniform(-0.06, 0.06), 0.0)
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
                prims.append(on_ground(box((x + seg / 2, side * (road + walk / 2), curb / 2), (seg, walk, curb),
                                           reflectivity=0.3)))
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
                prims.append(box((cx, cy, z0 + height / 2 - 1.0), (w, depth, height + 2.0), yaw,
                                 reflectivity=rng.uniform(0.2, 0.7)))
                if rng.random() < 0.4:  # balconies / awning / bay
                    for _ in range(int(rng.integers(1, 4))):
                        bw = rng.uniform(1.5, min(6.0, w - 0.5))
                        zb = z0 + rng.uniform(2.5, max(2.6, height - 1.0))
                        prims.append(box((cx + rng.uniform(-w / 2 + bw / 2, w / 2 - bw / 2), yf - side * 0.6, zb),
                                         (bw, 1.2, rng.uniform(0.15, 1.0)), yaw))
                if setback > 2.0 and rng.random() < 0.75:  # hedge, fence or wall in the front yard
                    hh = rng.uniform(0.6, 2.0)
                    hedge = rng.random() < 0.5
                    at = (cx, yf - side * rng.uniform(0.5, setback - 0.5), ground_z(cx, yf) + hh / 2 - 0.2)
                    prims.append(box(at, (w * rng.uniform(0.6, 1.0), rng.uniform(0.2, 1.0), hh + 0.4), yaw,
                                     porosity=0.2 if hedge else 0.0, penetration=0.15 if hedge else 0.0))
                for _ in range(int(rng.integers(0, 4)) if setback > 3.0 else 0):  # yard shrubs
                    r = rng.uniform(0.5, 1.8)
                    bx, by = x + rng.uniform(0, w), yf - side * rng.uniform(r, max(setback - 0.5, r + 0.1))
                    prims.append(ellipsoid((bx, by, ground_z(bx, by) + r * 0.7), (r, r * rng.uniform(0.7, 1.3), r),
                                           rng.uniform(0, np.pi), porosity=0.3, penetration=0.3))
                x += w
            # a second row behind, seen through the gaps
            x = -extent
            while x < extent:
                w = rng.uniform(10, 40)
                cy = side * (road + walk + rng.uniform(25, 45))
                h = rng.uniform(6, 35)
                prims.append(box((x + w / 2, cy, ground_z(x, cy) + h / 2 - 1), (w, rng.uniform(10, 25), h + 2),
                                 rng.normal(0, 0.05)))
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
                    prims.append(cylinder((x, yp - side * arm / 2, z0 + hp), 0.05, arm,
                                          R=np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])))
                    prims.append(box((x, yp - side * arm, z0 + hp - 0.1), (0.6, 0.3, 0.15)))
                elif rng.random() < 0.5:  # a sign
                    prims.append(box((x, yp, z0 + hp - 0.4), (rng.uniform(0.05, 0.7), 0.05, rng.uniform(0.4, 0.9)),
                                     rng.uniform(-1.7, 1.7), reflectivity=0.9))
                x += rng.uniform(8, 35)
            # trees: trunk + porous crown of 1-3 ellipsoids; some bushes
            x = -extent + rng.uniform(0, 10)
            while x < extent:
                yt = side * (road + walk * rng.uniform(0.4, 0.9) + (rng.uniform(0, 6) if rng.random() < 0.4 else 0))
                z0 = ground_z(x, yt)
                if rng.random() < 0.25:  # bush
                    r = rng.uniform(0.5, 1.5)
                    prims.append(ellipsoid((x, yt, z0 + r * 0.6), (r, r * rng.uniform(0.7, 1.3), r * 0.8),
                                           rng.uniform(0, np.pi), porosity=0.25, penetration=0.3))
                else:
                    ht = rng.uniform(1.8, 4.0)
                    rt = rng.uniform(0.1, 0.35)
                    prims.append(cylinder((x, yt, z0 + ht / 2 - 0.3), rt, ht + 0.6 + 1.0, reflectivity=0.4))
                    cr = rng.uniform(1.5, 4.5)
                    for _ in range(int(rng.integers(1, 4))):
                        c = (x + rng.normal(0, cr * 0.3), yt + rng.normal(0, cr * 0.3),
                             z0 + ht + cr * rng.uniform(0.7, 1.1))
                        ax = cr * rng.uniform(0.7, 1.1, 3)
                        prims.append(ellipsoid(c, ax, rng.uniform(0, np.pi), porosity=0.35, penetration=0.5,
                                               reflectivity=0.6))
                x += rng.uniform(4, 20)
            # parked cars along the curb (not in front of the sensor's lane)
            x = -70 + rng.uniform(0, 6)
            while x < 70:
                if rng.random() < 0.65:
                    L, W = rng.uniform(3.8, 4.9), rng.uniform(1.65, 1.9)
                    yc = side * (road - W / 2 - rng.uniform(0.1, 0.5))
                    prims += [on_ground(p) for p in _car(rng, L, W, (x + L / 2, yc), rng.normal(0, 0.04)
                                                         + (0.0 if rng.random() < 0.8 else np.pi))]
                    x += L + rng.uniform(0.5, 3.0)
                else:
                    x += rng.uniform(3.0, 15.0)

        scene = cls(prims)
        scene.ground_rotation = Rg
        scene.road_half_width = road
        return scene


def _car(rng: np.random.Generator, L: float, W: float, xy: Any, yaw: float) -> list[Primitive]:
    """A parked car on flat ground: body, glazed cabin, two wheel axles."""
    hb0, hb1 = rng.uniform(0.25, 0.35), rng.uniform(0.85, 1.05)
    hc = rng.uniform(1.35, 1.6)
    paint = {"reflectivity": rng.uniform(0.1, 0.9), "dropout": rng.choice([0.0, 0.0, 0.2])}
    local = [
        box((0, 0, (hb0 + hb1) / 2), (L, W, hb1 - hb0), **paint),
        box((rng.uniform(-0.3, 0.1) * L, 0, (hb1 + hc) / 2), (L * rng.uniform(0.45, 0.6), W - 0.1, hc - hb1),
            dropout=0.5, reflectivity=0.2),  # windows: glass returns little
    ]
    rw = rng.uniform(0.3, 0.36)
    axle = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # local z -> y: axis across the car
    for sx in (-1, 1):
        local.append(cylinder((sx * (L / 2 - 0.8), 0, rw), rw, W - 0.05, R=axle, reflectivity=0.1))
    return _place(local, yaw, (xy[0], xy[1], 0.0))


def _rot_xyz(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    return yaw_rotation(yaw) @ Ry @ Rx


# --------------------------------------------------------------------------------------
# Sensors
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DepthCamera:
    """A Kinect-like structured-light depth camera (OpenCV axes: x right, y down, z forward).

    ``pixel_step``: each frame is rendered on every ``pixel_step``-th pixel of the image
    at a random sub-pixel offset (a speed/density trade-off; fusing many frames fills the
    image plane). Depth limits apply to z (the depth the sensor measures), not to range.
    """

    width: int = 640
    height: int = 480
    fx: float = 585.0
    fy: float = 585.0
    cx: float = 319.5
    cy: float = 239.5
    pixel_step: int = 10
    min_depth: float = 0.3
    max_depth: float = 4.0
    baseline: float = 0.075  # m, IR projector to camera, along +x
    noise_a: float = 0.0012  # sigma(z) = a + b (z - z0)^2 (Nguyen et al. 2012)
    noise_b: float = 0.0019
    noise_z0: float = 0.4
    dropout: float = 0.01  # random per-pixel loss
    grazing_deg: tuple[float, float] = (70.0, 87.0)  # loss ramps from 0 to 1 between these
    tile: int = 8  # lattice pixels per tile side (ray-casting culling)

    @property
    def lattice(self) -> tuple[int, int]:
        return self.height // self.pixel_step, self.width // self.pixel_step

    def depth_sigma(self, z: np.ndarray) -> np.ndarray:
        return self.noise_a + self.noise_b * (z - self.noise_z0) ** 2

    def scan_frames(self, scene: Scene, poses: np.ndarray, rng: np.random.Generator,
                    reference: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Back-projected points of frames at ``poses`` (F, 4, 4) world-from-camera.

        Returns (points (n, 3) float64 in the frame ``reference`` (world-from-reference,
        default: the world), frame index (n,)). All frames are cast in one batch.
        """
        poses = np.asarray(poses, np.float64).reshape(-1, 4, 4)
        F = len(poses)
        hl, wl = self.lattice
        n = hl * wl
        off = rng.uniform(0.0, self.pixel_step, (F, 2))  # sub-pixel lattice offsets (u, v)
        u = off[:, None, 0] + self.pixel_step * np.arange(wl)[None, :]  # (F, wl)
        v = off[:, None, 1] + self.pixel_step * np.arange(hl)[None, :]  # (F, hl)
        xr = np.broadcast_to(((u - self.cx) / self.fx)[:, None, :], (F, hl, wl))
        yr = np.broadcast_to(((v - self.cy) / self.fy)[:, :, None], (F, hl, wl))
        ray_c = np.stack([xr, yr, np.ones((F, hl, wl))], axis=-1).reshape(F, n, 3)  # z = 1
        unit_c = ray_c / np.linalg.norm(ray_c, axis=-1, keepdims=True)
        R = poses[:, :3, :3]
        dirs = _rotate_frames(R, unit_c)

        order, starts, counts = _grid_tiles(hl, wl, self.tile, self.tile)
        T = len(starts)
        dirs_t = dirs[:, order].reshape(F * n, 3)
        tile_origin = np.repeat(poses[:, :3, 3], T, axis=0)
        tile_start = (np.arange(F)[:, None] * n + starts[None, :]).reshape(-1)
        tile_count = np.tile(counts, F)
        hits = scene.caster.cast(tile_origin, dirs_t, tile_start, tile_count, rng,
                                 max_range=self.max_depth * 1.5)
        inv = np.empty_like(order)
        inv[order] = np.arange(n)
        t = hits.t.reshape(F, n)[:, inv]  # back to image order
        prim = hits.prim.reshape(F, n)[:, inv]
        cos_inc = hits.cos_incidence.reshape(F, n)[:, inv]

        z = t * unit_c[..., 2]  # true depth; inf where nothing was hit
        # projector shadow: along a row (an epipolar line), the projector sees a pixel at
        # column u - fx b / z; a pixel is shadowed when a pixel to its right maps at or
        # left of it there (the nearer surface blocks the projector's ray)
        w = (np.broadcast_to(u[:, None, :], (F, hl, wl)) - self.fx * self.baseline / z.reshape(F, hl, wl))
        right_min = np.minimum.accumulate(w[:, :, ::-1], axis=2)[:, :, ::-1]
        right_min = np.concatenate([right_min[:, :, 1:], np.full((F, hl, 1), np.inf)], axis=2)
        shadow = (right_min < w - 0.5).reshape(F, n)

        g0, g1 = np.cos(np.radians(self.grazing_deg[0])), np.cos(np.radians(self.grazing_deg[1]))
        p_loss = np.clip((g0 - cos_inc) / (g0 - g1), 0.0, 1.0)
        caster = scene.caster
        p_loss = 1.0 - (1.0 - p_loss) * (1.0 - self.dropout) * (1.0 - np.where(prim >= 0, caster.dropout[prim], 0.0))
        keep = (prim >= 0) & (z >= self.min_depth) & (z <= self.max_depth) & ~shadow
        keep &= rng.random((F, n)) >= p_loss
        zf = np.where(keep, z, self.min_depth)
        zn = zf + rng.standard_normal((F, n)) * self.depth_sigma(zf)
        keep &= (zn >= self.min_depth) & (zn <= self.max_depth)  # the sensor reports only in range
        # camera -> reference per frame, applied frame-wise (no per-point 3x3 gathers)
        rel = poses if reference is None else np.einsum("ij,fjk->fik", invert_transform(reference), poses)
        pts = _rotate_frames(rel[:, :3, :3], ray_c * zn[..., None]) + rel[:, None, :3, 3]
        fi = np.nonzero(keep)[0]
        return pts[keep], fi

    def scan(self, scene: Scene, pose: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One frame's points in the camera frame (n, 3) float64."""
        pose = np.asarray(pose, np.float64)
        return self.scan_frames(scene, pose[None], rng, reference=pose)[0]


@dataclass
class LidarScan:
    points: np.ndarray  # (n, 3) float64, sensor frame
    ring: np.ndarray  # (n,) laser index, 0 = top
    column: np.ndarray  # (n,) azimuth step


@dataclass(frozen=True)
class SpinningLidar:
    """A 64-beam spinning LiDAR (HDL-64E-like). Sensor frame: x forward, y left, z up.

    Return probability: p = 1 - exp(-rho sqrt(cos i) (range_ref / r)^2) (a link budget
    with a rough-surface incidence term), times the primitive's and a random dropout.
    The ego vehicle (``ego``: elliptic cylinders in the sensor frame, (centre, (radius x,
    radius y, half height))) blocks rays and its own returns are discarded, as KITTI's
    data has none. The default (a rounded roof 0.5 m below the sensor reaching 1.27 m
    ahead, 1.57 m behind and 1.05 m aside) puts the nearest ground points at 3.75-4 m
    beside the car, 4.4 m ahead and 5.3 m behind, as measured on KITTI 00 scans.
    """

    elevations_deg: tuple[float, ...] = tuple(HDL64E_ELEVATIONS_DEG.tolist())
    n_azimuth: int = 2000
    min_range: float = 1.0
    max_range: float = 100.0
    range_noise: float = 0.02
    dropout: float = 0.01
    range_ref: float = 120.0
    ego: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = (
        ((-0.15, 0.0, -1.0), (1.42, 1.05, 0.5)),
    )
    tile_rings: int = 8
    tile_columns: int = 32

    def ray_directions(self, azimuth0: float = 0.0) -> np.ndarray:
        """(64, n_azimuth, 3) unit directions, rows = lasers (top first)."""
        el = np.radians(np.asarray(self.elevations_deg))[:, None]
        az = azimuth0 + 2 * np.pi * np.arange(self.n_azimuth)[None, :] / self.n_azimuth
        return np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), axis=-1)

    def scan(self, scene: Scene, pose: np.ndarray, rng: np.random.Generator) -> LidarScan:
        """A sweep from ``pose`` (world-from-sensor); points in the sensor frame."""
        pose = np.asarray(pose, np.float64)
        n_el = len(self.elevations_deg)
        d_s = self.ray_directions(rng.uniform(0, 2 * np.pi / self.n_azimuth)).reshape(-1, 3)
        order, starts, counts = _grid_tiles(n_el, self.n_azimuth, self.tile_rings, self.tile_columns)
        d_w = np.einsum("ij,nj->ni", pose[:3, :3], d_s[order])
        hits = scene.caster.cast(np.repeat(pose[None, :3, 3], len(starts), 0), d_w, starts, counts, rng,
                                 max_range=self.max_range)
        inv = np.empty_like(order)
        inv[order] = np.arange(len(order))
        t, prim, cos_inc = hits.t[inv], hits.prim[inv], hits.cos_incidence[inv]
        # the ego vehicle blocks what is behind it
        for c, s in self.ego:
            n_r = len(d_s)
            te, _ = _intersect("cylinder", np.repeat(-np.asarray(c, np.float32)[:, None], n_r, 1),
                               np.ascontiguousarray(d_s.T, np.float32),
                               np.repeat(np.asarray(s, np.float32)[:, None], n_r, 1))
            t = np.where(te < t, np.inf, t)
        hit = np.isfinite(t) & (t >= self.min_range) & (t <= self.max_range)
        caster = scene.caster
        rho = np.where(prim >= 0, caster.reflectivity[prim], 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            strength = rho * np.sqrt(cos_inc) * (self.range_ref / t) ** 2
        p_keep = (1 - np.exp(-np.nan_to_num(strength))) * (1 - self.dropout)
        p_keep *= 1 - np.where(prim >= 0, caster.dropout[prim], 0.0)
        keep = hit & (rng.random(len(t)) < p_keep)
        idx = np.flatnonzero(keep)
        r = t[idx] + rng.standard_normal(len(idx)) * self.range_noise
        pts = d_s[idx] * r[:, None]
        ring, col = np.divmod(idx, self.n_azimuth)
        return LidarScan(pts, ring, col)


# --------------------------------------------------------------------------------------
# Pairs
# --------------------------------------------------------------------------------------


@dataclass
class SyntheticPair:
    """One registration pair with exact ground truth.

    ``source``/``target``: (n, 3)/(m, 3) float32 in their own sensor frames;
    ``T_target_source`` (4, 4) float64 maps source points into the target frame;
    ``overlap``: share of source points (voxelised at OVERLAP_VOXEL) with a target point
    within OVERLAP_DISTANCE after the ground truth; ``source_origin``/``target_origin``:
    sensor centres in their own frames (zeros: LiDAR centre, fragment's first camera).
    ``info``: generation details (poses, frame gap, attempts, counts), for diagnostics.
    """

    source: np.ndarray
    target: np.ndarray
    T_target_source: np.ndarray
    overlap: float
    profile: Profile
    seed: int
    source_origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    target_origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    info: dict[str, Any] = field(default_factory=dict)


def overlap_ratio(source: np.ndarray, target: np.ndarray, T_target_source: np.ndarray, profile: str) -> float:
    """Share of the voxelised source within the profile's distance of the voxelised target."""
    vs = OVERLAP_VOXEL[profile]
    src, _ = voxel_downsample(source, vs)
    tgt, _ = voxel_downsample(target, vs)
    return _overlap_voxels(src, tgt, T_target_source, profile)


def _overlap_voxels(src: np.ndarray, tgt: np.ndarray, T_target_source: np.ndarray, profile: str) -> float:
    if len(src) == 0 or len(tgt) == 0:
        return 0.0
    d, _ = cKDTree(tgt).query(_apply(T_target_source, src), k=1,
                              distance_upper_bound=OVERLAP_DISTANCE[profile] * 1.01)
    return float(np.mean(d <= OVERLAP_DISTANCE[profile]))


def _rng(seed: int, *stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, *stream]))


def _camera_rotation(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """World-from-camera rotations (OpenCV axes) looking along yaw/pitch (world z up)."""
    f = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], -1)
    r = np.stack([np.sin(yaw), -np.cos(yaw), np.zeros_like(yaw)], -1)
    dn = np.cross(f, r)
    c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
    r, dn = c * r + s * dn, -s * r + c * dn  # roll about the optical axis
    return np.stack([r, dn, f], axis=-1)


def _wave(rng: np.random.Generator, t: np.ndarray, f_lo: float, f_hi: float) -> np.ndarray:
    """sin(2 pi f t + phase), f uniform in [f_lo, f_hi] Hz, random phase."""
    return np.sin(2 * np.pi * rng.uniform(f_lo, f_hi) * t + rng.uniform(0, 2 * np.pi))


def _hand_held_trajectory(rng: np.random.Generator, scene: IndoorScene, n: int, fps: float) -> np.ndarray:
    """Smooth world-from-camera poses (n, 4, 4): a slow wander through the room's free
    region (sums of low-frequency sines squashed by tanh), turning at 6-26 deg/s, looking
    slightly down, small roll."""
    t = np.arange(n) / fps
    half = scene.free_half
    pos = np.zeros((n, 3))
    for axis in range(2):
        raw = np.zeros(n)
        for _ in range(2):
            raw += rng.uniform(0.3, 1.0) * half[axis] * _wave(rng, t, 0.015, 0.06)
        raw += rng.uniform(-0.6, 0.6) * half[axis]
        pos[:, axis] = half[axis] * np.tanh(raw / half[axis])
    pos[:, 2] = rng.uniform(1.2, 1.7) + 0.1 * _wave(rng, t, 0.05, 0.2)
    rate = rng.uniform(0.1, 0.45) * rng.choice([-1.0, 1.0])
    yaw = rng.uniform(0, 2 * np.pi) + rate * t + rng.uniform(0.1, 0.7) * _wave(rng, t, 0.03, 0.12)
    pitch = -rng.uniform(0.12, 0.55) + 0.12 * _wave(rng, t, 0.05, 0.2)
    roll = rng.normal(0, 0.05) + 0.04 * _wave(rng, t, 0.05, 0.2)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = _camera_rotation(yaw, pitch, roll)
    poses[:, :3, 3] = pos
    return poses


def _frame_visibility(points_w: np.ndarray, poses: np.ndarray, cam: DepthCamera) -> np.ndarray:
    """Cheap overlap proxy, (F, n) bool: which points each frame sees (inside the image and
    depth range, and not behind other points of the set there: coarse z-buffer)."""
    gw, gh = 32, 24
    out = np.zeros((len(poses), len(points_w)), bool)
    for f, P in enumerate(poses):
        pc = np.einsum("nj,ji->ni", points_w - P[:3, 3], P[:3, :3])
        z = pc[:, 2]
        ok = (z > cam.min_depth) & (z < cam.max_depth)
        with np.errstate(divide="ignore", invalid="ignore"):
            u = cam.fx * pc[:, 0] / z + cam.cx
            v = cam.fy * pc[:, 1] / z + cam.cy
        ok &= (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        cell = (np.clip(np.nan_to_num(v) * gh / cam.height, 0, gh - 1).astype(np.int64) * gw
                + np.clip(np.nan_to_num(u) * gw / cam.width, 0, gw - 1).astype(np.int64))
        zb = np.full(gw * gh, np.inf)
        np.minimum.at(zb, cell[ok], z[ok])
        out[f] = ok & (z <= zb[cell] + 0.15 + 0.05 * z)
    return out


def _fragment(scene: Scene, cam: DepthCamera, poses: np.ndarray, rng: np.random.Generator,
              voxel: float) -> np.ndarray:
    """Fuse frames into a fragment in the first camera's frame (voxel centroids, float32)."""
    pc, _ = cam.scan_frames(scene, poses, rng, reference=poses[0])
    frag, _ = voxel_downsample(pc, voxel)
    return frag


def make_indoor_pair(
    seed: int,
    *,
    min_overlap: float = 0.1,
    max_overlap: float = 0.9,
    frames_per_fragment: int = 50,
    fps: float = 30.0,
    voxel_size: float = 0.015,
    camera: DepthCamera | None = None,
    max_gap_s: float = 20.0,
    min_points: int = 2000,
    max_attempts: int = 16,
) -> SyntheticPair:
    """Two fragments of one hand-held scan of a random room.

    The source is fragment A (frames 0..F-1 of the trajectory), the target fragment B
    (frames g..g+F-1). A target overlap is drawn uniformly in [min_overlap,
    max_overlap] (once per seed); the gap g is picked by a cheap proxy (the share of
    2000 of A's 5 cm voxels that B's cameras see, every ``F // 8``-th frame, coarse
    z-buffer), B is rendered and the true overlap measured; if it falls outside the
    range, another gap is tried (correcting the proxy by the error seen), then a new
    trajectory, then a new room. ``min_points`` = fewest 5 cm voxels a fragment must
    have. Deterministic by seed.
    """
    if not 0.0 <= min_overlap < max_overlap <= 1.0:
        raise ValueError("need 0 <= min_overlap < max_overlap <= 1")
    cam = camera or DepthCamera()
    F = int(frames_per_fragment)
    n_total = F + int(max_gap_s * fps)
    attempts = 0
    # one target per seed, kept across retries: redrawing it on failure would bias the
    # overlaps toward what easy trajectories reach
    target = _rng(seed, 0).uniform(min_overlap, max_overlap)
    for scene_try in range(max_attempts):
        scene_key = [int(seed), 1, scene_try]
        scene = IndoorScene.random(_rng(*scene_key))
        for traj_try in range(3):
            rng = _rng(seed, 2, scene_try, traj_try)
            poses = _hand_held_trajectory(rng, scene, n_total, fps)
            if np.any(scene.inside(poses[:, :3, 3], margin=0.25, skip_labels=("room",))):
                continue  # the camera would pass through furniture
            frag_a = _fragment(scene, cam, poses[:F], rng, voxel_size)
            a5, _ = voxel_downsample(frag_a, OVERLAP_VOXEL["indoor"])
            if len(a5) < min_points:
                continue
            a5w = _apply(poses[0], a5)
            probe = a5w[rng.choice(len(a5w), min(2000, len(a5w)), replace=False)]
            # proxy overlap for gaps on a grid of `stride` frames: fragment B starting at
            # gap g sees what the grid frames g, g + stride, ... < g + F see
            stride = max(F // 8, 1)
            window = -(-F // stride)
            vis = _frame_visibility(probe, poses[::stride], cam)
            seen = np.lib.stride_tricks.sliding_window_view(vis, window, axis=0).any(axis=-1)
            gaps = stride * np.arange(len(seen))
            ok_gap = (gaps >= 1) & (gaps + F <= n_total)
            gaps, proxy = gaps[ok_gap], seen[ok_gap].mean(axis=1)
            correction = 0.0
            tried: set[int] = set()
            for _ in range(4):
                attempts += 1
                score = np.abs(proxy + correction - target)
                score[list(tried)] = np.inf
                k = int(np.argmin(score))
                if not np.isfinite(score[k]):
                    break
                tried.add(k)
                g = int(gaps[k])
                frag_b = _fragment(scene, cam, poses[g:g + F], rng, voxel_size)
                T = compose(invert_transform(poses[g]), poses[0])
                b5, _ = voxel_downsample(frag_b, OVERLAP_VOXEL["indoor"])
                ov = _overlap_voxels(a5, b5, T, "indoor")
                if min_overlap <= ov <= max_overlap and len(b5) >= min_points:
                    return SyntheticPair(
                        frag_a, frag_b, T, ov, "indoor", int(seed),
                        info={
                            "scene_key": scene_key, "gap_frames": g, "frames_per_fragment": F,
                            "target_overlap": float(target),
                            "proxy_overlap": float(proxy[k]), "attempts": attempts, "scene_try": scene_try,
                            "room": scene.room.tolist(), "n_primitives": len(scene.primitives),
                            "P_world_source": poses[0].tolist(), "P_world_target": poses[g].tolist(),
                            "voxel_size": voxel_size,
                        },
                    )
                if len(b5) >= min_points:  # the proxy's error where it was last checked
                    correction = float(np.clip(ov - proxy[k], -0.5, 0.5))
    raise RuntimeError(f"no indoor pair within overlap [{min_overlap}, {max_overlap}] for seed {seed}")


def _vehicle_pose(scene: OutdoorScene, x: float, y: float, yaw: float, rng: np.random.Generator,
                  height: float) -> np.ndarray:
    """World-from-sensor: on the sloped ground at (x, y), heading ``yaw`` in the street,
    ``height`` above the ground, small suspension pitch/roll."""
    Rg = scene.ground_rotation
    n = Rg[:, 2]
    # a point on the plane above (x, y) of the flat street frame
    p_ground = np.array([x, y, -(n[0] * x + n[1] * y) / n[2]])
    R = Rg @ _rot_xyz(rng.normal(0, 0.004), rng.normal(0, 0.004), yaw)
    return make_transform(R, p_ground + height * n)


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
        rng = _rng(*scene_key)  # builds the scene first, then draws the poses and the scans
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
        P0 = _vehicle_pose(scene, x0, y0, yaw0, rng, sensor_height)
        P1 = _vehicle_pose(scene, x1, y1, yaw1, rng, sensor_height)
        d_true = float(np.linalg.norm(P1[:3, 3] - P0[:3, 3]))
        if not (min_distance <= d_true <= max_distance):
            continue
        # the ego vehicle (corners and centre of a 4.5 x 1.8 m body) must not stand in anything
        body = np.array([[sx * 2.25, sy * 0.9, -1.0] for sx in (-1, 0, 1) for sy in (-1, 0, 1)])
        if any(np.any(scene.inside(_apply(P, body), 0.1, ("ground",))) for P in (P0, P1)):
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


def rebuild_scene(pair: SyntheticPair) -> Scene:
    """The scene a pair was scanned in, rebuilt from its seed stream (``info["scene_key"]``);
    with ``info["P_world_source"]`` / ``["P_world_target"]`` it allows exact checks and
    pictures."""
    key = pair.info["scene_key"]
    if pair.profile == "indoor":
        return IndoorScene.random(_rng(*key))
    return OutdoorScene.random(_rng(*key))


def make_pair(profile: str, seed: int, **options: Any) -> SyntheticPair:
    """``make_indoor_pair`` or ``make_outdoor_pair`` by profile name."""
    if profile == "indoor":
        return make_indoor_pair(seed, **options)
    if profile == "outdoor":
        return make_outdoor_pair(seed, **options)
    raise ValueError(f"unknown profile {profile!r}; expected 'indoor' or 'outdoor'")
