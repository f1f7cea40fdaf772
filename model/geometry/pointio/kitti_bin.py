"""KITTI Velodyne .bin: little-endian float32 records x, y, z, intensity."""

from __future__ import annotations

import numpy as np

from .errors import format_error
from .limits import NO_LIMITS, CloudHeader, ReadLimits

__all__ = ["read_bin", "probe_bin"]


def probe_bin(view: memoryview) -> CloudHeader:
    """The record count of a KITTI scan (its length / 16)."""
    if len(view) % 16:
        raise format_error(
            "bin",
            f"length {len(view)} bytes is not a multiple of 16 (one record is "
            "float32 x, y, z, intensity); the file is truncated or not a KITTI scan",
        )
    return CloudHeader("bin", len(view) // 16, 0)


def read_bin(view: memoryview, limits: ReadLimits = NO_LIMITS) -> np.ndarray:
    limits.check(probe_bin(view), "the scan")
    rec = np.frombuffer(view, dtype="<f4").reshape(-1, 4)
    return np.array(rec[:, :3], dtype=np.float32, order="C")
