"""Point-cloud file readers and writers, numpy only (no torch).

The HTTP service decodes multipart uploads with these readers, and training and
evaluation load their datasets with them, so both see exactly the same points.

``read_points`` returns a new, C-contiguous, writable float32 array of shape (n, 3)
holding x, y, z in the file's units (metres by the project's convention). Extra
fields (intensity, colour, normals) are dropped. Invalid points (NaN, Inf, the
(0, 0, 0) "no return" of a LiDAR) are *kept*: dropping them is the preprocessing
module's job, so that it happens in one place.

Formats and who parses what:

- ``ply`` (ascii, binary_little_endian, binary_big_endian): plyfile parses and
  validates the header; numpy reads the body (``ply.py``): binary vertex rows are
  viewed with ``np.frombuffer`` past elements of fixed-size rows (fixed-length lists
  included), ascii rows go through numpy's C ``loadtxt`` past other elements' lines.
  Lists of varying length before or in binary vertices are refused (plyfile would read
  them one property of one row at a time: about 12 s per million rows).
- ``pcd`` (ascii, binary, binary_compressed): a hand-written header parser and
  body decoder; LZF decompression via the ``lzf`` module (python-neo-lzf, the
  dependency pypcd4 already brings). pypcd4 1.5.1 was tried and is not used for
  reading because it silently returns fewer points for a truncated binary or
  ascii body, rejects headers without the optional COUNT line, fails on ascii
  lines with tabs or repeated spaces, unpacks binary_compressed fields with
  COUNT > 1 in the wrong order (PCL stores a field's COUNT values per point inside
  the field's block), and writes ascii with ``%.10f``, which does not round-trip
  float32.
- ``npy``: the header is read with ``numpy.lib.format`` (the code ``np.load``
  uses), object dtypes are refused exactly as ``np.load(allow_pickle=False)``
  refuses them, and the data is viewed with ``np.frombuffer`` after checking the
  body really holds the declared shape (``np.load`` on a stream allocates the
  declared shape first, so a header claiming 10**12 rows is a MemoryError there).
  Accepts (n, 3) or (n, >= 3) (first three columns) of any integer or float dtype,
  C or Fortran order, and 1-D structured arrays with fields x, y, z.
- ``bin`` (KITTI Velodyne): little-endian float32 records x, y, z, intensity; the
  byte length must be a multiple of 16.

Memory: a path is read into memory once (one copy of the file); from there, and
for ``bytes`` input, binary bodies are parsed without copying and only the
(n, 3) result is allocated (plus the decompressed block for binary_compressed PCD,
and the text and a float64 table for ascii). Every declared size is checked
against the bytes actually present before anything of that size is allocated, so
a header claiming 10**12 points with a short body is a ``PointCloudFormatError``,
never a ``MemoryError``; a body holding more than its header declares is an error too.

Limits (for untrusted input): ``probe_points`` reports what a header declares (points,
and ``decode_bytes``, what the read would allocate besides its result) without reading
the body's points; ``read_points(max_points=, max_bytes=)`` refuses a file over either
limit (``TooManyPointsError``, ``DecodeTooLargeError``) before any of that is allocated.

A well-formed file with zero points gives an empty (0, 3) array rather than an
error, so that the caller's "too few points" check reports it in its own words;
zero-byte input is an error (so is a 0-point KITTI .bin, which is a 0-byte file and
cannot be told from an empty upload).
"""

from __future__ import annotations

import os
import struct
from pathlib import Path
from typing import Callable, Union

import numpy as np
import plyfile

from .detect import SUPPORTED_FORMATS, BytesLike, detect_format, normalise_format
from .errors import DecodeTooLargeError, PointCloudFormatError, TooManyPointsError, format_error
from .kitti_bin import probe_bin, read_bin
from .limits import CloudHeader, ReadLimits
from .npy import probe_npy, read_npy
from .pcd import probe_pcd, read_pcd
from .ply import probe_ply, read_ply
from .writers import write_bin, write_npy, write_pcd, write_ply

__all__ = [
    "SUPPORTED_FORMATS",
    "PointCloudFormatError",
    "TooManyPointsError",
    "DecodeTooLargeError",
    "CloudHeader",
    "detect_format",
    "probe_points",
    "read_points",
    "write_ply",
    "write_pcd",
    "write_bin",
    "write_npy",
]

PathLike = Union[str, os.PathLike]


def _as_view(source: PathLike | BytesLike) -> tuple[memoryview, str | None]:
    if isinstance(source, (bytes, bytearray, memoryview)):
        view = memoryview(source)
        if view.ndim != 1 or view.itemsize != 1:
            view = view.cast("B")  # raises TypeError for non-contiguous buffers
        return view, None
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        return memoryview(path.read_bytes()), str(path)
    raise TypeError(f"source must be a path or bytes, not {type(source).__name__}")


def _run(view: memoryview, label: str | None, fmt: str | None, job: Callable[[str], object]):
    """``job(format name)`` with the library's errors on malformed content turned into
    format errors (so a caller, the service, can answer 4xx for every bad upload) and a
    path's name in front of every message."""
    try:
        name = normalise_format(fmt) if fmt is not None else detect_format(label, view)
        if len(view) == 0:
            raise format_error(name, "empty input (0 bytes): no point cloud to read")
        try:
            return job(name)
        except PointCloudFormatError:
            raise
        except (ValueError, OverflowError, struct.error, plyfile.PlyParseError) as exc:
            raise format_error(name, f"corrupt data: {exc}") from exc
    except PointCloudFormatError as exc:
        if label is not None:
            exc.args = (f"{label}: {exc}",)  # keeps the type (TooManyPointsError...) and its fields
        raise


def read_points(
    source: PathLike | BytesLike, fmt: str | None = None, *, max_points: int | None = None, max_bytes: int | None = None
) -> np.ndarray:
    """Read a point cloud and return its x, y, z as a new float32 array of shape (n, 3).

    Args:
        source: a path (str or PathLike) or the file's bytes (bytes, bytearray, memoryview).
        fmt: "ply", "pcd", "npy", "bin", "las", "laz" (case-insensitive, a leading dot
            allowed); overrides detection. Without it a path's extension decides, else the
            content's signature (see ``detect_format``).
        max_points: refuse a file whose header declares more points, before reading any.
        max_bytes: refuse a file whose reader would allocate more than this besides the
            result (``CloudHeader.decode_bytes``: an LZF block, an ascii table), before
            allocating it.

    Raises:
        TooManyPointsError, DecodeTooLargeError: over a limit (both PointCloudFormatError).
        PointCloudFormatError: unknown, empty, truncated or corrupt input.
        OSError: a path cannot be read (e.g. FileNotFoundError).
    """
    view, label = _as_view(source)
    limits = ReadLimits(max_points, max_bytes)
    return _run(view, label, fmt, lambda name: _READERS[name](view, limits))  # type: ignore[return-value]


def probe_points(source: PathLike | BytesLike, fmt: str | None = None) -> CloudHeader:
    """What a file's header declares: its format, point count and ``decode_bytes``
    (what ``read_points`` would allocate besides its result), with the header checked
    against the body's size, and nothing of the declared size allocated.

    Raises as ``read_points`` does.
    """
    view, label = _as_view(source)
    return _run(view, label, fmt, lambda name: _PROBES[name](view))  # type: ignore[return-value]


def _probe_las(view: memoryview) -> CloudHeader:
    import laspy

    from ..lasio import las_header  # laspy is imported only when a LAS / LAZ file comes

    info = las_header(view)
    record = laspy.PointFormat(info.point_format).size
    # laspy reads from a copy of the file, then the records, then float64 x, y, z
    return CloudHeader(
        "laz" if info.compressed else "las", info.point_count, len(view) + info.point_count * (record + 24)
    )


def _read_las(view: memoryview, limits: ReadLimits) -> np.ndarray:
    from ..lasio import read_las

    limits.check(_probe_las(view), "the point records")
    return read_las(view)


_READERS: dict[str, Callable[[memoryview, ReadLimits], np.ndarray]] = {
    "ply": read_ply,
    "pcd": read_pcd,
    "npy": read_npy,
    "bin": read_bin,
    "las": _read_las,
    "laz": _read_las,
}
_PROBES: dict[str, Callable[[memoryview], CloudHeader]] = {
    "ply": probe_ply,
    "pcd": probe_pcd,
    "npy": probe_npy,
    "bin": probe_bin,
    "las": _probe_las,
    "laz": _probe_las,
}
