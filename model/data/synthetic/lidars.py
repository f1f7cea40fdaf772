"""Simulated LiDARs (numpy only). Sensor frame: x forward, y left, z up.

``SpinningLidar``: a ring of lasers at fixed elevations swept through 360 deg of azimuth
(HDL-64E by default; HDL-32E, OS1-64, Pandar40, VLP-16 and OS0-128 elevation tables
below). Simulated: exact ring structure, occlusion, the shadow of the ego vehicle's roof
(as in KITTI; none when hand-held), range noise, return probability from a simple link
budget (reflectivity, incidence, 1/r^2: the ground at grazing incidence thins out beyond
about 30 m), glass returning little, foliage that lets rays through or returns from
inside the crown, random dropouts. Simplified: no motion distortion within a sweep
(ground truth stays exact), no per-laser origin offsets, no intensity, no moving objects.

The same return model serves the non-spinning sensors (``livox``: a forward-looking
non-repetitive pattern; ``terrestrial``: a tripod laser scanner); ``cast_returns`` is the
shared part.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.data.synthetic.raycast import Scene, grid_tiles, intersect

#: Velodyne HDL-64E S2 elevations (datasheet: 26.8 deg vertical FOV, +2 to -24.8 deg):
#: upper block of 32 lasers at 1/3 deg spacing, lower block of 32 at about 1/2 deg.
HDL64E_ELEVATIONS_DEG = np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.8, 32)])
#: Velodyne HDL-32E: 32 lasers, +10.67 to -30.67 deg, 1.33 deg apart.
HDL32E_ELEVATIONS_DEG = np.linspace(10.67, -30.67, 32)
#: Ouster OS1-64 (uniform beam spacing): 64 beams over +-22.5 deg.
OS1_64_ELEVATIONS_DEG = np.linspace(22.5, -22.5, 64)
#: Hesai Pandar40P-like: +15 to -25 deg, dense (1/3 deg) between +2 and -6 deg, 1 deg and
#: coarser outside.
PANDAR40_ELEVATIONS_DEG = np.concatenate(
    [
        [15.0, 11.0, 8.0, 5.0, 3.0, 2.0],
        np.linspace(1.67, -6.0, 24),
        [-7.0, -8.0, -9.0, -10.0, -11.0, -12.0, -13.0, -14.0, -19.0, -25.0],
    ]
)
#: Velodyne VLP-16: 16 lasers over +-15 deg, 2 deg apart.
VLP16_ELEVATIONS_DEG = np.linspace(15.0, -15.0, 16)
#: Ouster OS0-128 (uniform): 128 beams over +-45 deg.
OS0_128_ELEVATIONS_DEG = np.linspace(45.0, -45.0, 128)

#: Ego vehicle of KITTI's car: a rounded roof 0.5 m below the sensor (see SpinningLidar).
KITTI_EGO = (((-0.15, 0.0, -1.0), (1.42, 1.05, 0.5)),)


@dataclass
class LidarScan:
    """Points of one scan in the sensor frame (n, 3) float64, with the laser index (ring,
    0 = top; 0 for sensors without rings) and the azimuth step or pattern index (column)."""

    points: np.ndarray
    ring: np.ndarray
    column: np.ndarray


def cast_returns(
    scene: Scene,
    pose: np.ndarray,
    d_s: np.ndarray,
    order: np.ndarray,
    starts: np.ndarray,
    counts: np.ndarray,
    rng: np.random.Generator,
    *,
    min_range: float,
    max_range: float,
    range_noise: float,
    dropout: float,
    range_ref: float,
    ego: tuple = (),
    ego_rotation: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Returns of rays ``d_s`` (N, 3) (unit, sensor frame) cast from ``pose``.

    ``order`` puts the rays in tile order, ``starts``/``counts`` delimit the tiles (see
    ``RayCaster.cast``). Return probability p = 1 - exp(-rho sqrt(cos i) (range_ref /
    r)^2) (a link budget with a rough-surface incidence term), times the primitive's and
    a random dropout; ranges get Gaussian noise. ``ego``: elliptic cylinders ((centre,
    (radius x, radius y, half height))) in the vehicle frame, whose rotation in the sensor
    frame is ``ego_rotation`` (sensor-from-vehicle, default identity): they block rays and
    return nothing.

    Returns (indices of the returning rays into ``d_s``, their noisy ranges).
    """
    pose = np.asarray(pose, np.float64)
    d_w = np.einsum("ij,nj->ni", pose[:3, :3], d_s[order])
    hits = scene.caster.cast(
        np.repeat(pose[None, :3, 3], len(starts), 0), d_w, starts, counts, rng, max_range=max_range
    )
    inv = np.empty_like(order)
    inv[order] = np.arange(len(order))
    t, prim, cos_inc = hits.t[inv], hits.prim[inv], hits.cos_incidence[inv]
    if ego:
        d_v = d_s if ego_rotation is None else d_s @ np.asarray(ego_rotation, np.float64)  # R^T d
        n_r = len(d_s)
        dv32 = np.ascontiguousarray(d_v.T, np.float32)
        for c, s in ego:
            te, _ = intersect(
                "cylinder",
                np.repeat(-np.asarray(c, np.float32)[:, None], n_r, 1),
                dv32,
                np.repeat(np.asarray(s, np.float32)[:, None], n_r, 1),
            )
            t = np.where(te < t, np.inf, t)
    hit = np.isfinite(t) & (t >= min_range) & (t <= max_range)
    caster = scene.caster
    rho = np.where(prim >= 0, caster.reflectivity[prim], 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        strength = rho * np.sqrt(cos_inc) * (range_ref / t) ** 2
    p_keep = (1 - np.exp(-np.nan_to_num(strength))) * (1 - dropout)
    p_keep *= 1 - np.where(prim >= 0, caster.dropout[prim], 0.0)
    keep = hit & (rng.random(len(t)) < p_keep)
    idx = np.flatnonzero(keep)
    r = t[idx] + rng.standard_normal(len(idx)) * range_noise
    return idx, r


@dataclass(frozen=True)
class SpinningLidar:
    """A spinning multi-beam LiDAR (HDL-64E-like by default). Sensor frame: x forward,
    y left, z up.

    The ego vehicle (``ego``: elliptic cylinders in the vehicle frame, (centre, (radius x,
    radius y, half height)); ``()`` when hand-held) blocks rays and its own returns are
    discarded, as KITTI's data has none. The default (a rounded roof 0.5 m below the
    sensor reaching 1.27 m ahead, 1.57 m behind and 1.05 m aside) puts the nearest ground
    points at 3.75-4 m beside the car, 4.4 m ahead and 5.3 m behind, as measured on KITTI
    00 scans.
    """

    elevations_deg: tuple[float, ...] = tuple(HDL64E_ELEVATIONS_DEG.tolist())
    n_azimuth: int = 2000
    min_range: float = 1.0
    max_range: float = 100.0
    range_noise: float = 0.02
    dropout: float = 0.01
    range_ref: float = 120.0
    ego: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = KITTI_EGO
    tile_rings: int = 8
    tile_columns: int = 32

    def ray_directions(self, azimuth0: float = 0.0) -> np.ndarray:
        """(n_lasers, n_azimuth, 3) unit directions, rows = lasers (top first)."""
        el = np.radians(np.asarray(self.elevations_deg))[:, None]
        az = azimuth0 + 2 * np.pi * np.arange(self.n_azimuth)[None, :] / self.n_azimuth
        return np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), axis=-1)

    def scan(
        self, scene: Scene, pose: np.ndarray, rng: np.random.Generator, ego_rotation: np.ndarray | None = None
    ) -> LidarScan:
        """A sweep from ``pose`` (world-from-sensor); points in the sensor frame.
        ``ego_rotation``: sensor-from-vehicle rotation of a tilted mount (default level)."""
        n_el = len(self.elevations_deg)
        d_s = self.ray_directions(rng.uniform(0, 2 * np.pi / self.n_azimuth)).reshape(-1, 3)
        order, starts, counts = grid_tiles(n_el, self.n_azimuth, self.tile_rings, self.tile_columns)
        idx, r = cast_returns(
            scene,
            pose,
            d_s,
            order,
            starts,
            counts,
            rng,
            min_range=self.min_range,
            max_range=self.max_range,
            range_noise=self.range_noise,
            dropout=self.dropout,
            range_ref=self.range_ref,
            ego=self.ego,
            ego_rotation=ego_rotation,
        )
        ring, col = np.divmod(idx, self.n_azimuth)
        return LidarScan(d_s[idx] * r[:, None], ring, col)
