"""Indoor pairs: two fused RGB-D fragments of one hand-held scan, at a chosen overlap.

A fragment is the union of the back-projected points of ``frames_per_fragment``
consecutive frames at 30 Hz, expressed in the frame of the fragment's first camera
(OpenCV axes: x right, y down, z forward), as 3DMatch builds them. Fusion is a
voxel-centroid average at ``voxel_size`` (default 1.5 cm) in the fragment frame instead of
TSDF integration + marching cubes (both average the noise of the frames that see a
surface; the centroid does not fill holes or remove outliers). Ground truth:
``T_target_source = inv(P_world_target) @ P_world_source``, exact in float64.
"""

from __future__ import annotations

import numpy as np

from model.data.synthetic.cameras import DepthCamera
from model.data.synthetic.primitives import apply_transform
from model.data.synthetic.raycast import Scene
from model.data.synthetic.scene_types import scene_type as get_scene_type
from model.data.synthetic.seeds import rng_stream
from model.data.synthetic.synthetic_pair import OVERLAP_VOXEL, SyntheticPair, overlap_voxels
from model.data.synthetic.trajectories import hand_held_trajectory
from model.geometry.preprocess import voxel_downsample
from model.geometry.transforms import compose, invert_transform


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
        cell = np.clip(np.nan_to_num(v) * gh / cam.height, 0, gh - 1).astype(np.int64) * gw + np.clip(
            np.nan_to_num(u) * gw / cam.width, 0, gw - 1
        ).astype(np.int64)
        zb = np.full(gw * gh, np.inf)
        np.minimum.at(zb, cell[ok], z[ok])
        out[f] = ok & (z <= zb[cell] + 0.15 + 0.05 * z)
    return out


def _fragment(scene: Scene, cam: DepthCamera, poses: np.ndarray, rng: np.random.Generator, voxel: float) -> np.ndarray:
    """Fuse frames into a fragment in the first camera's frame (voxel centroids, float32)."""
    pc, _ = cam.scan_frames(scene, poses, rng, reference=poses[0])
    frag, _ = voxel_downsample(pc, voxel)
    return frag


def _yaw_deg(P0: np.ndarray, P1: np.ndarray) -> float:
    """Heading change (deg, -180..180) between two world-from-camera poses (OpenCV axes:
    the heading is the optical axis z projected on the world's horizontal plane)."""
    a0 = np.arctan2(P0[1, 2], P0[0, 2])
    a1 = np.arctan2(P1[1, 2], P1[0, 2])
    return float(np.degrees((a1 - a0 + np.pi) % (2 * np.pi) - np.pi))


def make_indoor_pair(
    seed: int,
    *,
    min_overlap: float = 0.1,
    max_overlap: float = 0.9,
    frames_per_fragment: int = 50,
    fps: float = 30.0,
    voxel_size: float = 0.015,
    camera: DepthCamera | None = None,
    scene_type: str = "room",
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
    have. ``scene_type``: an indoor name in ``SCENES`` whose scenes have a ``free_half``
    region for the camera path. Deterministic by seed.
    """
    if not 0.0 <= min_overlap < max_overlap <= 1.0:
        raise ValueError("need 0 <= min_overlap < max_overlap <= 1")
    cam = camera or DepthCamera()
    st = get_scene_type(scene_type, "indoor")
    F = int(frames_per_fragment)
    n_total = F + int(max_gap_s * fps)
    attempts = 0
    # one target per seed, kept across retries: redrawing it on failure would bias the
    # overlaps toward what easy trajectories reach
    target = rng_stream(seed, 0).uniform(min_overlap, max_overlap)
    for scene_try in range(max_attempts):
        scene_key = [int(seed), 1, scene_try]
        scene = st.build(rng_stream(*scene_key))
        for traj_try in range(3):
            rng = rng_stream(seed, 2, scene_try, traj_try)
            poses = hand_held_trajectory(rng, scene, n_total, fps)
            if np.any(scene.inside(poses[:, :3, 3], margin=0.25, skip_labels=("room",))):
                continue  # the camera would pass through furniture
            frag_a = _fragment(scene, cam, poses[:F], rng, voxel_size)
            a5, _ = voxel_downsample(frag_a, OVERLAP_VOXEL["indoor"])
            if len(a5) < min_points:
                continue
            a5w = apply_transform(poses[0], a5)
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
                frag_b = _fragment(scene, cam, poses[g : g + F], rng, voxel_size)
                T = compose(invert_transform(poses[g]), poses[0])
                b5, _ = voxel_downsample(frag_b, OVERLAP_VOXEL["indoor"])
                ov = overlap_voxels(a5, b5, T, "indoor")
                if min_overlap <= ov <= max_overlap and len(b5) >= min_points:
                    return SyntheticPair(
                        frag_a,
                        frag_b,
                        T,
                        ov,
                        "indoor",
                        int(seed),
                        info={
                            "scene_key": scene_key,
                            "scene": st.name,
                            "mount": "handheld",
                            "distance": float(np.linalg.norm(T[:3, 3])),
                            "yaw_deg": _yaw_deg(poses[0], poses[g]),
                            "gap_frames": g,
                            "frames_per_fragment": F,
                            "target_overlap": float(target),
                            "proxy_overlap": float(proxy[k]),
                            "attempts": attempts,
                            "scene_try": scene_try,
                            "room": scene.room.tolist(),
                            "n_primitives": len(scene.primitives),
                            "P_world_source": poses[0].tolist(),
                            "P_world_target": poses[g].tolist(),
                            "voxel_size": voxel_size,
                        },
                    )
                if len(b5) >= min_points:  # the proxy's error where it was last checked
                    correction = float(np.clip(ov - proxy[k], -0.5, 0.5))
    raise RuntimeError(f"no indoor pair within overlap [{min_overlap}, {max_overlap}] for seed {seed}")
