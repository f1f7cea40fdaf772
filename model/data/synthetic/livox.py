"""A simulated Livox-like solid-state LiDAR (numpy only). Sensor frame: x forward, y left,
z up.

Forward-looking, with a circular field of view (``fov_deg`` across, about 70 deg) that a
non-repetitive pattern fills more and more the longer a scan integrates (drawn uniformly
in ``integration_s``, 0.1-0.5 s, at ``rate_hz`` points per second):

- ``rosette``: two Risley prisms turning at different rates (``prism_hz``, opposite
  senses) deflect the beam by delta (cos w1 t, sin w1 t) + delta (cos w2 t, sin w2 t),
  delta = fov / 4, which traces the rosette of the Livox Mid series, densest at the
  centre;
- ``random``: directions uniform over the disc.

Rays are grouped into tiles of ``tile_deg`` on the pattern's angular plane (directions that
lie close together share a tile), so that ray-casting culling works as for grid sensors.
Returns follow the LiDAR link budget (``lidars.cast_returns``); no ego vehicle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.data.synthetic.lidars import LidarScan, cast_returns
from model.data.synthetic.raycast import Scene, group_tiles


@dataclass(frozen=True)
class LivoxLidar:
    """A non-repetitive forward-looking LiDAR; see the module docstring."""

    fov_deg: float = 70.4
    pattern: str = "rosette"
    rate_hz: float = 200_000.0
    integration_s: tuple[float, float] = (0.1, 0.5)
    prism_hz: tuple[float, float] = (121.6, -77.7)
    min_range: float = 1.0
    max_range: float = 200.0
    range_noise: float = 0.02
    dropout: float = 0.01
    range_ref: float = 150.0
    tile_deg: float = 3.0

    def pattern_angles(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """(n, 2) angular offsets (rad) from the forward axis, inside the circular field."""
        half = np.radians(self.fov_deg) / 2
        if self.pattern == "rosette":
            t = np.arange(n) / self.rate_hz + rng.uniform(0, 1.0)  # a random phase of the prisms
            w1, w2 = 2 * np.pi * np.asarray(self.prism_hz)
            delta = half / 2
            return delta * np.stack([np.cos(w1 * t) + np.cos(w2 * t), np.sin(w1 * t) + np.sin(w2 * t)], axis=-1)
        if self.pattern == "random":
            r = half * np.sqrt(rng.random(n))
            phi = rng.uniform(0, 2 * np.pi, n)
            return np.stack([r * np.cos(phi), r * np.sin(phi)], axis=-1)
        raise ValueError(f"unknown pattern {self.pattern!r}; expected 'rosette' or 'random'")

    def ray_directions(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """(unit directions (n, 3), tile id (n,)) of one scan's pattern."""
        n = int(self.rate_hz * rng.uniform(*self.integration_s))
        a = self.pattern_angles(rng, n)
        rho = np.hypot(a[:, 0], a[:, 1])
        psi = np.arctan2(a[:, 1], a[:, 0])
        d = np.stack([np.cos(rho), np.sin(rho) * np.cos(psi), np.sin(rho) * np.sin(psi)], axis=-1)
        step = np.radians(self.tile_deg)
        half = np.radians(self.fov_deg) / 2
        cells = int(np.ceil(2 * half / step)) + 1
        ij = np.clip(((a + half) / step).astype(np.int64), 0, cells - 1)
        return d, ij[:, 0] * cells + ij[:, 1]

    def scan(
        self, scene: Scene, pose: np.ndarray, rng: np.random.Generator, ego_rotation: np.ndarray | None = None
    ) -> LidarScan:
        """A scan from ``pose`` (world-from-sensor); points in the sensor frame.
        ``ego_rotation`` is accepted for the LiDAR interface and ignored (no vehicle in view)."""
        d_s, tile = self.ray_directions(rng)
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
