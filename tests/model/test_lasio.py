"""LAS / LAZ reading (model/geometry/lasio.py) and its place in ``read_points``."""

from __future__ import annotations

import io

import laspy
import numpy as np
import pytest

from model.geometry.lasio import las_header, read_las_xyz, write_las
from model.geometry.pointio import PointCloudFormatError, detect_format, read_points

UTM = np.array([512345.0, 4512345.0, 250.0])  # a survey cloud's typical frame


def survey_points(n: int = 3000, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0.0, 80.0, (n, 3)) + UTM


@pytest.mark.parametrize("ext", ["las", "laz"])
def test_scale_and_offset_are_applied_in_float64(tmp_path, ext: str) -> None:
    pts = survey_points()
    path = tmp_path / f"tile.{ext}"
    write_las(path, pts, scale=0.001)
    data = path.read_bytes()
    assert data[:4] == b"LASF"
    assert las_header(data).compressed is (ext == "laz")
    xyz = read_las_xyz(data)
    assert xyz.dtype == np.float64 and xyz.shape == pts.shape
    # the millimetre grid of the file, not float32's half metre at y = 4.5e6 m
    assert np.abs(xyz - pts).max() <= 0.0005 + 1e-9


def test_a_file_with_its_own_scale_and_offset(tmp_path) -> None:
    """A header written by another tool (point format 3, 1 cm scale, odd offsets)."""
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = np.array([0.01, 0.01, 0.01])
    header.offsets = np.array([-1234.5, 987.25, 10.0])
    las = laspy.LasData(header)
    las.X = np.array([0, 100, -250], np.int32)
    las.Y = np.array([5, 0, 7], np.int32)
    las.Z = np.array([-1, 2, 3], np.int32)
    buf = io.BytesIO()
    las.write(buf)
    xyz = read_las_xyz(buf.getvalue())
    np.testing.assert_allclose(xyz[:, 0], [-1234.5, -1233.5, -1237.0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(xyz[:, 1], [987.3, 987.25, 987.32], rtol=0, atol=1e-9)
    np.testing.assert_allclose(xyz[:, 2], [9.99, 10.02, 10.03], rtol=0, atol=1e-9)


@pytest.mark.parametrize("ext", ["las", "laz"])
def test_read_points_dispatches_las_and_laz(tmp_path, ext: str) -> None:
    pts = survey_points(500) - UTM  # near the origin: float32 keeps it
    path = tmp_path / f"scan.{ext.upper()}"
    write_las(path, pts, compress=ext == "laz")
    out = read_points(path)
    assert out.dtype == np.float32 and out.flags.c_contiguous
    np.testing.assert_allclose(out, pts, atol=6e-4)
    data = path.read_bytes()
    assert detect_format(None, data) == "las"  # sniffed from the signature; lasio reads LAZ too
    np.testing.assert_array_equal(read_points(data), out)


@pytest.mark.parametrize("ext", ["las", "laz"])
def test_the_header_count_is_checked_before_reading(tmp_path, ext: str) -> None:
    path = tmp_path / f"big.{ext}"
    write_las(path, survey_points(2000))
    with pytest.raises(PointCloudFormatError, match="declares 2000 points, over the limit of 1999") as exc:
        read_las_xyz(path.read_bytes(), max_points=1999)
    assert exc.value.fmt == ext
    assert len(read_las_xyz(path.read_bytes(), max_points=2000)) == 2000


@pytest.mark.parametrize("ext", ["las", "laz"])
def test_truncated_files_are_errors_not_shorter_clouds(tmp_path, ext: str) -> None:
    path = tmp_path / f"cut.{ext}"
    write_las(path, survey_points(2000))
    data = path.read_bytes()
    with pytest.raises(PointCloudFormatError, match=r"truncated|corrupt"):
        read_points(data[: len(data) * 2 // 3])
    with pytest.raises(PointCloudFormatError, match="unreadable header"):
        read_points(data[:60], "las")


def test_an_empty_tile_is_an_empty_cloud(tmp_path) -> None:
    path = tmp_path / "empty.las"
    write_las(path, np.zeros((0, 3)))
    assert read_points(path).shape == (0, 3)


def test_not_a_las_file() -> None:
    with pytest.raises(PointCloudFormatError, match="no LAS file signature"):
        read_las_xyz(b"ply\nformat ascii 1.0\n")
