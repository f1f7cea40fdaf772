"""PointArray codec: round trips, every malformed input, bounded decompression."""

from __future__ import annotations

import base64
import io
import resource

import lz4.frame
import numpy as np
import pytest
import zstandard

from service.codecs import CodecError, decode_point_array, decompress_bounded, encode_point_array


def cloud(n: int = 1000, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(n, 3)).astype(np.float32) * 10


@pytest.mark.parametrize("compression", ["none", "zstd", "lz4"])
@pytest.mark.parametrize("dtype", ["float32", "float16"])
def test_round_trip(dtype: str, compression: str) -> None:
    pts = cloud()
    arr = encode_point_array(pts, dtype=dtype, compression=compression, origin=[1, 2, 3])  # type: ignore[arg-type]
    assert arr["count"] == len(pts) and arr["origin"] == [1.0, 2.0, 3.0]
    out = decode_point_array(arr["data"], arr["count"], arr["dtype"], arr["compression"])
    assert out.dtype == np.float32 and out.shape == pts.shape and out.flags.writeable
    expect = pts.astype(np.float16).astype(np.float32) if dtype == "float16" else pts
    np.testing.assert_array_equal(out, expect)


def test_little_endian_row_major() -> None:
    pts = np.arange(12, dtype=np.float32).reshape(4, 3)
    data = base64.b64encode(pts.astype("<f4").tobytes()).decode()
    np.testing.assert_array_equal(decode_point_array(data, 4), pts)
    assert encode_point_array(pts)["data"] == data


def _b64(raw: bytes) -> str:
    return base64.b64encode(raw).decode()


RAW = cloud(10).tobytes()


@pytest.mark.parametrize(
    "data,count,dtype,compression,code,field",
    [
        ("!!!!", 1, "float32", "none", "invalid_base64", "data"),
        (_b64(RAW)[:-1], 10, "float32", "none", "invalid_base64", "data"),  # bad padding
        (_b64(RAW)[:20] + "\n" + _b64(RAW)[20:], 10, "float32", "none", "invalid_base64", "data"),
        (_b64(RAW), 10, "float32", "zstd", "decompression_failed", "data"),  # not compressed at all
        (_b64(RAW), 10, "float32", "lz4", "decompression_failed", "data"),
        (_b64(lz4.frame.compress(RAW)), 10, "float32", "zstd", "decompression_failed", "data"),  # wrong codec
        (
            _b64(zstandard.ZstdCompressor().compress(RAW) + b"junk"),
            10,
            "float32",
            "zstd",
            "decompression_failed",
            "data",
        ),
        (_b64(lz4.frame.compress(RAW)[:-6]), 10, "float32", "lz4", "decompression_failed", "data"),  # truncated
        (_b64(RAW), 11, "float32", "none", "count_mismatch", "data"),
        (_b64(RAW), 9, "float32", "none", "count_mismatch", "data"),
        (_b64(RAW[:-4]), 10, "float32", "none", "byte_length", "data"),  # odd byte length
        (_b64(RAW + b"\0"), 10, "float32", "none", "count_mismatch", "data"),  # more than count rows
        (_b64(zstandard.ZstdCompressor().compress(RAW[:-4])), 10, "float32", "zstd", "byte_length", "data"),
        (_b64(zstandard.ZstdCompressor().compress(RAW)), 9, "float32", "zstd", "count_mismatch", "data"),
        (_b64(lz4.frame.compress(RAW)), 12, "float32", "lz4", "count_mismatch", "data"),
        (_b64(RAW), 10, "float64", "none", "invalid_value", "dtype"),
        (_b64(RAW), 10, "float32", "gzip", "invalid_value", "compression"),
        (_b64(RAW[:-4]), 20, "float16", "none", "byte_length", "data"),
        (_b64(RAW), 10, "float32", "none", "too_many_points", "count"),  # with max_points=5 below
    ],
)
def test_malformed(data, count, dtype, compression, code, field) -> None:
    max_points = 5 if code == "too_many_points" else None
    with pytest.raises(CodecError) as ei:
        decode_point_array(data, count, dtype, compression, max_points=max_points)
    assert ei.value.code == code, ei.value.message
    assert ei.value.field == field
    assert ei.value.status in (400, 422)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("dtype", ["float32", "float16"])
def test_non_finite(bad: float, dtype: str) -> None:
    pts = cloud(10)
    pts[7, 1] = bad
    arr = encode_point_array(pts, dtype=dtype)  # type: ignore[arg-type]
    with pytest.raises(CodecError) as ei:
        decode_point_array(arr["data"], 10, dtype)
    assert ei.value.code == "non_finite" and ei.value.status == 422 and "row 7" in ei.value.message


def test_float16_overflow_is_non_finite() -> None:
    with np.errstate(over="ignore"):
        raw = np.full((3, 3), 70000.0, np.float32).astype(np.float16)  # inf in float16
    with pytest.raises(CodecError, match="NaN or Inf"):
        decode_point_array(_b64(raw.tobytes()), 3, "float16")


def test_coordinate_limit() -> None:
    arr = encode_point_array(np.array([[0, 0, 2e6]], np.float32))
    with pytest.raises(CodecError) as ei:
        decode_point_array(arr["data"], 1, max_abs=1e6)
    assert ei.value.code == "coordinate_out_of_range"


def test_zero_points_decode_to_empty() -> None:
    for compression in ("none", "zstd", "lz4"):
        arr = encode_point_array(np.zeros((0, 3), np.float32), compression=compression)  # type: ignore[arg-type]
        assert decode_point_array(arr["data"], 0, compression=compression).shape == (0, 3)


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def test_zstd_bomb_is_bounded() -> None:
    # 1 GiB of zeros that declares its size in the frame header (python-zstandard's
    # decompress() would trust that header and allocate it)
    buf = io.BytesIO()
    with zstandard.ZstdCompressor().stream_writer(buf, closefd=False, size=1 << 30) as w:
        chunk = bytes(1 << 20)
        for _ in range(1024):
            w.write(chunk)
    bomb = buf.getvalue()
    assert len(bomb) < 100_000
    before = _rss_mb()
    out = decompress_bounded(bomb, "zstd", 12 * 1000 + 1)
    assert len(out) == 12 * 1000 + 1
    with pytest.raises(CodecError) as ei:
        decode_point_array(_b64(bomb), 1000, compression="zstd")
    assert ei.value.code == "count_mismatch" and "more than" in ei.value.message
    assert _rss_mb() - before < 64


def test_lz4_bomb_is_bounded() -> None:
    c = lz4.frame.LZ4FrameCompressor()
    parts = [c.begin(source_size=1 << 28)]
    parts += [c.compress(bytes(1 << 20)) for _ in range(256)]
    parts.append(c.flush())
    bomb = b"".join(parts)
    before = _rss_mb()
    with pytest.raises(CodecError) as ei:
        decode_point_array(_b64(bomb), 1000, compression="lz4")
    assert ei.value.code == "count_mismatch"
    assert _rss_mb() - before < 64


def test_concatenated_frames_are_one_stream() -> None:
    pts = cloud(20)
    a, b = pts[:8].tobytes(), pts[8:].tobytes()
    z = zstandard.ZstdCompressor()
    out = decode_point_array(_b64(z.compress(a) + z.compress(b)), 20, compression="zstd")
    np.testing.assert_array_equal(out, pts)
    out = decode_point_array(_b64(lz4.frame.compress(a) + lz4.frame.compress(b)), 20, compression="lz4")
    np.testing.assert_array_equal(out, pts)
