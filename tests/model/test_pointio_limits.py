"""pointio against hostile files (issue 15): header counts are checked against the caller's
limits before anything of that size is read or allocated, every layout is read without a
per-row Python loop, and a header that disagrees with its body is an error."""

from __future__ import annotations

import io
import struct
import tracemalloc
from pathlib import Path

import numpy as np
import plyfile
import pytest

from model.geometry import pointio
from model.geometry.pointio import (
    DecodeTooLargeError,
    PointCloudFormatError,
    TooManyPointsError,
    probe_points,
    read_points,
    write_bin,
    write_npy,
    write_pcd,
    write_ply,
)
from tests.service import hostile_payloads as hp


def _peak_bytes(fn) -> int:
    tracemalloc.start()
    try:
        fn()
    except PointCloudFormatError:
        pass
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak


def _no_body_parsers(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make every row parser fail loudly: a limit must trip before any of them runs."""

    def boom(*a, **k):
        raise AssertionError("the body was parsed before the limit was checked")

    monkeypatch.setattr(np, "loadtxt", boom)
    monkeypatch.setattr(plyfile.PlyData, "read", boom)


def test_lzf_bomb_is_refused_before_decompressing() -> None:
    bomb = hp.pcd_lzf_bomb(2_000_000)  # 24 MB of points in a 270 kB file
    assert len(bomb) < 300_000
    with pytest.raises(TooManyPointsError) as info:
        read_points(bomb, max_points=10_000)
    assert (info.value.count, info.value.limit, info.value.fmt) == (2_000_000, 10_000, "pcd")
    assert "declares 2000000 points, over the limit of 10000" in str(info.value)
    assert _peak_bytes(lambda: read_points(bomb, max_points=10_000)) < 2_000_000
    # under the point limit, the decompressed block is bounded by max_bytes
    header = probe_points(bomb)
    assert (header.fmt, header.points) == ("pcd", 2_000_000)
    assert header.decode_bytes == 24_000_000 + struct.unpack_from("<I", bomb, bomb.index(b"compressed\n") + 11)[0]
    with pytest.raises(DecodeTooLargeError, match="binary_compressed body needs .* over the limit of 1000000"):
        read_points(bomb, max_bytes=1_000_000)
    assert _peak_bytes(lambda: read_points(bomb, max_bytes=1_000_000)) < 2_000_000
    # and within both limits the bomb is a cloud of zeros, read exactly
    pts = read_points(hp.pcd_lzf_bomb(5000), max_points=5000, max_bytes=10**6)
    assert pts.shape == (5000, 3) and not pts.any()


@pytest.mark.parametrize("text", [False, True], ids=["binary", "ascii"])
def test_ply_with_list_rows_before_the_vertices_is_read_vectorised(text: bool, monkeypatch) -> None:
    rows = 200_000
    data = hp.ply_list_before_vertex(rows, text=text, vertices=4)
    monkeypatch.setattr(plyfile.PlyData, "read", lambda *a, **k: pytest.fail("plyfile's per-row reader ran"))
    pts = read_points(data)
    expected = (
        (np.arange(4)[:, None] + np.arange(3)).astype(np.float32)
        if text
        else np.arange(12, dtype=np.float32).reshape(4, 3)
    )
    np.testing.assert_array_equal(pts, expected)
    assert probe_points(data).points == 4


def test_ply_lists_of_varying_length_before_the_vertices_are_refused() -> None:
    head = (
        b"ply\nformat binary_little_endian 1.0\nelement face 3\nproperty list uchar int vertex_indices\n"
        b"element vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    )
    faces = b"\x01" + struct.pack("<i", 0) + b"\x02" + struct.pack("<ii", 0, 1) + b"\x00"
    data = head + faces + np.zeros(3, "<f4").tobytes()
    with pytest.raises(
        PointCloudFormatError, match="element 'face' .* varying length .*Write the vertex element first"
    ):
        read_points(data)
    # triangles (the common case) are a fixed-size record
    tri = (b"\x03" + struct.pack("<iii", 0, 1, 2)) * 3
    pts = read_points(head + tri + np.array([1, 2, 3], "<f4").tobytes())
    np.testing.assert_array_equal(pts, [[1, 2, 3]])


@pytest.mark.parametrize("build,fmt", [(hp.ply_ascii_rows, "ply"), (hp.pcd_ascii_rows, "pcd")])
def test_ascii_over_the_point_limit_is_refused_from_its_header(build, fmt: str, monkeypatch) -> None:
    data = build(100_000)
    _no_body_parsers(monkeypatch)
    with pytest.raises(TooManyPointsError, match="declares 100000 points, over the limit of 1000") as info:
        read_points(data, max_points=1000)
    assert info.value.fmt == fmt


def test_ascii_table_is_bounded_by_max_bytes(monkeypatch) -> None:
    data = hp.ply_ascii_rows(10_000)
    header = probe_points(data)
    assert header.decode_bytes >= 10_000 * 3 * 8  # the float64 table at least
    _no_body_parsers(monkeypatch)
    with pytest.raises(DecodeTooLargeError, match="ascii vertex rows need"):
        read_points(data, max_bytes=100_000)


def test_every_format_checks_its_count_before_reading(tmp_path: Path) -> None:
    pts = np.random.default_rng(0).normal(size=(500, 3)).astype(np.float32)
    writers = {"a.ply": write_ply, "b.pcd": write_pcd, "c.npy": write_npy, "d.bin": write_bin}
    for name, write in writers.items():
        write(tmp_path / name, pts)
        data = (tmp_path / name).read_bytes()
        fmt = name.split(".")[1]
        assert probe_points(data, fmt).points == 500
        np.testing.assert_array_equal(read_points(data, fmt, max_points=500), pts)
        with pytest.raises(TooManyPointsError):
            read_points(data, fmt, max_points=499)
        # a path keeps the error's type and names the file
        with pytest.raises(TooManyPointsError, match=rf"{name}: .*over the limit of 10"):
            read_points(tmp_path / name, max_points=10)


def test_npy_negative_and_oversized_shapes() -> None:
    with pytest.raises(PointCloudFormatError, match=r"shape \(-1, 3\) has a negative dimension"):
        read_points(hp.npy_negative_shape(-1), "npy")
    with pytest.raises(PointCloudFormatError, match="negative dimension"):
        probe_points(hp.npy_negative_shape(-7), "npy")
    buf = io.BytesIO()
    np.save(buf, np.zeros((4, 3), np.float32))
    with pytest.raises(PointCloudFormatError, match=r"holds 12 bytes after the \(4, 3\) array"):
        read_points(buf.getvalue() + b"\x00" * 12, "npy")


@pytest.mark.parametrize("text", [False, True], ids=["binary", "ascii"])
def test_ply_with_more_vertices_than_declared_is_an_error(text: bool) -> None:
    data = hp.ply_more_vertices_than_declared(3, 5, text=text)
    match = "holds 2 vertices more than the header declares" if not text else "holds more rows than the header"
    with pytest.raises(PointCloudFormatError, match=match):
        read_points(data)
    exact = hp.ply_more_vertices_than_declared(5, 5, text=text)
    assert read_points(exact).shape == (5, 3)
    assert read_points(exact + (b"\n" if text else b"")).shape == (5, 3)  # a trailing newline is no row


def test_pcd_with_more_points_than_declared_is_an_error(tmp_path: Path) -> None:
    pts = np.arange(30, dtype=np.float32).reshape(10, 3)
    write_pcd(tmp_path / "b.pcd", pts, encoding="binary")
    write_pcd(tmp_path / "a.pcd", pts, encoding="ascii")
    binary = (tmp_path / "b.pcd").read_bytes()
    with pytest.raises(PointCloudFormatError, match="holds 2 points more than the header declares"):
        read_points(binary + pts[:2].tobytes(), "pcd")
    text = (tmp_path / "a.pcd").read_bytes()
    with pytest.raises(PointCloudFormatError, match="holds more rows than the header declares"):
        read_points(text + b"1 2 3\n", "pcd")


def test_kitti_bin_over_the_limit_is_refused_without_a_copy() -> None:
    data = np.zeros((300_000, 4), "<f4").tobytes()  # 4.8 MB
    assert _peak_bytes(lambda: read_points(data, "bin", max_points=1000)) < 100_000
    with pytest.raises(TooManyPointsError, match="declares 300000 points"):
        read_points(data, "bin", max_points=1000)


def test_probe_matches_what_read_allocates() -> None:
    """decode_bytes is an upper bound of what a read allocates besides its result."""
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(20_000, 3)).astype(np.float32)
    cases = {
        "ascii ply": hp.ply_ascii_rows(20_000),
        "lzf pcd": hp.pcd_lzf_bomb(20_000),
    }
    buf = io.BytesIO()
    np.save(buf, np.asfortranarray(pts))
    cases["fortran npy"] = buf.getvalue()
    for name, data in cases.items():
        header = probe_points(data)
        peak = _peak_bytes(lambda: read_points(data))
        assert peak <= header.decode_bytes + header.result_bytes + 256 * 1024, (name, peak, header)


def test_read_limits_are_exported() -> None:
    assert issubclass(TooManyPointsError, PointCloudFormatError)
    assert issubclass(DecodeTooLargeError, PointCloudFormatError)
    assert {"probe_points", "TooManyPointsError", "DecodeTooLargeError", "CloudHeader"} <= set(pointio.__all__)
