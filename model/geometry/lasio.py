"""LAS / LAZ point clouds (ASPRS LAS 1.0-1.4; LAZ through laspy's lazrs backend), no torch.

Survey and aerial LiDAR come in these formats. ``laspy`` parses the header and the point
records, and ``lazrs`` decompresses LAZ; this module adds what a service that reads
untrusted uploads needs around them:

1. ``las_header`` reads only the header (point count, scale, offset, bounds), so the
   caller can refuse a file whose declared count is over its limit before a single
   point is decompressed (``read_las_xyz(..., max_points=...)`` does exactly that);
2. an uncompressed body must hold every declared record (a truncated file is an error,
   never a silently shorter cloud);
3. coordinates are ``X * scale + offset`` computed in float64 (``read_las_xyz``): a
   state-plane or UTM cloud (x ~ 5e5 m, y ~ 4.5e6 m) keeps its millimetres there, and
   only a caller that has re-centred it should narrow it to float32.

``read_las`` (float32, the ``model.geometry.pointio.read_points`` contract) is what
``read_points`` dispatches ``.las`` / ``.laz`` to. Extra dimensions (intensity, classes,
GPS time, colour) are dropped, as the other readers drop theirs.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import laspy
import numpy as np

from .pointio import PointCloudFormatError

__all__ = ["LAS_FORMATS", "LAS_SIGNATURE", "LasHeaderInfo", "las_header", "read_las_xyz", "read_las", "write_las"]

LAS_FORMATS: tuple[str, ...] = ("las", "laz")
#: every LAS / LAZ file starts with these four bytes (the "file signature")
LAS_SIGNATURE = b"LASF"


@dataclass(frozen=True)
class LasHeaderInfo:
    """What the header declares. Shapes: ``scales``, ``offsets``, ``mins``, ``maxs`` (3,)."""

    point_count: int
    compressed: bool
    point_format: int
    version: str
    scales: np.ndarray
    offsets: np.ndarray
    mins: np.ndarray
    maxs: np.ndarray


def _fmt(compressed: bool | None) -> str:
    return "laz" if compressed else "las"


def _error(message: str, compressed: bool | None = None) -> PointCloudFormatError:
    return PointCloudFormatError(f"{_fmt(compressed).upper()}: {message}", _fmt(compressed))


def _as_bytes(data: bytes | bytearray | memoryview) -> bytes:
    raw = data if isinstance(data, bytes) else bytes(memoryview(data))
    if raw[:4] != LAS_SIGNATURE:
        raise _error(f"no LAS file signature (the file starts with {raw[:8]!r}, not b'LASF')")
    return raw


def las_header(data: bytes | bytearray | memoryview) -> LasHeaderInfo:
    """Parse only the header of a LAS / LAZ file held in memory.

    Raises:
        PointCloudFormatError: no LAS signature, or a header laspy cannot read.
    """
    raw = _as_bytes(data)
    try:
        with laspy.open(io.BytesIO(raw)) as reader:
            h = reader.header
            return LasHeaderInfo(
                point_count=int(h.point_count),
                compressed=bool(h.are_points_compressed),
                point_format=int(h.point_format.id),
                version=str(h.version),
                scales=np.asarray(h.scales, np.float64),
                offsets=np.asarray(h.offsets, np.float64),
                mins=np.asarray(h.mins, np.float64),
                maxs=np.asarray(h.maxs, np.float64),
            )
    except PointCloudFormatError:
        raise
    except (laspy.errors.LaspyException, ValueError, OSError, EOFError) as exc:
        raise _error(f"unreadable header: {exc}") from exc


def read_las_xyz(data: bytes | bytearray | memoryview, max_points: int | None = None) -> np.ndarray:
    """x, y, z of every point as a new float64 array (n, 3), scale and offset applied.

    Args:
        data: the whole file's bytes.
        max_points: refuse a file that declares more points, before reading them.

    Raises:
        PointCloudFormatError: not LAS / LAZ, corrupt, truncated, or over ``max_points``
            (its ``fmt`` is "las" or "laz").
    """
    info = las_header(data)
    if max_points is not None and info.point_count > max_points:
        raise _error(f"the header declares {info.point_count} points, over the limit of {max_points}", info.compressed)
    raw = _as_bytes(data)
    try:
        with laspy.open(io.BytesIO(raw)) as reader:
            h = reader.header
            if not info.compressed:
                # laspy reads what is there; a short body must not pass as a smaller cloud
                need = h.offset_to_point_data + info.point_count * h.point_format.size
                if len(raw) < need:
                    raise _error(
                        f"truncated: the header declares {info.point_count} points "
                        f"({need} bytes with the header), the file has {len(raw)} bytes",
                        False,
                    )
            points = reader.read_points(info.point_count)
    except PointCloudFormatError:
        raise
    except (laspy.errors.LaspyException, ValueError, OSError, EOFError, RuntimeError) as exc:
        raise _error(f"corrupt point data: {exc}", info.compressed) from exc
    if len(points) != info.point_count:
        raise _error(
            f"truncated: the header declares {info.point_count} points, the file holds {len(points)}", info.compressed
        )
    xyz = np.empty((len(points), 3), np.float64)
    # laspy's scaled views compute X * scale + offset in float64
    xyz[:, 0], xyz[:, 1], xyz[:, 2] = points.x, points.y, points.z
    return xyz


def read_las(view: bytes | bytearray | memoryview) -> np.ndarray:
    """``read_points``' reader for .las / .laz: x, y, z as a new float32 array (n, 3)."""
    return read_las_xyz(view).astype(np.float32)


def write_las(
    path, points: np.ndarray, *, compress: bool | None = None, scale: float = 0.001, offset: np.ndarray | None = None
) -> None:
    """Write x, y, z (float64 is kept to ``scale`` metres) as LAS 1.4 point format 6.

    Args:
        path: the output file; ``.laz`` (or ``compress=True``) writes LAZ.
        scale: the coordinate resolution in metres (LAS stores scaled int32).
        offset: the header offset (default: the minimum corner, rounded to whole metres).
    """
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {pts.shape}")
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.full(3, scale)
    header.offsets = (
        np.floor(pts.min(axis=0))
        if offset is None and len(pts)
        else (np.zeros(3) if offset is None else np.asarray(offset, np.float64))
    )
    las = laspy.LasData(header)
    las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
    if compress is None:
        compress = str(path).lower().endswith(".laz")
    las.write(str(path), do_compress=compress)
