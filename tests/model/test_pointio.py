"""Tests for model.geometry.pointio: real shared files, round trips, interop, bad input."""

from __future__ import annotations

import io
import json
import pickle
import struct
from pathlib import Path

import lzf
import numpy as np
import pytest
from plyfile import PlyData, PlyElement
from pypcd4 import Encoding, PointCloud

from model.geometry.pointio import (
    SUPPORTED_FORMATS,
    PointCloudFormatError,
    detect_format,
    read_points,
    write_bin,
    write_npy,
    write_pcd,
    write_ply,
)

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
DOCS = {"README.md", "pairs.json"}


def _data_files() -> list[Path]:
    if not DATA.is_dir():
        return []
    return sorted(p for p in DATA.rglob("*") if p.is_file() and p.name not in DOCS)


needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"shared data folder {DATA} is absent")


def _cloud(n: int = 500, seed: int = 0) -> np.ndarray:
    """float32 points with awkward values: many digits, extremes, subnormals, NaN, Inf."""
    rng = np.random.default_rng(seed)
    pts = rng.standard_normal((n, 3)) * rng.choice([1e-3, 1.0, 50.0, 1e4], (n, 1))
    pts = pts.astype(np.float32)
    pts[0] = [np.finfo(np.float32).max, -np.finfo(np.float32).tiny, 1e-45]  # 1e-45: subnormal
    pts[1] = [0.1, -1.0 / 3.0, 16777217.0]
    pts[2] = [np.nan, np.inf, -np.inf]  # readers keep invalid points
    pts[3] = [0.0, 0.0, 0.0]
    return pts


def _equal(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b, equal_nan=True)


# ----------------------------------------------------------------------------------
# Real files in ../shared/data
# ----------------------------------------------------------------------------------


@needs_data
def test_every_shared_file_has_a_reader() -> None:
    # Every non-document file is a cloud this module reads, in a folder with expectations.
    files = _data_files()
    assert len(files) >= 8
    assert {p.suffix for p in files} <= {".ply", ".bin"}
    assert {p.parent.name for p in files} == set(PLAUSIBLE)


# Expected point counts and, for small_gicp, the (0, 0, 0) invalid returns.
PLAUSIBLE = {
    "3dmatch-redkitchen": (258_000, 314_000, 0, 0),
    "kitti-00": (120_000, 128_000, 0, 0),
    "lidar-small-gicp": (68_000, 71_000, 4_500, 5_500),
}


@needs_data
@pytest.mark.parametrize("path", _data_files(), ids=lambda p: f"{p.parent.name}/{p.name}")
def test_shared_file_reads(path: Path) -> None:
    pts = read_points(path)
    assert pts.dtype == np.float32 and pts.ndim == 2 and pts.shape[1] == 3
    assert pts.flags.c_contiguous and pts.flags.writeable
    lo, hi, zlo, zhi = PLAUSIBLE[path.parent.name]
    assert lo <= len(pts) <= hi
    assert np.isfinite(pts).all(axis=1).sum() == len(pts)
    zeros = int((pts == 0).all(axis=1).sum())
    assert zlo <= zeros <= zhi
    # Metres: indoor fragments span a few metres, LiDAR scans under ~150 m.
    extent = np.abs(pts).max()
    assert extent < (10.0 if path.parent.name == "3dmatch-redkitchen" else 150.0)

    # Bytes give exactly what the path gives, sniffed where the format has a magic.
    data = path.read_bytes()
    assert _equal(read_points(data, fmt=path.suffix), pts)
    if path.suffix == ".ply":
        assert detect_format(None, data) == "ply"
        assert _equal(read_points(data), pts)

    # Independent references: plyfile's own (memory-mapped) reader, np.fromfile.
    if path.suffix == ".ply":
        v = PlyData.read(str(path))["vertex"]
        ref = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float32)
    else:
        ref = np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3]
    assert np.array_equal(pts, ref)


@needs_data
def test_pairs_json_files_all_load() -> None:
    pairs = json.loads((DATA / "pairs.json").read_text())
    assert pairs
    for pair in pairs:
        for key in ("source", "target"):
            assert read_points(DATA / pair[key]).shape[0] > 60_000


# ----------------------------------------------------------------------------------
# Round trips through every writer and encoding
# ----------------------------------------------------------------------------------

VARIANTS = [
    ("ply-binary", ".ply", lambda p, x: write_ply(p, x, binary=True)),
    ("ply-ascii", ".ply", lambda p, x: write_ply(p, x, binary=False)),
    ("pcd-ascii", ".pcd", lambda p, x: write_pcd(p, x, encoding="ascii")),
    ("pcd-binary", ".pcd", lambda p, x: write_pcd(p, x, encoding="binary")),
    ("pcd-compressed", ".pcd", lambda p, x: write_pcd(p, x, encoding="binary_compressed")),
    ("npy", ".npy", write_npy),
    ("bin", ".bin", write_bin),
]


@pytest.mark.parametrize("name,ext,writer", VARIANTS, ids=[v[0] for v in VARIANTS])
@pytest.mark.parametrize("n", [0, 1, 500])
def test_round_trip_is_exact(tmp_path: Path, name: str, ext: str, writer, n: int) -> None:
    pts = _cloud(max(n, 4))[:n]
    path = tmp_path / f"cloud{ext}"
    writer(path, pts)
    if n == 0 and ext == ".bin":
        # A 0-point KITTI scan is a 0-byte file, indistinguishable from an empty upload.
        with pytest.raises(PointCloudFormatError, match="empty input"):
            read_points(path)
        return
    got = read_points(path)
    assert _equal(got, pts), name
    data = path.read_bytes()
    assert _equal(read_points(data, fmt=ext[1:]), got)
    if ext != ".bin":  # KITTI .bin has no signature to sniff
        assert detect_format(None, data) == ext[1:]
        assert _equal(read_points(data), got)


def test_writers_accept_float64_and_store_float32(tmp_path: Path) -> None:
    pts64 = np.random.default_rng(1).standard_normal((50, 3))
    write_ply(tmp_path / "a.ply", pts64)
    assert _equal(read_points(tmp_path / "a.ply"), pts64.astype(np.float32))
    with pytest.raises(ValueError):
        write_ply(tmp_path / "b.ply", np.zeros((5, 2)))


def test_write_bin_intensity(tmp_path: Path) -> None:
    pts = _cloud(20)
    inten = np.linspace(0, 1, 20, dtype=np.float32)
    write_bin(tmp_path / "s.bin", pts, intensity=inten)
    rec = np.fromfile(tmp_path / "s.bin", dtype=np.float32).reshape(-1, 4)
    assert np.array_equal(rec[:, 3], inten)
    assert _equal(read_points(tmp_path / "s.bin"), pts)
    write_bin(tmp_path / "z.bin", pts)
    assert (np.fromfile(tmp_path / "z.bin", dtype=np.float32).reshape(-1, 4)[:, 3] == 0).all()


def test_write_npy_does_not_append_extension(tmp_path: Path) -> None:
    write_npy(tmp_path / "cloud.data", _cloud(5))
    assert (tmp_path / "cloud.data").exists() and not (tmp_path / "cloud.data.npy").exists()
    assert _equal(read_points(tmp_path / "cloud.data", fmt="npy"), _cloud(5))


def test_result_owns_its_memory() -> None:
    pts = _cloud(100)
    buf = io.BytesIO()
    np.save(buf, pts)
    data = buf.getvalue()
    got = read_points(data)
    assert got.flags.owndata and got.flags.writeable
    assert not np.shares_memory(got, np.frombuffer(data, dtype=np.uint8))


def test_bytearray_and_memoryview_sources(tmp_path: Path) -> None:
    write_ply(tmp_path / "a.ply", _cloud(30))
    data = (tmp_path / "a.ply").read_bytes()
    ref = read_points(data)
    assert _equal(read_points(bytearray(data)), ref)
    assert _equal(read_points(memoryview(data)), ref)
    with pytest.raises(TypeError):
        read_points(12345)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------------
# PLY variants written by plyfile (an independent writer)
# ----------------------------------------------------------------------------------


def _ply_bytes(elements: list[PlyElement], text: bool, byte_order: str = "<") -> bytes:
    buf = io.BytesIO()
    PlyData(elements, text=text, byte_order=byte_order).write(buf)
    return buf.getvalue()


def _rich_vertex(pts: np.ndarray, xyz_dtype: str = "f8") -> np.ndarray:
    """Vertex records with x, y, z not first and extra colour/int fields."""
    v = np.empty(
        len(pts),
        dtype=[("red", "u1"), ("z", xyz_dtype), ("y", xyz_dtype), ("intensity", "i4"), ("x", xyz_dtype), ("nx", "f4")],
    )
    v["red"], v["intensity"], v["nx"] = 7, -3, 0.5
    v["x"], v["y"], v["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    return v


FACES = np.array([([0, 1, 2],), ([2, 3, 0],)], dtype=[("vertex_indices", "i4", (3,))])


@pytest.mark.parametrize(
    "text,order", [(False, "<"), (False, ">"), (True, "=")], ids=["binary_little_endian", "binary_big_endian", "ascii"]
)
def test_ply_encodings_with_extra_fields_and_faces(text: bool, order: str) -> None:
    pts = _cloud(60)
    faces = PlyElement.describe(FACES, "face")
    data = _ply_bytes([PlyElement.describe(_rich_vertex(pts), "vertex"), faces], text, order)
    assert (b"binary_big_endian" in data[:100]) == (order == ">")
    assert _equal(read_points(data), pts)  # float64 -> float32 is exact for float32 values


@pytest.mark.parametrize("dtype", ["i2", "u1", "f4", "f8"])
def test_ply_integer_and_float_xyz(dtype: str) -> None:
    pts = np.array([[1, 2, 3], [4, 5, 6], [0, 7, 100]], dtype=np.float32)
    for text in (False, True):
        data = _ply_bytes([PlyElement.describe(_rich_vertex(pts, dtype), "vertex")], text, ">")
        assert _equal(read_points(data, fmt="ply"), pts)


@pytest.mark.parametrize("text", [False, True], ids=["binary", "ascii"])
def test_ply_vertex_after_another_element_and_with_list_property(text: bool) -> None:
    pts = _cloud(40)
    cams = np.array([(1.0, 2.0), (3.0, 4.0)], dtype=[("u", "f4"), ("v", "f4")])
    # a vertex with a list property of varying length after x, y, z: ascii reads the
    # coordinates' columns; binary cannot locate the rows without a per-row scan
    v = np.empty(len(pts), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("tags", "O")])
    v["x"], v["y"], v["z"] = pts.T
    v["tags"] = [np.arange(i % 3, dtype=np.int32) for i in range(len(pts))]
    data = _ply_bytes([PlyElement.describe(cams, "camera"), PlyElement.describe(v, "vertex")], text)
    if text:
        assert _equal(read_points(data), pts)
    else:
        _raises(data, "element 'vertex' has lists of varying length .*'tags'")
    # the same list with one length in every row is read (as a fixed-size record)
    v["tags"] = [np.arange(2, dtype=np.int32) for _ in range(len(pts))]
    data = _ply_bytes([PlyElement.describe(cams, "camera"), PlyElement.describe(v, "vertex")], text)
    assert _equal(read_points(data), pts)
    # Element before the vertex without lists: binary takes the offset, ascii skips its lines.
    plain = np.empty(len(pts), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    plain["x"], plain["y"], plain["z"] = pts.T
    data = _ply_bytes([PlyElement.describe(cams, "camera"), PlyElement.describe(plain, "vertex")], text)
    assert _equal(read_points(data), pts)


def test_ply_crlf_header() -> None:
    pts = np.array([[1.5, 2.5, 3.5], [4, 5, 6]], dtype=np.float32)
    head = (
        b"ply\r\nformat ascii 1.0\r\nelement vertex 2\r\nproperty float x\r\n"
        b"property float y\r\nproperty float z\r\nend_header\r\n"
    )
    assert _equal(read_points(head + b"1.5 2.5 3.5\r\n4 5 6\r\n"), pts)


# ----------------------------------------------------------------------------------
# PCD: interop with pypcd4 and hand-built files (PCL layouts)
# ----------------------------------------------------------------------------------


@pytest.mark.parametrize("encoding", [Encoding.BINARY, Encoding.BINARY_COMPRESSED])
def test_pcd_written_by_pypcd4(tmp_path: Path, encoding: Encoding) -> None:
    pts = _cloud(300)
    inten = np.arange(300, dtype=np.float32)
    PointCloud.from_xyzi_points(np.column_stack([pts, inten])).save(tmp_path / "a.pcd", encoding=encoding)
    assert _equal(read_points(tmp_path / "a.pcd"), pts)


def test_pcd_ascii_written_by_pypcd4(tmp_path: Path) -> None:
    # pypcd4 writes ascii with %.10f: only values it prints exactly can round-trip.
    pts = (np.arange(90, dtype=np.float32).reshape(30, 3) - 40) / 8
    PointCloud.from_xyz_points(pts).save(tmp_path / "a.pcd", encoding=Encoding.ASCII)
    assert _equal(read_points(tmp_path / "a.pcd"), pts)


@pytest.mark.parametrize("encoding", ["binary", "binary_compressed"])
def test_pcd_we_write_pypcd4_reads(tmp_path: Path, encoding: str) -> None:
    pts = _cloud(200)
    write_pcd(tmp_path / "a.pcd", pts, encoding=encoding)
    other = PointCloud.from_path(tmp_path / "a.pcd").numpy(("x", "y", "z"))
    assert _equal(other.astype(np.float32), pts)


# Fields in an awkward order: COUNT > 1, mixed types, a padding field, x/y/z not first.
PCD_FIELDS = [
    ("normal", "F", 4, 3),
    ("z", "F", 8, 1),
    ("_", "U", 1, 2),
    ("label", "U", 4, 1),
    ("x", "F", 4, 1),
    ("fpfh", "F", 4, 5),
    ("y", "I", 2, 1),
    ("rgb", "U", 4, 1),
]


def _pcd_columns(n: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(3)
    return {
        "normal": rng.standard_normal((n, 3)).astype(np.float32),
        "z": rng.standard_normal(n).astype(np.float32).astype(np.float64),
        "_": np.zeros((n, 2), dtype=np.uint8),
        "label": np.arange(n, dtype=np.uint32),
        "x": rng.standard_normal(n).astype(np.float32),
        "fpfh": rng.random((n, 5)).astype(np.float32),
        "y": rng.integers(-3000, 3000, n).astype(np.int16),
        "rgb": np.full(n, 0xFF8040, dtype=np.uint32),
    }


def _pcd_bytes(
    encoding: str, n: int = 50, *, pad_in_body: bool = True, count_line: bool = True, crlf: bool = False
) -> tuple[bytes, np.ndarray]:
    cols = _pcd_columns(n)
    fields = PCD_FIELDS
    header = [
        "# .PCD v0.7 - Point Cloud Data file format",
        "VERSION .7",
        "FIELDS " + " ".join(f[0] for f in fields),
        "SIZE " + " ".join(str(f[2]) for f in fields),
        "TYPE " + " ".join(f[1] for f in fields),
    ]
    if count_line:
        header.append("COUNT " + " ".join(str(f[3]) for f in fields))
    header += [f"WIDTH {n}", "HEIGHT 1", "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {n}", f"DATA {encoding}"]
    nl = "\r\n" if crlf else "\n"
    head = (nl.join(header) + nl).encode()
    np_type = {"F": "f", "U": "u", "I": "i"}
    dts = [np.dtype(f"<{np_type[t]}{s}") for _, t, s, _ in fields]
    if encoding == "ascii":
        rows = []
        for i in range(n):
            toks = []
            for (name, _, _, c), dt in zip(fields, dts):
                if name == "_" and not pad_in_body:
                    continue
                vals = np.atleast_1d(cols[name][i])
                toks += [repr(float(v)) if dt.kind == "f" else str(int(v)) for v in vals]
            rows.append("\t".join(toks[:2]) + "   " + " ".join(toks[2:]))  # mixed spacing
        body = ("\n".join(rows) + "\n").encode()
    elif encoding == "binary":
        rec = np.zeros(n, dtype=[(f"f{i}", dt, (f[3],)) for i, (f, dt) in enumerate(zip(fields, dts))])
        for i, f in enumerate(fields):
            rec[f"f{i}"] = cols[f[0]].reshape(n, f[3])
        body = rec.tobytes()
    else:
        raw = b"".join(
            np.ascontiguousarray(cols[f[0]].reshape(n, f[3]), dtype=dt).tobytes()
            for f, dt in zip(fields, dts)
            if pad_in_body or f[0] != "_"
        )
        comp = lzf.compress(raw, 2 * len(raw) + 16)
        body = struct.pack("<II", len(comp), len(raw)) + comp
    xyz = np.stack([cols["x"], cols["y"], cols["z"]], axis=1).astype(np.float32)
    return head + body, xyz


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
def test_pcd_count_gt1_xyz_not_first(encoding: str) -> None:
    data, xyz = _pcd_bytes(encoding)
    assert _equal(read_points(data), xyz)
    # Without the optional COUNT line, every COUNT defaults to 1: a different layout,
    # so rebuild a file whose fields all have COUNT 1.
    simple = (
        b"VERSION 0.7\nFIELDS i x y z\nSIZE 4 4 4 4\nTYPE F F F F\n"
        b"WIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n9 1 2 3\n9 4 5 6\n"
    )
    assert _equal(read_points(simple), np.array([[1, 2, 3], [4, 5, 6]], np.float32))


@pytest.mark.parametrize("encoding", ["ascii", "binary_compressed"])
def test_pcd_padding_fields_absent_from_body(encoding: str) -> None:
    # PCL's writers omit "_" padding in these encodings; both layouts must read.
    data, xyz = _pcd_bytes(encoding, pad_in_body=False)
    assert _equal(read_points(data), xyz)


def test_pcd_legacy_header_defaults() -> None:
    # As PCL reads older files: COLUMNS for FIELDS, SIZE 4 / TYPE F / COUNT 1 by
    # default, POINTS without WIDTH.
    data = b"# .PCD v.5 caf\xc3\xa9\nCOLUMNS x y z\nPOINTS 2\nDATA ascii\n1 2 3\n4 5 6\n"
    assert _equal(read_points(data), np.array([[1, 2, 3], [4, 5, 6]], np.float32))


def test_pcd_crlf_header_and_organised_cloud() -> None:
    data, xyz = _pcd_bytes("binary", crlf=True)
    assert _equal(read_points(data), xyz)
    org = (
        b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 2\nPOINTS 4\nDATA binary\n"
    ) + np.arange(12, dtype="<f4").tobytes()
    assert _equal(read_points(org), np.arange(12, dtype=np.float32).reshape(4, 3))


# ----------------------------------------------------------------------------------
# NPY variants
# ----------------------------------------------------------------------------------


def _npy_bytes(arr: np.ndarray, version: tuple[int, int] | None = None) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, arr, version=version, allow_pickle=False)
    return buf.getvalue()


@pytest.mark.parametrize("dtype", ["f2", "f4", "f8", "i2", "u1", ">f8", "i8"])
def test_npy_dtypes(dtype: str) -> None:
    base = np.array([[1, 2, 3], [4, 5, 6], [-7, 8, 0]])
    if dtype == "u1":
        base = np.abs(base)
    got = read_points(_npy_bytes(base.astype(dtype)))
    assert _equal(got, base.astype(np.float32))


def test_npy_wide_fortran_structured_and_v2() -> None:
    pts = _cloud(40)
    wide = np.column_stack([pts, np.arange(40), np.ones(40)]).astype(np.float32)
    assert _equal(read_points(_npy_bytes(wide)), pts)
    assert _equal(read_points(_npy_bytes(np.asfortranarray(wide))), pts)
    assert _equal(read_points(_npy_bytes(pts, version=(2, 0))), pts)
    rec = np.zeros(40, dtype=[("i", "f4"), ("z", "f8"), ("x", "f4"), ("y", "f4")])
    rec["x"], rec["y"], rec["z"] = pts.T
    assert _equal(read_points(_npy_bytes(rec)), pts)


# ----------------------------------------------------------------------------------
# Format names and detection
# ----------------------------------------------------------------------------------


def test_supported_formats() -> None:
    assert SUPPORTED_FORMATS == ("ply", "pcd", "npy", "bin", "las", "laz")


def test_detect_format() -> None:
    ply, pcd, npy = b"ply\nformat ascii 1.0\n", b"# .PCD v0.7\nVERSION 0.7\n", b"\x93NUMPY\x01\x00"
    assert detect_format("scan.PLY", b"") == "ply"
    assert detect_format("dir.x/scan.Pcd", b"") == "pcd"
    assert detect_format("a.NPY", b"") == "npy"
    assert detect_format("000000.bin", b"\x00" * 16) == "bin"
    assert detect_format(None, ply) == "ply"
    assert detect_format(None, b"ply\r\nformat") == "ply"
    assert detect_format(None, pcd) == "pcd"
    assert detect_format(None, b"VERSION 0.7\nFIELDS x y z\n") == "pcd"
    assert detect_format(None, b"FIELDS x y z\n") == "pcd"
    assert detect_format(None, npy) == "npy"
    assert detect_format("upload", npy) == "npy"  # no extension: magic decides
    assert detect_format("cloud.txt", ply) == "ply"  # unknown extension: magic decides
    assert detect_format("cloud.ply", pcd) == "ply"  # a known extension decides
    kitti = np.zeros((4, 4), np.float32).tobytes()
    with pytest.raises(PointCloudFormatError, match="fmt='bin'"):
        detect_format(None, kitti)  # never guessed from bytes
    with pytest.raises(PointCloudFormatError, match="'.xyz'"):
        detect_format("a.xyz", b"1 2 3\n")
    with pytest.raises(PointCloudFormatError, match="empty"):
        detect_format(None, b"")


@pytest.mark.parametrize("fmt", ["ply", "PLY", ".ply", ".Ply", " ply "])
def test_fmt_names_are_normalised(fmt: str, tmp_path: Path) -> None:
    write_ply(tmp_path / "a.dat", _cloud(10))
    assert _equal(read_points(tmp_path / "a.dat", fmt=fmt), _cloud(10))


def test_fmt_overrides_extension(tmp_path: Path) -> None:
    write_bin(tmp_path / "scan.ply", _cloud(10))  # misnamed
    assert _equal(read_points(tmp_path / "scan.ply", fmt="bin"), _cloud(10))
    with pytest.raises(PointCloudFormatError, match="PLY"):
        read_points(tmp_path / "scan.ply")


def test_unknown_fmt_and_extension(tmp_path: Path) -> None:
    with pytest.raises(PointCloudFormatError, match="unknown point-cloud format 'xyz'"):
        read_points(b"ply\n", fmt="xyz")
    (tmp_path / "a.xyz").write_bytes(b"1 2 3\n4 5 6\n")
    with pytest.raises(PointCloudFormatError, match=r"a\.xyz.*extension '\.xyz'"):
        read_points(tmp_path / "a.xyz")
    # An unknown extension with a recognisable signature still reads.
    write_pcd(tmp_path / "a.cloud", _cloud(10))
    assert _equal(read_points(tmp_path / "a.cloud"), _cloud(10))


# ----------------------------------------------------------------------------------
# Errors
# ----------------------------------------------------------------------------------


def _raises(data: bytes, match: str, fmt: str | None = None) -> PointCloudFormatError:
    with pytest.raises(PointCloudFormatError, match=match) as info:
        read_points(data, fmt=fmt)
    assert isinstance(info.value, ValueError)
    return info.value


def test_error_is_value_error_with_format() -> None:
    assert issubclass(PointCloudFormatError, ValueError)
    err = _raises(b"ply\nformat ascii 1.0\nend_header\n", "no 'vertex' element")
    assert err.fmt == "ply" and str(err).startswith("PLY: ")


@pytest.mark.parametrize("fmt", [None, *SUPPORTED_FORMATS])
def test_empty_bytes(fmt: str | None) -> None:
    _raises(b"", "empty input", fmt)


def test_empty_file_names_the_file(tmp_path: Path) -> None:
    (tmp_path / "empty.ply").write_bytes(b"")
    with pytest.raises(PointCloudFormatError, match=r"empty\.ply.*PLY: empty input"):
        read_points(tmp_path / "empty.ply")
    with pytest.raises(FileNotFoundError):
        read_points(tmp_path / "missing.ply")


def test_garbage_bytes() -> None:
    garbage = bytes(np.random.default_rng(5).integers(0, 256, 4000, dtype=np.uint8))
    _raises(garbage, "cannot tell the point-cloud format")
    _raises(garbage, "not a PLY file", "ply")
    _raises(garbage, "PCD: (truncated or )?bad header", "pcd")
    _raises(garbage, "not an NPY file", "npy")
    _raises(b"hello world, this is not a cloud", "cannot tell")
    _raises(b"\x1f\x8b\x08\x00" + garbage, "cannot tell")  # gzip
    _raises(b"# .PCD v0.7\nVERSION 0.7\n", "PLY.*looks like PCD", "ply")


def _ply_header(n: int, fmt: str = "binary_little_endian", props: str = "xyz") -> bytes:
    lines = ["ply", f"format {fmt} 1.0", f"element vertex {n}"]
    lines += [f"property float {p}" for p in props]
    return ("\n".join(lines + ["end_header"]) + "\n").encode()


def test_ply_truncated_body() -> None:
    pts = _cloud(100)
    buf = io.BytesIO()
    v = np.empty(100, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    v["x"], v["y"], v["z"] = pts.T
    PlyData([PlyElement.describe(v, "vertex")], byte_order="<").write(buf)
    data = buf.getvalue()
    _raises(data[:-1], "truncated body: the header declares 100 vertices")
    _raises(data[:-120], "truncated body")
    text = _ply_bytes([PlyElement.describe(v, "vertex")], text=True)
    _raises(text[: len(text) // 2], "truncated")


def test_ply_huge_count_is_format_error_not_memory_error() -> None:
    for fmt in ("binary_little_endian", "binary_big_endian", "ascii"):
        _raises(_ply_header(10**12, fmt) + b"\x00" * 64, "truncated body.*1000000000000")
    # Huge count on a later element forces the plyfile path: still checked up front.
    head = (
        b"ply\nformat ascii 1.0\nelement cam 1\nproperty float u\nelement vertex 1\n"
        b"property float x\nproperty float y\nproperty float z\nelement face 1000000000000\n"
        b"property list uchar int vertex_indices\nend_header\n1\n1 2 3\n"
    )
    _raises(head, "truncated body")


def test_ply_missing_properties_and_bad_headers() -> None:
    _raises(_ply_header(1, props="xy") + b"\x00" * 12, "vertex element has no z property")
    _raises(_ply_header(1, props="ab") + b"\x00" * 12, "no x/y/z properties")
    _raises(
        b"ply\nformat binary_little_endian 1.0\nelement face 1\nproperty float a\nend_header\n\x00\x00\x00\x00",
        "no 'vertex' element .*face",
    )
    _raises(b"ply\nformat foo 1.0\nend_header\n", "bad header")
    _raises(b"ply\nformat ascii 1.0\nelement vertex 2\nproperty floaty x\nend_header\n", "bad header")
    _raises(b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\n", "truncated header")
    _raises(
        b"ply\nformat ascii 1.0\nelement vertex -2\nproperty float x\nproperty float y\nproperty float z\nend_header\n",
        "negative count",
    )
    _raises(
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty list uchar float x\n"
        b"property float y\nproperty float z\nend_header\n1 0 0 0\n",
        "list properties",
    )
    _raises(b"ply\nformat ascii 1.0\ncomment caf\xc3\xa9\nend_header\n", "non-ASCII")


def test_ply_malformed_ascii_rows() -> None:
    head = _ply_header(2, "ascii")
    _raises(head + b"1.0 2.0 3.0\n4.0 5.0\n", "PLY: malformed ascii body")
    _raises(head + b"1 2 3 4\n4 5 6 7\n", "ascii rows have 4 values")
    _raises(head + b"1 2 3\n4 five 6\n", "malformed ascii body")
    _raises(head + b"1 2 3\n4 5 \xff\n", "non-ASCII")
    _raises(head + b"1.0 2.0 3.0\n4.0 5.", "truncated ascii body: .* 2 vertex rows but only 1")


PCD_HEAD = (
    "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {n}\n"
    "HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {enc}\n"
)


@pytest.mark.parametrize(
    "header,match",
    [
        ("VERSION 0.7\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nPOINTS 1\nDATA ascii\n", "FIELDS line is missing"),
        ("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nDATA ascii\n", "neither WIDTH nor POINTS"),
        ("FIELDS x y z\nWIDTH 1\nPOINTS -1\nDATA ascii\n", "POINTS must be a non-negative"),
        ("FIELDS x y z\nSIZE 4 4\nTYPE F F F\nWIDTH 1\nPOINTS 1\nDATA ascii\n", "same number of entries"),
        ("FIELDS x y z\nSIZE 4 4 4\nTYPE F F Q\nWIDTH 1\nPOINTS 1\nDATA ascii\n", "unsupported TYPE Q"),
        ("FIELDS x y z\nSIZE 4 4 3\nTYPE F F F\nWIDTH 1\nPOINTS 1\nDATA ascii\n", "unsupported TYPE F SIZE 3"),
        ("FIELDS x y w\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nPOINTS 1\nDATA ascii\n", "'z' is missing"),
        ("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 2 1 1\nWIDTH 1\nPOINTS 1\nDATA ascii\n", "COUNT 2"),
        ("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 2\nPOINTS 3\nDATA ascii\n", "WIDTH x HEIGHT"),
        ("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH two\nPOINTS 2\nDATA ascii\n", "WIDTH must be integers"),
        ("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nPOINTS 1\nDATA zip\n", "DATA 'zip'"),
        ("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nPOINTS 1\nBOGUS 1\nDATA ascii\n", "unknown line 'BOGUS 1'"),
        ("FIELDS x y z\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nDATA ascii\n", "FIELDS appears twice"),
        ("VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nPOINTS 1\n", "no 'DATA' line"),
    ],
)
def test_pcd_bad_header(header: str, match: str) -> None:
    body = b"1 2 3\n" if "DATA" in header else b""
    err = _raises(header.encode() + body, match)
    assert err.fmt == "pcd"


def test_pcd_truncated_and_corrupt_bodies(tmp_path: Path) -> None:
    pts = _cloud(100)
    for enc in ("binary", "binary_compressed", "ascii"):
        write_pcd(tmp_path / f"{enc}.pcd", pts, encoding=enc)
    binary = (tmp_path / "binary.pcd").read_bytes()
    _raises(binary[:-1], "truncated binary body: the header declares 100 points")
    _raises(binary[:-12], "truncated binary body")  # pypcd4 silently returns 99 points
    comp = (tmp_path / "binary_compressed.pcd").read_bytes()
    _raises(comp[:-5], "truncated binary_compressed body")
    head_len = comp.index(b"DATA binary_compressed\n") + len("DATA binary_compressed\n")
    _raises(comp[: head_len + 4], "size prefix is missing")
    flipped = bytearray(comp)
    flipped[head_len + 8 :] = bytes(len(comp) - head_len - 8)  # zeroed LZF stream
    _raises(bytes(flipped), "corrupt binary_compressed body")
    ascii_ = (tmp_path / "ascii.pcd").read_bytes()
    _raises(ascii_[: len(ascii_) // 2], "truncated ascii body")
    _raises(PCD_HEAD.format(n=2, enc="ascii").encode() + b"1.0 2.0 3.0\n4.0 5.0\n", "malformed ascii")


def test_pcd_huge_counts_are_format_errors() -> None:
    n = 10**12
    for enc in ("binary", "ascii"):
        _raises(PCD_HEAD.format(n=n, enc=enc).encode() + b"\x00" * 64, "truncated")
    head = PCD_HEAD.format(n=n, enc="binary_compressed").encode()
    _raises(head + struct.pack("<II", 10, 0xFFFFFFFF) + b"x" * 10, "header declares")
    # Plausible sizes but an impossible compression ratio: refused before allocating.
    head = PCD_HEAD.format(n=300_000_000, enc="binary_compressed").encode()
    _raises(head + struct.pack("<II", 10, 3_600_000_000) + b"x" * 10, "LZF expands at most")


def test_bin_length_not_multiple_of_16(tmp_path: Path) -> None:
    data = np.zeros((10, 4), np.float32).tobytes()
    _raises(data[:-4], "not a multiple of 16", "bin")
    (tmp_path / "scan.bin").write_bytes(data[:-1])
    with pytest.raises(PointCloudFormatError, match=r"scan\.bin.*not a multiple of 16"):
        read_points(tmp_path / "scan.bin")


def test_npy_headers_are_parsed_one_thread_at_a_time(monkeypatch) -> None:
    """numpy parses NPY headers with ast.literal_eval, which CPython 3.11 cannot run in two
    threads at once (gh-106905: SystemError "AST constructor recursion depth mismatch", as
    equigspr batch once recorded for a pair): readers in several threads take turns at the
    header, and every read is right."""
    import threading
    import time

    real = np.lib.format.read_array_header_1_0
    guard, inside, most = threading.Lock(), [0], [0]

    def slow_header(stream, *args, **kwargs):
        with guard:
            inside[0] += 1
            most[0] = max(most[0], inside[0])
        time.sleep(0.002)  # widen the window that two threads would share
        try:
            return real(stream, *args, **kwargs)
        finally:
            with guard:
                inside[0] -= 1

    monkeypatch.setattr(np.lib.format, "read_array_header_1_0", slow_header)
    rng = np.random.default_rng(3)
    clouds = [rng.normal(size=(50 + k, 3)).astype(np.float32) for k in range(6)]
    got: dict[int, list[np.ndarray]] = {}

    def read(k: int) -> None:
        got[k] = [read_points(_npy_bytes(clouds[k]), fmt="npy") for _ in range(5)]

    threads = [threading.Thread(target=read, args=(k,)) for k in range(len(clouds))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert most[0] == 1
    assert all(np.array_equal(a, clouds[k]) for k, arrays in got.items() for a in arrays) and len(got) == 6


def test_npy_errors() -> None:
    _raises(_npy_bytes(np.zeros((10, 2), np.float32)), r"shape \(10, 2\)")
    _raises(_npy_bytes(np.zeros(12, np.float32)), r"shape \(12,\)")
    _raises(_npy_bytes(np.zeros((2, 3, 3), np.float32)), r"shape \(2, 3, 3\)")
    _raises(_npy_bytes(np.zeros((4, 3), bool)), "not an integer or floating-point")
    _raises(_npy_bytes(np.zeros((4, 3), complex)), "not an integer or floating-point")
    _raises(_npy_bytes(np.zeros(4, dtype=[("a", "f4"), ("b", "f4")])), "fields x, y, z")

    buf = io.BytesIO()
    np.save(buf, np.array([[1, 2, 3]], dtype=object), allow_pickle=True)
    _raises(buf.getvalue(), "Python objects")
    buf = io.BytesIO()
    np.save(buf, {"points": [1, 2, 3]}, allow_pickle=True)  # a pickled dict
    _raises(buf.getvalue(), "Python objects")
    _raises(pickle.dumps(np.zeros((3, 3))), "looks like a Python pickle", "npy")

    good = _npy_bytes(np.zeros((10, 3), np.float32))
    _raises(good[:-1], r"truncated: shape \(10, 3\)")
    hdr = {"descr": "<f4", "fortran_order": False, "shape": (10**12, 3)}
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, hdr)
    _raises(buf.getvalue() + b"\x00" * 48, r"truncated: shape \(1000000000000, 3\)")
    _raises(b"\x93NUMPY\x01\x00\x10\x00{'descr': 'bad'}\n", "bad header")
