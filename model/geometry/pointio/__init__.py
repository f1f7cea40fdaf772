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
  validates the header and gives each element's record dtype. The binary vertex
  block is then viewed with ``np.frombuffer`` (plyfile reads a non-file stream one
  property of one vertex at a time: about 1.7 s for 300k points, against about
  1 ms here). ASCII bodies whose first element is a list-free ``vertex`` go through
  ``np.loadtxt``; any other layout (lists in or before the vertex element) falls
  back to ``plyfile.PlyData.read``, after a size check.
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
never a ``MemoryError``.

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
from .errors import PointCloudFormatError, format_error
from .kitti_bin import read_bin
from .npy import read_npy
from .pcd import read_pcd
from .ply import read_ply
from .writers import write_bin, write_npy, write_pcd, write_ply

__all__ = [
    "SUPPORTED_FORMATS",
    "PointCloudFormatError",
    "detect_format",
    "read_points",
    "write_ply",
    "write_pcd",
    "write_bin",
    "write_npy",
]

PathLike = Union[str, os.PathLike]


def read_points(source: PathLike | BytesLike, fmt: str | None = None) -> np.ndarray:
    """Read a point cloud and return its x, y, z as a new float32 array of shape (n, 3).

    ``source`` is a path (str or PathLike) or the file's bytes (bytes, bytearray,
    memoryview). ``fmt`` ("ply", "pcd", "npy", "bin"; case-insensitive, a leading
    dot allowed) overrides detection; without it a path's extension decides, else
    the content's signature (see ``detect_format``).

    Raises ``PointCloudFormatError`` for unknown, empty, truncated or corrupt input;
    ``OSError`` (e.g. FileNotFoundError) when a path cannot be read.
    """
    label: str | None = None
    if isinstance(source, (bytes, bytearray, memoryview)):
        view = memoryview(source)
        if view.ndim != 1 or view.itemsize != 1:
            view = view.cast("B")  # raises TypeError for non-contiguous buffers
    elif isinstance(source, (str, os.PathLike)):
        path = Path(source)
        label = str(path)
        view = memoryview(path.read_bytes())
    else:
        raise TypeError(f"source must be a path or bytes, not {type(source).__name__}")

    try:
        if fmt is not None:
            name = normalise_format(fmt)
        else:
            name = detect_format(label, view)
        if len(view) == 0:
            raise format_error(name, "empty input (0 bytes): no point cloud to read")
        try:
            points = _READERS[name](view)
        except PointCloudFormatError:
            raise
        except (ValueError, OverflowError, struct.error, plyfile.PlyParseError) as exc:
            # Library errors on malformed content become format errors, so a caller
            # (the service) can answer 4xx for every bad upload.
            raise format_error(name, f"corrupt data: {exc}") from exc
    except PointCloudFormatError as exc:
        if label is None:
            raise
        raise PointCloudFormatError(f"{label}: {exc}", exc.fmt) from exc
    return points


def _read_las(view: memoryview) -> np.ndarray:
    from ..lasio import read_las  # laspy is imported only when a LAS / LAZ file comes

    return read_las(view)


_READERS: dict[str, Callable[[memoryview], np.ndarray]] = {
    "ply": read_ply,
    "pcd": read_pcd,
    "npy": read_npy,
    "bin": read_bin,
    "las": _read_las,
    "laz": _read_las,
}
