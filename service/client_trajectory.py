"""Trajectories: chaining relative poses, pose files (KITTI, TUM) and drift against ground truth.

Poses are 4x4 ``T_world_scan`` in scan 0's frame: ``pose_k`` maps scan k's points into
scan 0's frame. The odometry command (``client_odometry``) writes them; the pose-graph
work of loop closures can read and write them with the same functions.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from model.geometry.transforms import matrix_to_quaternion

__all__ = [
    "chain_poses",
    "write_kitti_poses",
    "write_tum_poses",
    "read_tum_poses",
    "trajectory_drift",
    "ground_truth_for",
]


def chain_poses(relative: Sequence[np.ndarray]) -> np.ndarray:
    """(K+1, 4, 4) poses from K relative transforms T_k_k+1: pose_0 = I,
    pose_k+1 = pose_k @ T_k_k+1 (pose_k maps scan k into scan 0's frame)."""
    poses = [np.eye(4)]
    for T in relative:
        poses.append(poses[-1] @ np.asarray(T, dtype=np.float64))
    return np.stack(poses)


def write_kitti_poses(path: str | Path, poses: np.ndarray) -> None:
    """KITTI odometry format: one pose a line, the 12 numbers of its 3x4 row-major."""
    with open(path, "w", encoding="ascii") as fh:
        for P in np.asarray(poses, dtype=np.float64):
            fh.write(" ".join(f"{v:.9e}" for v in P[:3, :4].reshape(-1)) + "\n")


def write_tum_poses(path: str | Path, stamps: Sequence[float], poses: np.ndarray) -> None:
    """TUM RGB-D format: ``timestamp tx ty tz qx qy qz qw`` a line (Hamilton, x y z w order)."""
    poses = np.asarray(poses, dtype=np.float64)
    if len(stamps) != len(poses):
        raise ValueError(f"{len(stamps)} stamps for {len(poses)} poses")
    with open(path, "w", encoding="ascii") as fh:
        for t, P in zip(stamps, poses):
            w, x, y, z = matrix_to_quaternion(P[:3, :3])
            # microseconds: what a float64 second count holds at today's epoch (about 2e-7 s)
            fh.write(f"{float(t):.6f} " + " ".join(f"{v:.9e}" for v in (*P[:3, 3], x, y, z, w)) + "\n")


def read_tum_poses(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(stamps (K,), poses (K, 4, 4)) of a TUM file; '#' comment lines are skipped."""
    from model.geometry.transforms import make_transform, quaternion_to_matrix

    rows = [
        line.split()
        for line in Path(path).read_text(encoding="ascii").splitlines()
        if line.strip() and not line.lstrip().startswith("#")
    ]
    if any(len(r) != 8 for r in rows):
        raise ValueError(f"{path}: a TUM line has 8 numbers: timestamp tx ty tz qx qy qz qw")
    a = np.array(rows, dtype=np.float64).reshape(-1, 8)
    poses = (
        np.stack([make_transform(quaternion_to_matrix(np.array([r[7], r[4], r[5], r[6]])), r[1:4]) for r in a])
        if len(a)
        else np.empty((0, 4, 4))
    )
    return a[:, 0], poses


def _rot_err_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def trajectory_drift(est: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Drift of estimated poses against ground truth, both (K, 4, 4) from the same start.

    ``gt`` is re-based on its first pose. Returns the final position error (m, and in %
    of the ground-truth path length), the final rotation error (deg), the RMSE of the
    positions (ATE, m, no further alignment: the start is shared), and per-step relative
    errors (median and max of the translation in m and the rotation in deg).
    """
    est = np.asarray(est, np.float64)
    gt = np.asarray(gt, np.float64)
    gt = np.linalg.inv(gt[0]) @ gt
    pos_err = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)
    path_len = float(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum())
    rel_t, rel_r = [], []
    for k in range(len(est) - 1):
        E = np.linalg.inv(np.linalg.inv(gt[k]) @ gt[k + 1]) @ (np.linalg.inv(est[k]) @ est[k + 1])
        rel_t.append(float(np.linalg.norm(E[:3, 3])))
        rel_r.append(_rot_err_deg(E[:3, :3]))
    final = np.linalg.inv(gt[-1]) @ est[-1]
    return {
        "final_translation_m": float(pos_err[-1]),
        "final_translation_pct": float(100.0 * pos_err[-1] / path_len) if path_len > 0 else float("nan"),
        "final_rotation_deg": _rot_err_deg(final[:3, :3]),
        "ate_rmse_m": float(np.sqrt(np.mean(pos_err**2))),
        "path_length_m": path_len,
        "step_translation_median_m": float(np.median(rel_t)) if rel_t else float("nan"),
        "step_translation_max_m": float(np.max(rel_t)) if rel_t else float("nan"),
        "step_rotation_median_deg": float(np.median(rel_r)) if rel_r else float("nan"),
        "step_rotation_max_deg": float(np.max(rel_r)) if rel_r else float("nan"),
    }


def ground_truth_for(names: Sequence[str], gt_path: Path, calib: Path | None) -> np.ndarray:
    """Ground-truth poses of the scans named ``names`` (file stems, or message indices):
    by frame number when every name is one (KITTI's 000123.bin, so a subset of frames
    works), else in order."""
    from model.data.datasets import read_kitti_calib, read_kitti_poses

    gt = read_kitti_poses(gt_path)
    if calib is not None:
        Tr = read_kitti_calib(calib)  # velodyne -> camera 0
        gt = np.linalg.inv(Tr) @ gt @ Tr
    stems = list(names)
    if all(s.isdigit() for s in stems) and max(int(s) for s in stems) < len(gt):
        return gt[[int(s) for s in stems]]
    if len(gt) < len(stems):
        raise ValueError(f"{gt_path} has {len(gt)} poses for {len(stems)} scans")
    return gt[: len(stems)]
