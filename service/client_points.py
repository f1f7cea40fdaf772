"""Clouds on the client side: loading, re-centring, and the contract's ``PointArray``.

``load_points`` gives the (n, 3) float32 array the wire carries; ``load_points64`` keeps
LAS / LAZ coordinates in float64 so that ``shared_offset`` / ``uncentre`` can move a pair
in map coordinates near the origin before it is narrowed to float32, and move the pose
back after; ``load_points_exact`` gives each cloud at the precision its source holds (what
the in-process pipeline takes: it voxelises in the pair's local frame in float64). ``encode_points`` / ``decode_points`` are the ``PointArray`` codec (the
service's own, ``service.codecs``). ``zstandard`` / ``lz4`` are imported only when that
compression is used.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal, Mapping, Sequence, Union

import numpy as np

from model.geometry.pointio import PointCloudFormatError, read_points
from model.geometry.preprocess import as_points, clean_points

from .codecs import decode_point_array, encode_point_array

__all__ = [
    "Compression",
    "DType",
    "COMPRESSIONS",
    "DTYPES",
    "PointsLike",
    "RECENTRE_ABOVE_M",
    "load_points",
    "load_points64",
    "load_points_exact",
    "shared_offset",
    "uncentre",
    "encode_points",
    "decode_points",
]

Compression = Literal["zstd", "lz4", "none"]
DType = Literal["float32", "float16"]
COMPRESSIONS: tuple[str, ...] = ("zstd", "lz4", "none")
DTYPES: dict[str, str] = {"float32": "<f4", "float16": "<f2"}
#: A cloud: an (n, 3) array (or nested lists), a file path (.ply, .pcd, .npy, KITTI .bin,
#: .las, .laz) or the bytes of such a file.
PointsLike = Union[np.ndarray, str, os.PathLike, bytes, bytearray, memoryview, Sequence[Sequence[float]]]
#: beyond this distance from the origin (m) a pair is re-centred before it is sent: float32
#: keeps about 1 mm there (2**-23 * 1e4 m)
RECENTRE_ABOVE_M = 1e4


def load_points(points: PointsLike) -> np.ndarray:
    """An (n, 3) float32 array from an array, a file path or a file's bytes (``read_points``)."""
    if isinstance(points, (str, os.PathLike, bytes, bytearray, memoryview)):
        return read_points(points)
    return as_points(points)


def _is_las(points: PointsLike) -> bool:
    """Whether a file path or a file's bytes hold LAS / LAZ (its signature, not its name)."""
    from model.geometry.lasio import LAS_SIGNATURE

    if isinstance(points, (str, os.PathLike)):
        with open(points, "rb") as fh:
            return fh.read(4) == LAS_SIGNATURE
    if isinstance(points, (bytes, bytearray, memoryview)):
        return bytes(memoryview(points)[:4]) == LAS_SIGNATURE
    return False


def load_points64(points: PointsLike) -> np.ndarray:
    """As ``load_points``, in float64: LAS / LAZ coordinates keep the precision of their
    scale (``lasio.read_las_xyz``), float64 arrays stay as they are; other files are
    float32 on disk and are widened. Raises as ``read_points``."""
    if isinstance(points, (str, os.PathLike, bytes, bytearray, memoryview)):
        from model.geometry.lasio import read_las_xyz  # laspy only for LAS input

        is_path = isinstance(points, (str, os.PathLike))
        if not _is_las(points):
            return read_points(points).astype(np.float64)
        try:
            return read_las_xyz(Path(points).read_bytes() if is_path else points)
        except PointCloudFormatError as exc:
            if not is_path:
                raise
            raise PointCloudFormatError(f"{points}: {exc}", exc.fmt) from exc
    arr = np.asarray(points)
    if arr.dtype == np.float64:
        as_points(arr[:0])  # the shape check, without narrowing the values
        return np.array(arr, dtype=np.float64)
    return as_points(arr).astype(np.float64)


def load_points_exact(points: PointsLike) -> np.ndarray:
    """The cloud at the precision its source holds: float64 for LAS / LAZ (scale and offset
    applied in float64) and for float64 arrays or nested lists, float32 (``load_points``)
    for the other files and arrays.

    What ``LocalRegistrar`` hands the pipeline, which voxelises in the pair's local float64
    frame: survey tiles in map coordinates (UTM: y ~ 4.5e6 m, where float32 resolves 0.5 m)
    keep their millimetres with no re-centring by the caller. Raises as ``read_points``.
    """
    if _is_las(points):
        return load_points64(points)
    if not isinstance(points, (str, os.PathLike, bytes, bytearray, memoryview)):
        arr = np.asarray(points)
        if arr.dtype == np.float64:
            return load_points64(arr)
    return load_points(points)


def shared_offset(source: np.ndarray, target: np.ndarray) -> np.ndarray | None:
    """The shift that brings a far-from-origin pair near the origin, or None when it is
    near already (every |coordinate| <= ``RECENTRE_ABOVE_M``).

    float32, the wire format, resolves 1 mm only up to about 8 km from the origin (and
    the service refuses coordinates past ``EQUIGSPR_MAX_ABS_COORDINATE``), while map and
    survey frames (UTM, state plane) put scans 1e5-1e7 m away. Both clouds are shifted
    by the same whole-metre vector (the centre of the target's bounding box), so their
    relative geometry is exact and ``uncentre`` gives the pose in the caller's frames.
    """
    finite = [a[np.isfinite(a).all(axis=1)] for a in (source, target)]
    if not any(len(a) for a in finite):
        return None
    if max(float(np.abs(a).max()) for a in finite if len(a)) <= RECENTRE_ABOVE_M:
        return None
    ref = finite[1] if len(finite[1]) else finite[0]
    return np.round((ref.min(axis=0) + ref.max(axis=0)) / 2.0)


def uncentre(T_centred: np.ndarray, offset: np.ndarray | None) -> np.ndarray:
    """The pose in the caller's frames from the pose between the shifted clouds.

    With both clouds shifted by c, ``y - c = R (x - c) + t'``, so ``t = t' + c - R c``.
    """
    T = np.array(T_centred, dtype=np.float64)
    if offset is not None:
        c = np.asarray(offset, np.float64)
        T[:3, 3] = T[:3, 3] + c - T[:3, :3] @ c
    return T


def encode_points(
    points: PointsLike,
    *,
    dtype: DType = "float32",
    compression: Compression = "zstd",
    origin: Sequence[float] | np.ndarray | None = None,
    drop_invalid: bool = True,
    level: int | None = None,
) -> dict[str, Any]:
    """A cloud as the contract's ``PointArray`` dict (ready for ``json.dumps``).

    ``float16`` halves the payload; its rounding error is up to ``|x| * 2**-11`` (0.5 mm
    at 1 m, 3 cm at 64 m), and a coordinate beyond +-65504 m is a ValueError rather than
    a silent Inf. ``drop_invalid`` removes NaN / Inf rows and exact (0, 0, 0) rows (see
    the module doc). ``origin`` is the sensor position in the cloud's frame.
    """
    if dtype not in DTYPES:
        raise ValueError(f"unknown dtype {dtype!r}; expected one of {list(DTYPES)}")
    if compression not in COMPRESSIONS:
        raise ValueError(f"unknown compression {compression!r}; expected one of {list(COMPRESSIONS)}")
    arr = load_points(points)
    if drop_invalid:
        arr = clean_points(arr)
    with np.errstate(over="ignore"):  # checked just below, with a message that says what to do
        wire = np.ascontiguousarray(arr, dtype=DTYPES[dtype])
    if dtype == "float16" and not np.isfinite(wire).all() and np.isfinite(arr).all():
        raise ValueError("coordinates beyond the float16 range (|x| > 65504); send float32")
    o = None
    if origin is not None:
        o = np.asarray(origin, dtype=np.float64).reshape(-1)
        if o.shape != (3,) or not np.isfinite(o).all():
            raise ValueError(f"origin must be three finite numbers, got {origin!r}")
    return encode_point_array(wire, dtype, compression, None if o is None else o.tolist(), level)


def decode_points(obj: Mapping[str, Any]) -> np.ndarray:
    """The (n, 3) float32 array of a ``PointArray`` dict (inverse of ``encode_points``).

    The service's own bounded decoder (``service.codecs.decode_point_array``); raises
    ``CodecError`` (a ValueError).
    """
    return decode_point_array(
        obj["data"], int(obj["count"]), obj.get("dtype", "float32"), obj.get("compression", "none")
    )
