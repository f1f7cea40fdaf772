"""Free-space consistency: points of one scan that lie where the other scan saw through.

A sensor at ``origin`` that returned a point at range r in some direction saw empty
space along that ray up to r. After a right pose, the other scan's points do not lie in
that empty space (beyond noise); after a wrong one, many do (a room laid across a
street, a wall through a hallway). Each scan's returns are binned by direction from its
origin (``cell_deg`` cells; the nearest return of each cell and its 8 neighbours, so a
depth edge does not count); a point of the other scan whose cell holds returns is a
violation when it lies more than ``margin`` in front of the nearest of them.

Only meaningful with the sensor origins (``PointArray.origin``); without them the cue
is not measured.
"""

from __future__ import annotations

import numpy as np

__all__ = ["free_space_violation"]


def _cells(d: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    r = np.linalg.norm(d, axis=1)
    az = np.arctan2(d[:, 1], d[:, 0])
    el = np.arcsin(np.clip(d[:, 2] / np.maximum(r, 1e-12), -1.0, 1.0))
    n_az = int(np.ceil(2 * np.pi / cell))
    i = np.clip(((az + np.pi) / cell).astype(np.int64), 0, n_az - 1)
    j = np.clip(((el + np.pi / 2) / cell).astype(np.int64), 0, int(np.ceil(np.pi / cell)) - 1)
    return r, i, j


def free_space_violation(
    seen: np.ndarray, origin: np.ndarray, other: np.ndarray, margin: float, cell_deg: float = 1.0
) -> float:
    """Share of ``other`` points lying in the free space that ``seen`` (from ``origin``) observed.

    Args:
        seen: (n, 3) one scan's points, in its frame.
        origin: (3,) its sensor origin, in that frame.
        other: (k, 3) the other scan's points, mapped into that frame.
        margin: m in front of the nearest return that still counts as consistent (noise).
        cell_deg: the direction cell.

    Returns:
        The share in [0, 1] among the ``other`` points whose direction the scan observed
        (0 when it observed none of them).
    """
    cell = np.radians(cell_deg)
    o = np.asarray(origin, np.float64)
    r, i, j = _cells(np.asarray(seen, np.float64) - o, cell)
    n_az, n_el = int(np.ceil(2 * np.pi / cell)), int(np.ceil(np.pi / cell))
    near = np.full((n_az, n_el), np.inf)
    np.minimum.at(near, (i, j), r)
    # nearest return of each cell and its neighbours (azimuth wraps around)
    pad = np.full((n_az + 2, n_el + 2), np.inf)
    pad[1:-1, 1:-1] = near
    pad[0, 1:-1], pad[-1, 1:-1] = near[-1], near[0]
    grown = np.min([pad[a : a + n_az, b : b + n_el] for a in range(3) for b in range(3)], axis=0)
    ro, io, jo = _cells(np.asarray(other, np.float64) - o, cell)
    seen_there = np.isfinite(near[io, jo])
    if not seen_there.any():
        return 0.0
    return float((ro[seen_there] + margin < grown[io, jo][seen_there]).mean())
