"""Batched nearest-hit ray casting against analytic primitives, and the static ``Scene``.

Primitives are boxes (slab test), elliptic cylinders (quadratic + caps), ellipsoids
(quadratic) in their local frames and infinite planes. Rays are grouped into small tiles
that share an origin; each primitive's bounding sphere is tested against each tile's cone
once, and only the surviving (ray, primitive) pairs are intersected, all at once per
primitive kind, the nearest hit per ray taken with ``np.minimum.at``. No Python loop over
rays or primitives (loops run over the four kinds and memory chunks only).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from model.data.synthetic.primitives import KINDS, Primitive

_T_EPS = 1e-4  # m; hits closer than this along a ray are ignored (self-intersection)
_MAX_PAIRS_PER_CHUNK = 131_072  # bounds the temporaries of one batched intersection


@dataclass
class Hits:
    """Nearest hit per ray: ``t`` (inf where none), primitive index (-1 where none),
    unit normal in the world (facing the ray) and |cos| of the incidence angle."""

    t: np.ndarray
    prim: np.ndarray
    normal: np.ndarray
    cos_incidence: np.ndarray


def intersect(kind: str, o: np.ndarray, d: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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
        self.kind_of = np.array([KINDS.index(p.kind) for p in self.primitives], np.int64).reshape(n)
        self.center = np.array([p.center for p in self.primitives], np.float64).reshape(n, 3)
        self.rotation = np.array([p.rotation for p in self.primitives], np.float64).reshape(n, 3, 3)
        self.size = np.array([p.size for p in self.primitives], np.float64).reshape(n, 3)
        self.radius = np.array([p.bounding_radius() for p in self.primitives], np.float64).reshape(n)
        self._bounded = np.flatnonzero(self.kind_of != KINDS.index("plane"))
        self._planes = np.flatnonzero(self.kind_of == KINDS.index("plane"))
        # float32 per-primitive rows for the batched kernels: R_ij in row 3 i + j, then the
        # half sizes (12, P)
        self._rs32 = np.concatenate([self.rotation.reshape(n, 9).T, self.size.T], axis=0).astype(np.float32)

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
                sel = self.kind_of[cand_prim] == KINDS.index(kind)
                if np.any(sel):
                    self._cast_kind(
                        kind, cand_tile[sel], cand_prim[sel], tile_origin, d32, tile_start, tile_count, state, rng
                    )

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
            t, t_exit = intersect(kind, o, d, s)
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
            best_n[:, wr] = [
                Rw[3 * i] * n_loc[0] + Rw[3 * i + 1] * n_loc[1] + Rw[3 * i + 2] * n_loc[2] for i in range(3)
            ]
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
            n = np.stack(
                [np.where(cap, 0, qx / s[0]), np.where(cap, 0, qy / s[1]), np.where(cap, np.sign(x[2]), 0)]
            ).astype(np.float32)
        else:  # ellipsoid: gradient of sum (x / s)^2
            n = x / (s * s)
        return n / np.maximum(np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]), np.float32(1e-12))


def group_tiles(tile: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For rays labelled by tile id (n,): a permutation putting them in tile order, and per
    non-empty tile its start and count in that order (``RayCaster.cast``'s layout)."""
    order = np.argsort(tile, kind="stable")
    counts = np.bincount(tile)
    counts = counts[counts > 0]
    starts = np.cumsum(counts) - counts
    return order, starts, counts


def grid_tiles(rows: int, cols: int, tile_rows: int, tile_cols: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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
