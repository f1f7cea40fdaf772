"""A simulated terrestrial laser scanner (TLS) on a tripod (numpy only). Sensor frame:
z up (the scanner levels itself), x = azimuth 0.

Scans 360 deg of azimuth and ``min_elevation_deg``..``max_elevation_deg`` of elevation
(default -60..+90: the tripod hides the cone below) on a grid of ``step_deg``. Real
scanners sample far finer (a few mm at 10 m); here the step is coarse, since everything is
voxelised at 5 cm afterwards, and columns are thinned toward the zenith (a column is
kept every round(1 / cos(elevation))-th step) so that rays spread evenly over the sphere
instead of bunching at the pole. Range noise is millimetric; returns follow the LiDAR
link budget (``lidars.cast_returns``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.data.synthetic.lidars import LidarScan, cast_returns
from model.data.synthetic.raycast import Scene, group_tiles


@dataclass(frozen=True)
class TerrestrialScanner:
    """A tripod laser scanner (FARO / Leica-like); see the module docstring."""

    step_deg: float = 0.6
    min_elevation_deg: float = -60.0
    max_elevation_deg: float = 90.0
    min_range: float = 0.6
    max_range: float = 120.0
    range_noise: float = 0.002
    dropout: float = 0.005
    range_ref: float = 80.0
    tile_deg: float = 6.0

    def ray_directions(self, azimuth0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(unit directions (n, 3), tile id (n,)): the thinned elevation x azimuth grid."""
        n_az = int(round(360.0 / self.step_deg))
        el = np.radians(np.arange(self.min_elevation_deg, self.max_elevation_deg + 1e-9, self.step_deg))
        keep_every = np.maximum(np.round(1.0 / np.maximum(np.cos(el), 1e-3)), 1).astype(np.int64)
        cols = np.arange(n_az)
        rows, cs = [], []
        for i, k in enumerate(keep_every):
            c = cols[cols % k == 0] if k < n_az else cols[:1]
            rows.append(np.full(len(c), i))
            cs.append(c)
        r, c = np.concatenate(rows), np.concatenate(cs)
        e = el[r]
        a = azimuth0 + 2 * np.pi * c / n_az
        d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1)
        per = max(int(round(self.tile_deg / self.step_deg)), 1)
        n_tc = -(-n_az // per)
        tile = (r // per) * n_tc + c // per
        return d, tile

    def scan(
        self, scene: Scene, pose: np.ndarray, rng: np.random.Generator, ego_rotation: np.ndarray | None = None
    ) -> LidarScan:
        """A full-dome scan from ``pose`` (world-from-sensor); points in the sensor frame.
        ``ego_rotation`` is accepted for the LiDAR interface and ignored (no vehicle)."""
        d_s, tile = self.ray_directions(rng.uniform(0, np.radians(self.step_deg)))
        order, starts, counts = group_tiles(tile)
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
        )
        return LidarScan(d_s[idx] * r[:, None], np.zeros(len(idx), np.int64), idx)
