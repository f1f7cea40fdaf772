"""Indoor pairs from a terrestrial laser scanner: two tripod stations in the same hall.

Each station stands ``min_distance``-``max_distance`` from the other (3-12 m by default)
on free floor, the scanner 1.2-1.8 m up (``MOUNTS["tripod"]``), levelled to within a few
hundredths of a degree, with an arbitrary azimuth zero. Each scan is in its own scanner
frame (z up), voxel-downsampled at ``voxel_size``. Ground truth: ``T_target_source =
inv(P_world_target) @ P_world_source``, exact in float64.
"""

from __future__ import annotations

import math

import numpy as np

from model.data.synthetic.scene_types import scene_type as get_scene_type
from model.data.synthetic.seeds import rng_stream
from model.data.synthetic.synthetic_pair import SyntheticPair, overlap_ratio
from model.data.synthetic.terrestrial import TerrestrialScanner
from model.data.synthetic.trajectories import MOUNTS, Mount, tilt_rotation
from model.geometry.preprocess import voxel_downsample
from model.geometry.transforms import compose, invert_transform, make_transform, yaw_rotation

_STATION_TRIES = 40  # station draws per hall before a new hall is built


def _station(scene, rng: np.random.Generator, xy: np.ndarray, m: Mount) -> np.ndarray | None:
    """World-from-scanner at floor point ``xy``, or None where the tripod would stand in
    something or outside the free floor."""
    half = scene.free_half
    if np.any(np.abs(xy) > half):
        return None
    h = rng.uniform(*m.height)
    body = np.array([[xy[0], xy[1], z] for z in (0.2, h / 2, h)])
    if np.any(scene.inside(body, 0.35, ("room",))):
        return None
    R = tilt_rotation(rng, m.max_tilt_deg) @ yaw_rotation(rng.uniform(0, 2 * np.pi))
    return make_transform(R, np.array([xy[0], xy[1], h]))


def make_tls_pair(
    seed: int,
    *,
    scanner: TerrestrialScanner | None = None,
    scene_type: str = "hall",
    min_distance: float = 3.0,
    max_distance: float = 12.0,
    min_overlap: float = 0.1,
    max_overlap: float = 1.0,
    voxel_size: float = 0.02,
    mount: Mount | None = None,
    max_attempts: int = 8,
) -> SyntheticPair:
    """Two tripod scans of a random hall; see the module docstring.

    Raises:
        ValueError: bad ranges or scene type. RuntimeError: no pair with the overlap in
        [min_overlap, max_overlap] within ``max_attempts`` halls.
    """
    if not 0.0 <= min_distance <= max_distance:
        raise ValueError("need 0 <= min_distance <= max_distance")
    if not 0.0 <= min_overlap < max_overlap <= 1.0:
        raise ValueError("need 0 <= min_overlap < max_overlap <= 1")
    st = get_scene_type(scene_type, "indoor")
    tls = scanner or TerrestrialScanner()
    m = mount or MOUNTS["tripod"]
    for attempt in range(max_attempts):
        scene_key = [int(seed), 5, attempt]
        scene = st.build(rng_stream(*scene_key))
        rng = rng_stream(seed, 6, attempt)
        for _ in range(_STATION_TRIES):
            # both stations uniform on the free floor (a hall, or an office's aisle)
            a, b = rng.uniform(-scene.free_half, scene.free_half, (2, 2))
            if not min_distance <= np.linalg.norm(b - a) <= max_distance:
                continue
            P0 = _station(scene, rng, a, m)
            P1 = _station(scene, rng, b, m) if P0 is not None else None
            if P1 is None:
                continue
            d_true = float(np.linalg.norm(P1[:3, 3] - P0[:3, 3]))
            if not min_distance <= d_true <= max_distance:
                continue
            src = voxel_downsample(tls.scan(scene, P0, rng).points.astype(np.float32), voxel_size)[0]
            tgt = voxel_downsample(tls.scan(scene, P1, rng).points.astype(np.float32), voxel_size)[0]
            T = compose(invert_transform(P1), P0)
            ov = overlap_ratio(src, tgt, T, "indoor")
            if min_overlap <= ov <= max_overlap:
                yaw = math.atan2(T[1, 0], T[0, 0])
                return SyntheticPair(
                    src,
                    tgt,
                    T,
                    ov,
                    "indoor",
                    int(seed),
                    info={
                        "scene_key": scene_key,
                        "scene": st.name,
                        "mount": m.name,
                        "distance": d_true,
                        "yaw_deg": math.degrees(yaw),
                        "attempts": attempt + 1,
                        "hall_kind": getattr(scene, "hall_kind", st.name),
                        "room": scene.room.tolist(),
                        "n_primitives": len(scene.primitives),
                        "voxel_size": voxel_size,
                        "P_world_source": P0.tolist(),
                        "P_world_target": P1.tolist(),
                    },
                )
            break  # the overlap is off: try another hall rather than more stations here
    raise RuntimeError(f"no TLS pair within overlap [{min_overlap}, {max_overlap}] for seed {seed}")
