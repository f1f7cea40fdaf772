"""PointArray codec: base64 of the little-endian row-major (n, 3) array, optionally
compressed (zstd, lz4 frame), float32 or float16 (DESIGN.md, HTTP contract).

``decode_point_array`` is what the service runs on every JSON cloud; ``encode_point_array``
is what a client runs (the benchmark and the tests use it). Decoding never trusts a
size it was told: the expected size is ``count * 3 * itemsize`` and decompression stops
one byte after it, whatever a zstd or lz4 frame header claims, so a decompression bomb
costs at most ``count * 12 + 1`` bytes (``count`` itself is bounded by the caller before
anything is decoded).

Errors are ``CodecError`` with an HTTP status, a stable ``code`` and the offending
``field`` relative to the PointArray (``data``, ``count``); the caller prefixes the path
(``source.data``, ``pairs[3].target.data``).
"""

from __future__ import annotations

import binascii
import io
from typing import Literal, Sequence

import numpy as np
import pybase64

__all__ = [
    "DTYPES",
    "COMPRESSIONS",
    "CodecError",
    "decode_point_array",
    "encode_point_array",
    "decompress_bounded",
]

DTYPES: dict[str, np.dtype] = {"float32": np.dtype("<f4"), "float16": np.dtype("<f2")}
COMPRESSIONS: tuple[str, ...] = ("none", "zstd", "lz4")
DType = Literal["float32", "float16"]
Compression = Literal["none", "zstd", "lz4"]


class CodecError(ValueError):
    """A PointArray that cannot be decoded; ``status`` is the HTTP status to answer."""

    def __init__(self, message: str, code: str, field: str | None = "data", status: int = 400):
        super().__init__(message)
        self.message = message
        self.code = code
        self.field = field
        self.status = status


def decompress_bounded(payload: bytes, compression: str, limit: int) -> bytes:
    """Decompress ``payload``, producing at most ``limit`` bytes.

    Returns the decompressed bytes (``len <= limit``); the caller asks for one byte
    more than it expects, so "too long" shows as ``len == limit``. Frame headers'
    declared sizes are ignored (python-zstandard's ``decompress(max_output_size=)``
    honours the header's content size instead of the bound, so it is not used).
    """
    if compression == "none":
        return payload
    if compression == "zstd":
        import zstandard

        try:
            reader = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(payload), read_across_frames=True)
            out = reader.read(limit)
            # a complete stream ends exactly at a frame boundary: a further read is empty
            # (and raises for trailing garbage)
            if len(out) < limit:
                reader.read(1)
            return out
        except zstandard.ZstdError as exc:
            raise CodecError(f"data is not valid zstd: {exc}", "decompression_failed") from None
    if compression == "lz4":
        import lz4.frame

        chunks: list[bytes] = []
        produced = 0
        rest = payload
        try:
            # concatenated frames are legal lz4; decode them one by one within the bound
            while rest and produced < limit:
                dec = lz4.frame.LZ4FrameDecompressor()
                chunk = dec.decompress(rest, max_length=limit - produced)
                chunks.append(chunk)
                produced += len(chunk)
                if not dec.eof:
                    if produced < limit:
                        raise CodecError("data is a truncated lz4 frame", "decompression_failed")
                    break
                rest = dec.unused_data or b""
        except RuntimeError as exc:  # lz4.frame raises RuntimeError for corrupt frames
            raise CodecError(f"data is not a valid lz4 frame: {exc}", "decompression_failed") from None
        return b"".join(chunks)
    raise CodecError(
        f"unknown compression {compression!r}; expected one of {list(COMPRESSIONS)}",
        "invalid_value",
        "compression",
        422,
    )


def decode_point_array(
    data: str,
    count: int,
    dtype: str = "float32",
    compression: str = "none",
    max_points: int | None = None,
    max_abs: float | None = None,
) -> np.ndarray:
    """PointArray fields -> a new float32 (count, 3) array, every value checked finite.

    Raises ``CodecError``: 422 ``too_many_points`` (count over ``max_points``, checked
    before decoding), 400 ``invalid_base64``, ``decompression_failed``,
    ``byte_length`` (not a whole number of xyz rows), ``count_mismatch``; 422
    ``non_finite`` (NaN or Inf) and ``coordinate_out_of_range`` (over ``max_abs``).
    """
    if dtype not in DTYPES:
        raise CodecError(f"unknown dtype {dtype!r}; expected one of {list(DTYPES)}", "invalid_value", "dtype", 422)
    if count < 0:
        raise CodecError("count must be >= 0", "invalid_value", "count", 422)
    if max_points is not None and count > max_points:
        raise CodecError(
            f"count {count} is over the limit of {max_points} points per cloud", "too_many_points", "count", 422
        )
    dt = DTYPES[dtype]
    row = 3 * dt.itemsize
    expected = count * row
    if compression == "none" and len(data) > 4 * ((expected + 2) // 3) + 4:
        # cheap early bound: no need to decode a string that cannot be `count` rows
        raise CodecError(f"data holds more than the {expected} bytes of {count} {dtype} xyz rows", "count_mismatch")
    try:
        # pybase64 (SIMD): the standard library's decoder is many times slower and holds
        # the GIL throughout (docs/service-benchmark.md, decode)
        raw = pybase64.b64decode(data, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise CodecError(
            f"data is not valid base64 (standard alphabet, padded, no whitespace): {exc}", "invalid_base64"
        ) from None
    if compression != "none" and compression in COMPRESSIONS and not raw and expected:
        raise CodecError(f"data is empty but count is {count}", "count_mismatch")
    raw = decompress_bounded(raw, compression, expected + 1)
    if len(raw) > expected:  # (decompression stopped one byte past the expected size)
        raise CodecError(
            f"count is {count} but data holds more than {count} {dtype} xyz rows ({expected} bytes)", "count_mismatch"
        )
    if len(raw) % row:
        raise CodecError(
            f"data decodes to {len(raw)} bytes{' (decompressed)' if compression != 'none' else ''}, "
            f"not a whole number of {row}-byte {dtype} xyz rows",
            "byte_length",
        )
    if len(raw) != expected:
        raise CodecError(f"count is {count} but data holds {len(raw) // row} {dtype} xyz rows", "count_mismatch")
    points = np.frombuffer(raw, dtype=dt).reshape(count, 3).astype(np.float32)  # always a fresh copy
    # one pass: the largest |coordinate| is NaN or Inf exactly when some value is
    big = float(np.abs(points).max()) if count else 0.0
    if not np.isfinite(big):
        bad = int(np.flatnonzero(~np.isfinite(points).all(axis=1))[0])
        raise CodecError(
            f"data holds NaN or Inf (first at row {bad}); drop invalid points before sending", "non_finite", "data", 422
        )
    if max_abs is not None and count:
        if big > max_abs:
            raise CodecError(
                f"a coordinate of {float(big):.4g} m is over the limit of {max_abs:g} m; "
                "re-centre the cloud (e.g. subtract a map origin) before sending",
                "coordinate_out_of_range",
                "data",
                422,
            )
    return points


def encode_point_array(
    points: np.ndarray,
    dtype: DType = "float32",
    compression: Compression = "none",
    origin: Sequence[float] | None = None,
    level: int | None = None,
) -> dict:
    """An (n, 3) array -> a PointArray dict for the JSON body: the one encoder of the wire
    format (the client's ``encode_points`` adds file reading and validation on top)."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {pts.shape}")
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {list(DTYPES)}")
    raw = np.ascontiguousarray(pts, dtype=DTYPES[dtype]).tobytes()
    if compression == "zstd":
        import zstandard

        # level 3 (zstd's default; sizes and times: docs/service-benchmark.md); the frame
        # records the content size, so the receiver can bound its allocation
        raw = zstandard.ZstdCompressor(level=3 if level is None else level, write_content_size=True).compress(raw)
    elif compression == "lz4":
        import lz4.frame

        # the lz4 *frame* format (self-describing, with the content size), not a raw block
        raw = lz4.frame.compress(raw, compression_level=0 if level is None else level, store_size=True)
    elif compression != "none":
        raise ValueError(f"compression must be one of {list(COMPRESSIONS)}")
    out = {
        "data": pybase64.b64encode(raw).decode("ascii"),
        "dtype": dtype,
        "count": int(len(pts)),
        "compression": compression,
    }
    if origin is not None:
        out["origin"] = [float(x) for x in origin]
    return out
