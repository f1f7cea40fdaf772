"""Simulated depth cameras (numpy only).

``DepthCamera``: Kinect-like structured light, pinhole 640x480, fx = fy = 585, depth
0.3-4 m. Simulated: per-pixel depth noise along the ray growing with depth (Kinect model
of Nguyen et al. 2012, sigma = 0.0012 + 0.0019 (z - 0.4)^2 m); the projector shadow (the
IR projector sits ``baseline`` = 7.5 cm beside the camera: surface points that the
projector cannot see get no depth, which cuts the band beside every depth edge that real
Kinect images show); dropouts at grazing incidence (beyond about 70 deg), on dark /
glass / screen surfaces (per-primitive ``dropout``), and at random; the depth range.
Density varies with range because rays spread with depth. Simplified: each frame is
rendered on a regular lattice of every ``pixel_step``-th pixel (default 10, 64 x 48 rays)
at a random sub-pixel offset, so that many fused frames together sample the
full-resolution image plane at a fraction of the cost. No disparity quantisation, lateral
noise, motion blur or camera pose drift: ground truth is exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.data.synthetic.primitives import rotate_frames
from model.data.synthetic.raycast import Scene, grid_tiles
from model.geometry.transforms import invert_transform


@dataclass(frozen=True)
class DepthCamera:
    """A depth camera, Kinect-like structured light by default (OpenCV axes: x right,
    y down, z forward).

    ``pixel_step``: each frame is rendered on every ``pixel_step``-th pixel of the image
    at a random sub-pixel offset (a speed/density trade-off; fusing many frames fills the
    image plane). Depth limits apply to z (the depth the sensor measures), not to range.
    Noise along the ray: sigma(z) = a + b (z - z0)^2 + c z (structured light and active
    stereo: quadratic; time of flight: linear). ``baseline`` = 0 means no projector
    shadow (time of flight: the illumination sits at the lens). ``flying_pixels``: the
    share of lattice pixels beside a depth jump of more than ``flying_jump`` m (to a
    lattice neighbour) that report a depth between the two surfaces, as time-of-flight
    pixels that integrate both do; 0 = none.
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
    noise_c: float = 0.0
    dropout: float = 0.01  # random per-pixel loss
    grazing_deg: tuple[float, float] = (70.0, 87.0)  # loss ramps from 0 to 1 between these
    tile: int = 8  # lattice pixels per tile side (ray-casting culling)
    flying_pixels: float = 0.0
    flying_jump: float = 0.1

    @property
    def lattice(self) -> tuple[int, int]:
        return self.height // self.pixel_step, self.width // self.pixel_step

    def depth_sigma(self, z: np.ndarray) -> np.ndarray:
        return self.noise_a + self.noise_b * (z - self.noise_z0) ** 2 + self.noise_c * z

    def scan_frames(
        self, scene: Scene, poses: np.ndarray, rng: np.random.Generator, reference: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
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
        dirs = rotate_frames(R, unit_c)

        order, starts, counts = grid_tiles(hl, wl, self.tile, self.tile)
        T = len(starts)
        dirs_t = dirs[:, order].reshape(F * n, 3)
        tile_origin = np.repeat(poses[:, :3, 3], T, axis=0)
        tile_start = (np.arange(F)[:, None] * n + starts[None, :]).reshape(-1)
        tile_count = np.tile(counts, F)
        hits = scene.caster.cast(tile_origin, dirs_t, tile_start, tile_count, rng, max_range=self.max_depth * 1.5)
        inv = np.empty_like(order)
        inv[order] = np.arange(n)
        t = hits.t.reshape(F, n)[:, inv]  # back to image order
        prim = hits.prim.reshape(F, n)[:, inv]
        cos_inc = hits.cos_incidence.reshape(F, n)[:, inv]

        z = t * unit_c[..., 2]  # true depth; inf where nothing was hit
        # projector shadow: along a row (an epipolar line), the projector sees a pixel at
        # column u - fx b / z; a pixel is shadowed when a pixel to its right maps at or
        # left of it there (the nearer surface blocks the projector's ray)
        w = np.broadcast_to(u[:, None, :], (F, hl, wl)) - self.fx * self.baseline / z.reshape(F, hl, wl)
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
        if self.flying_pixels > 0:
            zn = self._flying(np.where(prim >= 0, z, np.inf).reshape(F, hl, wl), zn, rng)
        keep &= (zn >= self.min_depth) & (zn <= self.max_depth)  # the sensor reports only in range
        # camera -> reference per frame, applied frame-wise (no per-point 3x3 gathers)
        rel = poses if reference is None else np.einsum("ij,fjk->fik", invert_transform(reference), poses)
        pts = rotate_frames(rel[:, :3, :3], ray_c * zn[..., None]) + rel[:, None, :3, 3]
        fi = np.nonzero(keep)[0]
        return pts[keep], fi

    def _flying(self, zg: np.ndarray, zn: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Depths ``zn`` (F, n) with flying pixels: beside the largest depth jump to a
        lattice neighbour (true depths ``zg`` (F, hl, wl), inf = no hit), a random mix of
        the two depths along the pixel's own ray."""
        F, hl, wl = zg.shape
        pad = np.pad(zg, ((0, 0), (1, 1), (1, 1)), constant_values=np.inf)
        nbs = np.stack([pad[:, 1:-1, 2:], pad[:, 1:-1, :-2], pad[:, 2:, 1:-1], pad[:, :-2, 1:-1]])
        with np.errstate(invalid="ignore"):
            jump = np.where(np.isfinite(nbs) & np.isfinite(zg), nbs - zg, 0.0)
        k = np.argmax(np.abs(jump), axis=0)
        j = np.take_along_axis(jump, k[None], 0)[0].reshape(F, -1)
        edge = np.abs(j) > self.flying_jump
        fly = edge & (rng.random(edge.shape) < self.flying_pixels)
        mix = rng.uniform(0.1, 0.9, edge.shape)
        return np.where(fly, zn + mix * j, zn)

    def scan(self, scene: Scene, pose: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One frame's points in the camera frame (n, 3) float64."""
        pose = np.asarray(pose, np.float64)
        return self.scan_frames(scene, pose[None], rng, reference=pose)[0]
