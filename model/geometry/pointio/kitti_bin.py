"""KITTI Velodyne .bin: little-endian float32 records x, y, z, intensity."""

from __future__ import annotations

import numpy as np

from .errors import format_error

__all__ = ["read_bin"]


def read_bin(view: memoryview) -> np.ndarray:
    if len(view) % 16:
        raise format_error("bin", f"length {len(view)} bytes is not a multiple of 16 (one record is "
                   "float32 x, y, z, intensity); the file is truncated or not a KITTI scan")
    rec = np.frombuffer(view, dtype="<f4").reshape(-1, 4)
    return np.array(rec[:, :3], dtype=np.float32, order="C")
