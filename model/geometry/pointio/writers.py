"""Writers of float32 x, y, z clouds in every readable format (for tests and tools)."""

from __future__ import annotations

import os
import struct
from typing import Union

import numpy as np
import plyfile

from .pcd import PCD_ENCODINGS

__all__ = ["write_ply", "write_pcd", "write_bin", "write_npy"]

PathLike = Union[str, os.PathLike]


def as_points(points: np.ndarray) -> np.ndarray:
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {arr.shape}")
    if arr.dtype.kind not in "fiu":
        raise ValueError(f"points must be numeric, got dtype {arr.dtype}")
    return np.ascontiguousarray(arr, dtype="<f4")


def _write_text_rows(fh, points: np.ndarray) -> None:
    # %.9g is enough digits for every float32 to parse back to the same value.
    np.savetxt(fh, points, fmt="%.9g")


def write_ply(path: PathLike, points: np.ndarray, binary: bool = True) -> None:
    """Write an (n, 3) cloud as a PLY vertex element of float32 x, y, z.

    ``binary=True`` writes binary_little_endian (via plyfile); ``False`` writes
    ascii (header from plyfile, rows written with ``%.9g`` so float32 round-trips
    exactly; plyfile's own ascii writer formats one row per call, far slower).
    """
    pts = as_points(points)
    vertex = np.empty(len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    vertex["x"], vertex["y"], vertex["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    ply = plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex")], text=not binary, byte_order="<")
    if binary:
        ply.write(str(path))
        return
    with open(path, "wb") as fh:
        fh.write(ply.header.encode("ascii") + b"\n")
        _write_text_rows(fh, pts)


def write_pcd(path: PathLike, points: np.ndarray, encoding: str = "binary") -> None:
    """Write an (n, 3) cloud as PCD v0.7 with float32 fields x y z.

    ``encoding`` is "binary", "ascii" or "binary_compressed" (LZF, PCL's layout).
    """
    pts = as_points(points)
    encoding = encoding.lower()
    if encoding not in PCD_ENCODINGS:
        raise ValueError(f"encoding must be one of {PCD_ENCODINGS}, got {encoding!r}")
    n = len(pts)
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\n"
        "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {encoding}\n"
    ).encode("ascii")
    with open(path, "wb") as fh:
        fh.write(header)
        if encoding == "ascii":
            _write_text_rows(fh, pts)
        elif encoding == "binary":
            fh.write(pts.tobytes())
        else:
            import lzf

            raw = np.ascontiguousarray(pts.T).tobytes()  # all x, then all y, then all z
            if len(raw) > 0xFFFFFFFF:
                raise ValueError("binary_compressed holds at most 4 GiB; use binary")
            # Room for LZF's worst case (one control byte per 32 literals), so that
            # incompressible data is stored rather than refused.
            comp = lzf.compress(raw, len(raw) + len(raw) // 32 + 16) if raw else b""
            if comp is None:
                raise RuntimeError("LZF compression failed")
            fh.write(struct.pack("<II", len(comp), len(raw)))
            fh.write(comp)


def write_bin(path: PathLike, points: np.ndarray, intensity: np.ndarray | None = None) -> None:
    """Write a KITTI Velodyne .bin: float32 records x, y, z, intensity (0 when None)."""
    pts = as_points(points)
    rec = np.zeros((len(pts), 4), dtype="<f4")
    rec[:, :3] = pts
    if intensity is not None:
        inten = np.asarray(intensity)
        if inten.shape != (len(pts),):
            raise ValueError(f"intensity must have shape ({len(pts)},), got {inten.shape}")
        rec[:, 3] = inten
    rec.tofile(str(path))


def write_npy(path: PathLike, points: np.ndarray) -> None:
    """Write an (n, 3) float32 .npy (through a file handle: np.save would append '.npy')."""
    pts = as_points(points)
    with open(path, "wb") as fh:
        np.save(fh, pts, allow_pickle=False)
