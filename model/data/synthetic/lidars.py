"""Simulated LiDARs (numpy only). Sensor frame: x forward, y left, z up.

``SpinningLidar`` (HDL-64E-like by default: 64 lasers at the datasheet's elevations,
+2 to -24.8 deg, two blocks of 1/3 and about 1/2 deg spacing; ``n_azimuth`` = 2000 steps;
range 100 m). Simulated: exact ring structure, occlusion, the shadow of the ego vehicle's
roof (as in KITTI), range noise, return probability from a simple link budget
(reflectivity, incidence, 1/r^2: the ground at grazing incidence thins out beyond about
30 m), glass returning little, foliage that lets rays through or returns from inside the
crown, random dropouts. Simplified: no motion distortion within a sweep (ground truth
stays exact), no per-laser origin offsets, no intensity, no moving objects.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.data.synthetic.raycast import Scene, grid_tiles, intersect


#: Velodyne HDL-64E S2 elevations (datasheet: 26.8 deg vertical FOV, +2 to -24.8 deg):
#: upper block of 32 lasers at 1/3 deg spacing, lower block of 32 at about 1/2 deg.
HDL64E_ELEVATIONS_DEG = np.concatenate(
    [np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.8, 32)]
)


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
        order, starts, counts = grid_tiles(n_el, self.n_azimuth, self.tile_rings, self.tile_columns)
        d_w = np.einsum("ij,nj->ni", pose[:3, :3], d_s[order])
        hits = scene.caster.cast(np.repeat(pose[None, :3, 3], len(starts), 0), d_w, starts, counts, rng,
                                 max_range=self.max_range)
        inv = np.empty_like(order)
        inv[order] = np.arange(len(order))
        t, prim, cos_inc = hits.t[inv], hits.prim[inv], hits.cos_incidence[inv]
        # the ego vehicle blocks what is behind it
        for c, s in self.ego:
            n_r = len(d_s)
            te, _ = intersect("cylinder", np.repeat(-np.asarray(c, np.float32)[:, None], n_r, 1),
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
