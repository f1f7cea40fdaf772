"""The x, y, z fields of a structured record array, as the readers' (n, 3) result."""

from __future__ import annotations

import numpy as np

__all__ = ["XYZ", "xyz_from_fields"]

XYZ = ("x", "y", "z")


def xyz_from_fields(rec: np.ndarray) -> np.ndarray:
    """Copy fields x, y, z of a structured array into a new float32 (n, 3) array."""
    out = np.empty((rec.shape[0], 3), dtype=np.float32)
    for i, axis in enumerate(XYZ):
        out[:, i] = rec[axis]  # casts any numeric dtype and byte order
    return out
