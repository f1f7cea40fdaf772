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

import io
import os
import struct
from pathlib import Path
from typing import Callable, Union

import numpy as np
import plyfile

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

SUPPORTED_FORMATS: tuple[str, ...] = ("ply", "pcd", "npy", "bin", "las", "laz")  # las / laz: lasio.py

BytesLike = Union[bytes, bytearray, memoryview]
PathLike = Union[str, os.PathLike]

# Headers are parsed from a bounded prefix: a real PLY/PCD/NPY header is a few
# hundred bytes; 1 MiB leaves room for long comment blocks while bounding the work.
_MAX_HEADER_BYTES = 1 << 20
# LZF's longest back-reference encodes 264 bytes in 3, so no valid block expands by
# more than 88x; a larger declared size is corruption, not a reason to allocate it.
_LZF_MAX_RATIO = 88
_PCD_ENCODINGS = ("ascii", "binary", "binary_compressed")
_PCD_TYPES = {"F": "f", "U": "u", "I": "i"}
_PCD_SIZES = {"F": (4, 8), "U": (1, 2, 4, 8), "I": (1, 2, 4, 8)}
_PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT",
             "VIEWPOINT", "POINTS", "DATA")
_XYZ = ("x", "y", "z")


class PointCloudFormatError(ValueError):
    """The input is not a readable point cloud: unknown, empty, truncated or corrupt.

    The message says which format was assumed and what is wrong, in terms a user
    can act on. ``fmt`` is the format name when one was determined, else None.
    """

    def __init__(self, message: str, fmt: str | None = None) -> None:
        super().__init__(message)
        self.fmt = fmt


def _err(fmt: str, message: str) -> PointCloudFormatError:
    labels = {"ply": "PLY", "pcd": "PCD", "npy": "NPY", "bin": "KITTI .bin"}
    return PointCloudFormatError(f"{labels.get(fmt, fmt)}: {message}", fmt)


# ----------------------------------------------------------------------------------
# Format names and detection
# ----------------------------------------------------------------------------------


def _normalise_format(fmt: str) -> str:
    name = str(fmt).strip().lower().lstrip(".")
    if name not in SUPPORTED_FORMATS:
        raise PointCloudFormatError(
            f"unknown point-cloud format {fmt!r}; supported: {', '.join(SUPPORTED_FORMATS)}"
        )
    return name


def _sniff(data: BytesLike) -> str | None:
    """Format from the content's signature, or None. KITTI .bin has none."""
    head = bytes(memoryview(data)[:64])
    if head.startswith((b"ply\n", b"ply\r\n")):
        return "ply"
    if head.startswith(b"\x93NUMPY"):
        return "npy"
    if head.lstrip().startswith((b"# .PCD", b"VERSION", b"FIELDS")):
        return "pcd"
    if head.startswith(b"LASF"):  # LAS and LAZ share the signature; lasio reads both
        return "las"
    return None


def detect_format(name: str | None, data: BytesLike) -> str:
    """Decide the format of ``data`` from ``name``'s extension, else from its signature.

    A known extension (case-insensitive: .ply, .pcd, .npy, .bin) decides. With no
    name or an unknown extension the content's magic decides ("ply\\n", a PCD
    header line, "\\x93NUMPY"). KITTI .bin has no magic, so arbitrary bytes are never
    taken for it: they need a .bin name or ``fmt="bin"``.
    """
    ext = ""
    if name:
        ext = Path(str(name)).suffix.lower()
        if ext.lstrip(".") in SUPPORTED_FORMATS:
            return ext.lstrip(".")
    sniffed = _sniff(data)
    if sniffed is not None:
        return sniffed
    if len(memoryview(data)) == 0:
        raise PointCloudFormatError("empty input (0 bytes): no point cloud to read")
    what = f"extension {ext!r} is not one of" if ext else "no file extension among"
    raise PointCloudFormatError(
        f"cannot tell the point-cloud format: {what} "
        f"{', '.join('.' + f for f in SUPPORTED_FORMATS)}, and the data starts with "
        f"no PLY, PCD or NPY signature (first bytes {bytes(memoryview(data)[:8])!r}). "
        "KITTI .bin files have no signature: name them *.bin or pass fmt='bin'."
    )


def _hint(view: memoryview, fmt: str) -> str:
    """A suffix for 'wrong magic' errors when the content is clearly another format."""
    other = _sniff(view)
    return f" (the content looks like {other.upper()})" if other and other != fmt else ""


# ----------------------------------------------------------------------------------
# Public reader
# ----------------------------------------------------------------------------------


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
            name = _normalise_format(fmt)
        else:
            name = detect_format(label, view)
        if len(view) == 0:
            raise _err(name, "empty input (0 bytes): no point cloud to read")
        try:
            points = _READERS[name](view)
        except PointCloudFormatError:
            raise
        except (ValueError, OverflowError, struct.error, plyfile.PlyParseError) as exc:
            # Library errors on malformed content become format errors, so a caller
            # (the service) can answer 4xx for every bad upload.
            raise _err(name, f"corrupt data: {exc}") from exc
    except PointCloudFormatError as exc:
        if label is None:
            raise
        raise PointCloudFormatError(f"{label}: {exc}", exc.fmt) from exc
    return points


# ----------------------------------------------------------------------------------
# PLY
# ----------------------------------------------------------------------------------


def _ply_min_row_bytes(element: plyfile.PlyElement, text: bool, byte_order: str) -> int:
    """A lower bound on one row's size, used to reject impossible counts up front."""
    total = 0
    for prop in element.properties:
        if text:
            total += 2  # at least one character and one separator per token
        elif isinstance(prop, plyfile.PlyListProperty):
            total += np.dtype(prop.list_dtype(byte_order)[0]).itemsize
        else:
            total += np.dtype(prop.dtype(byte_order)).itemsize
    return total


def _xyz_from_fields(rec: np.ndarray) -> np.ndarray:
    """Copy fields x, y, z of a structured array into a new float32 (n, 3) array."""
    out = np.empty((rec.shape[0], 3), dtype=np.float32)
    for i, axis in enumerate(_XYZ):
        out[:, i] = rec[axis]  # casts any numeric dtype and byte order
    return out


def _read_ply(view: memoryview) -> np.ndarray:
    prefix = bytes(view[:_MAX_HEADER_BYTES])
    if not prefix.startswith((b"ply\n", b"ply\r\n", b"ply\r")):
        raise _err("ply", "not a PLY file: it does not start with 'ply' and a newline"
                   + _hint(view, "ply"))
    stream = io.BytesIO(prefix)
    try:
        # plyfile's own header parser (private, stable across plyfile 1.x; pinned).
        header = plyfile.PlyData._parse_header(stream)
    except UnicodeDecodeError:
        raise _err("ply", "the header contains non-ASCII bytes") from None
    except plyfile.PlyHeaderParseError as exc:
        if "early end-of-file" in str(exc):
            where = (f"within the first {_MAX_HEADER_BYTES} bytes"
                     if len(view) > _MAX_HEADER_BYTES else "before the data ends")
            raise _err("ply", f"truncated header: no 'end_header' line {where}") from None
        raise _err("ply", f"bad header: {exc}") from None
    body = stream.tell()
    remaining = len(view) - body

    elements = list(header.elements)
    names = [e.name for e in elements]
    if "vertex" not in names:
        raise _err("ply", f"no 'vertex' element (elements: {', '.join(names) or 'none'})")
    for e in elements:
        if e.count < 0:
            raise _err("ply", f"element '{e.name}' has a negative count ({e.count})")
    index = names.index("vertex")
    vertex = elements[index]
    props = {p.name: p for p in vertex.properties}
    missing = [a for a in _XYZ if a not in props]
    if missing:
        raise _err("ply", f"vertex element has no {'/'.join(missing)} propert"
                   f"{'y' if len(missing) == 1 else 'ies'} "
                   f"(properties: {', '.join(props) or 'none'})")
    if any(isinstance(props[a], plyfile.PlyListProperty) for a in _XYZ):
        raise _err("ply", "vertex x/y/z are list properties; expected scalars")

    text, order = header.text, header.byte_order
    # Which elements must be read to reach the vertices; the fast paths stop there.
    before = elements[: index + 1]
    has_lists = any(isinstance(p, plyfile.PlyListProperty) for e in before for p in e.properties)
    fast = not has_lists and (not text or index == 0)
    needed = elements[: index + 1] if fast else elements
    min_bytes = sum(e.count * _ply_min_row_bytes(e, text, order) for e in needed)
    # +1: an ascii body may lack the newline after its last token.
    if min_bytes > remaining + (1 if text else 0):
        raise _err("ply", f"truncated body: the header declares {vertex.count} vertices"
                   f"{' (and other elements)' if len(needed) > 1 else ''}, which need at "
                   f"least {min_bytes} bytes, but only {remaining} bytes follow the header")

    if vertex.count == 0:
        return np.empty((0, 3), dtype=np.float32)

    if fast and not text:
        offset = body + sum(e.count * e.dtype(order).itemsize for e in elements[:index])
        rec = np.frombuffer(view, dtype=vertex.dtype(order), count=vertex.count, offset=offset)
        return _xyz_from_fields(rec)

    if fast and text:
        table = _loadtxt(view[body:], vertex.count, "ply")
        if table.shape != (vertex.count, len(vertex.properties)):
            raise _err("ply", _ascii_shape_message(table, vertex.count,
                                                   len(vertex.properties), "vertex"))
        cols = [[p.name for p in vertex.properties].index(a) for a in _XYZ]
        return np.ascontiguousarray(table[:, cols], dtype=np.float32)

    # Rare layouts (list properties in or before the vertex element, ascii elements
    # before it): plyfile reads everything. Sizes were checked above.
    data = plyfile.PlyData.read(io.BytesIO(view), mmap=False)
    return _xyz_from_fields(data["vertex"].data)


def _loadtxt(text_view: memoryview, rows: int, fmt: str) -> np.ndarray:
    """Parse up to ``rows`` whitespace-separated numeric rows as float64 (rows, cols)."""
    try:
        text = bytes(text_view).decode("ascii")
    except UnicodeDecodeError as exc:
        raise _err(fmt, f"ascii body contains a non-ASCII byte at offset {exc.start}") from None

    def parse(s: str) -> np.ndarray:
        if not s.strip():
            # loadtxt would warn "input contained no data"; warnings.catch_warnings is
            # not thread-safe, so avoid the warning instead of silencing it.
            return np.empty((0, 0), dtype=np.float64)
        # No usecols: parsing every column is what makes loadtxt reject rows whose
        # column count differs.
        return np.loadtxt(io.StringIO(s), dtype=np.float64, comments=None,
                          ndmin=2, max_rows=rows)

    try:
        return parse(text)
    except ValueError as exc:
        # A body cut mid-line fails on its partial last line; without that line it
        # parses to fewer rows than declared, which the caller reports as truncation.
        cut = text.rfind("\n")
        if not text.endswith("\n") and cut >= 0:
            try:
                table = parse(text[: cut + 1])
            except ValueError:
                pass
            else:
                if table.shape[0] < rows:
                    return table
        raise _err(fmt, f"malformed ascii body: {exc}") from None


def _ascii_shape_message(table: np.ndarray, rows: int, cols: int, what: str) -> str:
    if table.shape[0] < rows:
        return (f"truncated ascii body: the header declares {rows} {what} rows "
                f"but only {table.shape[0]} are present")
    return f"ascii rows have {table.shape[1]} values; the header declares {cols}"


# ----------------------------------------------------------------------------------
# PCD
# ----------------------------------------------------------------------------------


class _PcdHeader:
    """The parts of a PCD header needed to locate x, y, z."""

    def __init__(self, fields: list[str], sizes: list[int], types: list[str],
                 counts: list[int], points: int, encoding: str, body: int) -> None:
        self.fields, self.sizes, self.types, self.counts = fields, sizes, types, counts
        self.points, self.encoding, self.body = points, encoding, body

    def dtype_of(self, i: int) -> np.dtype:
        return np.dtype(f"<{_PCD_TYPES[self.types[i]]}{self.sizes[i]}")


def _pcd_ints(key: str, values: list[str]) -> list[int]:
    try:
        return [int(v) for v in values]
    except ValueError:
        raise _err("pcd", f"bad header: {key} must be integers, got {' '.join(values)!r}") from None


def _parse_pcd_header(view: memoryview) -> _PcdHeader:
    prefix = bytes(view[:_MAX_HEADER_BYTES])
    entries: dict[str, list[str]] = {}
    pos = 0
    while True:
        nl = prefix.find(b"\n", pos)
        if nl < 0:
            where = (f"within the first {_MAX_HEADER_BYTES} bytes"
                     if len(view) > _MAX_HEADER_BYTES else "before the data ends")
            raise _err("pcd", f"truncated or bad header: no 'DATA' line {where}")
        raw, pos = prefix[pos:nl], nl + 1
        if raw.lstrip().startswith(b"#"):
            continue  # comments may hold any bytes (e.g. UTF-8 names)
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise _err("pcd", f"bad header: non-ASCII bytes in line {raw[:40]!r}"
                       + _hint(view, "pcd")) from None
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        key = key.upper()
        if key == "COLUMNS":  # the pre-0.7 name of FIELDS, still accepted by PCL
            key = "FIELDS"
        if key not in _PCD_KEYS:
            raise _err("pcd", f"bad header: unknown line {line[:60]!r}; expected one of "
                       f"{', '.join(_PCD_KEYS)}" + _hint(view, "pcd"))
        if key in entries:
            raise _err("pcd", f"bad header: {key} appears twice")
        entries[key] = values
        if key == "DATA":
            break

    if "FIELDS" not in entries:
        raise _err("pcd", "bad header: the FIELDS line is missing")
    if "WIDTH" not in entries and "POINTS" not in entries:
        raise _err("pcd", "bad header: neither WIDTH nor POINTS gives the number of points")
    fields = entries["FIELDS"]
    # Defaults as in PCL's reader for older files: SIZE 4, TYPE F, COUNT 1.
    sizes = _pcd_ints("SIZE", entries["SIZE"]) if "SIZE" in entries else [4] * len(fields)
    types = [t.upper() for t in entries.get("TYPE", ["F"] * len(fields))]
    counts = _pcd_ints("COUNT", entries["COUNT"]) if "COUNT" in entries else [1] * len(fields)
    if not fields or not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise _err("pcd", f"bad header: FIELDS, SIZE, TYPE and COUNT must list the same "
                   f"number of entries (got {len(fields)}, {len(sizes)}, {len(types)}, "
                   f"{len(counts)})")
    for f, s, t, c in zip(fields, sizes, types, counts):
        if t not in _PCD_SIZES or s not in _PCD_SIZES[t]:
            raise _err("pcd", f"bad header: field {f!r} has unsupported TYPE {t} SIZE {s}")
        if c < 1:
            raise _err("pcd", f"bad header: field {f!r} has COUNT {c}; must be >= 1")
    for axis in _XYZ:
        if fields.count(axis) != 1:
            raise _err("pcd", f"field {axis!r} {'is missing' if axis not in fields else 'appears twice'}"
                       f" (fields: {' '.join(fields)})")
        if counts[fields.index(axis)] != 1:
            raise _err("pcd", f"field {axis!r} has COUNT {counts[fields.index(axis)]}; expected 1")

    declared = _pcd_ints("POINTS", entries["POINTS"][:1]) if "POINTS" in entries else None
    if declared is not None and (len(declared) != 1 or declared[0] < 0):
        raise _err("pcd", "bad header: POINTS must be a non-negative integer")
    if "WIDTH" in entries:
        width = _pcd_ints("WIDTH", entries["WIDTH"][:1])
        height = _pcd_ints("HEIGHT", entries.get("HEIGHT", ["1"])[:1])
        if len(width) != 1 or len(height) != 1 or width[0] < 0 or height[0] < 0:
            raise _err("pcd", "bad header: WIDTH and HEIGHT must be non-negative integers")
        points = width[0] * height[0]
        if declared is not None and declared[0] != points:
            raise _err("pcd", f"bad header: POINTS {declared[0]} does not equal "
                       f"WIDTH x HEIGHT = {points}")
    else:
        points = declared[0]  # old files: POINTS alone, an unorganised cloud
    encoding = (entries["DATA"] or [""])[0].lower()
    if encoding not in _PCD_ENCODINGS:
        raise _err("pcd", f"bad header: DATA {encoding!r} is not one of {', '.join(_PCD_ENCODINGS)}")
    return _PcdHeader(fields, sizes, types, counts, points, encoding, pos)


def _read_pcd(view: memoryview) -> np.ndarray:
    h = _parse_pcd_header(view)
    n = h.points
    remaining = len(view) - h.body
    widths = [s * c for s, c in zip(h.sizes, h.counts)]  # bytes per point per field
    point_size = sum(widths)
    ix = [h.fields.index(a) for a in _XYZ]

    if h.encoding == "ascii":
        # PCL's reader expects tokens for "_" padding fields, its writer emits none:
        # accept rows with or without them.
        counts = {sum(h.counts): h.counts,
                  sum(0 if f == "_" else c for f, c in zip(h.fields, h.counts)):
                      [0 if f == "_" else c for f, c in zip(h.fields, h.counts)]}
        cols = sum(h.counts)
        least = min(counts) * n * 2
        if least > remaining + 1:
            raise _err("pcd", f"truncated ascii body: {n} points of {min(counts)} values need "
                       f"at least {least} bytes, but only {remaining} follow the header")
        if n == 0:
            return np.empty((0, 3), dtype=np.float32)
        table = _loadtxt(view[h.body:], n, "pcd")
        if table.shape[0] != n or table.shape[1] not in counts:
            raise _err("pcd", _ascii_shape_message(table, n, cols, "point"))
        starts = np.cumsum([0] + counts[table.shape[1]])
        return np.ascontiguousarray(table[:, [starts[i] for i in ix]], dtype=np.float32)

    if h.encoding == "binary":
        if n * point_size > remaining:
            raise _err("pcd", f"truncated binary body: the header declares {n} points of "
                       f"{point_size} bytes ({n * point_size} bytes), but only {remaining} "
                       "bytes follow the header")
        if n == 0:
            return np.empty((0, 3), dtype=np.float32)
        offsets = np.cumsum([0] + widths)
        rec_dtype = np.dtype({"names": list(_XYZ),
                              "formats": [h.dtype_of(i) for i in ix],
                              "offsets": [int(offsets[i]) for i in ix],
                              "itemsize": point_size})
        rec = np.frombuffer(view, dtype=rec_dtype, count=n, offset=h.body)
        return _xyz_from_fields(rec)

    # binary_compressed: uint32 compressed size, uint32 raw size, then one LZF block
    # holding each field's values for all points, field after field (PCL layout).
    if n == 0:
        return np.empty((0, 3), dtype=np.float32)
    if remaining < 8:
        raise _err("pcd", "truncated binary_compressed body: the 8-byte size prefix is missing")
    csize, usize = struct.unpack_from("<II", view, h.body)
    if csize > remaining - 8:
        raise _err("pcd", f"truncated binary_compressed body: the block is {csize} bytes "
                   f"but only {remaining - 8} follow")
    # PCL's writer skips "_" padding fields in this encoding; accept either layout.
    unpadded = [0 if f == "_" else w for f, w in zip(h.fields, widths)]
    if usize == n * point_size:
        layout = widths
    elif usize == n * sum(unpadded):
        layout = unpadded
    else:
        raise _err("pcd", f"corrupt binary_compressed body: the header declares {n} points "
                   f"of {point_size} bytes ({n * point_size} bytes) but the block says it "
                   f"holds {usize} bytes")
    if usize > _LZF_MAX_RATIO * csize + 64:
        raise _err("pcd", f"corrupt binary_compressed body: {csize} compressed bytes cannot "
                   f"hold {usize} bytes (LZF expands at most {_LZF_MAX_RATIO}x)")
    import lzf  # python-neo-lzf, installed with pypcd4

    try:
        raw = lzf.decompress(bytes(view[h.body + 8: h.body + 8 + csize]), usize)
    except Exception as exc:  # lzf raises its own error types on corrupt input
        raise _err("pcd", f"corrupt binary_compressed body: LZF decompression failed ({exc})") from None
    if raw is None or len(raw) != usize:
        got = "more" if raw is None else len(raw)
        raise _err("pcd", f"corrupt binary_compressed body: LZF block decompressed to {got} "
                   f"bytes, expected {usize}")
    blocks = np.cumsum([0] + [n * w for w in layout])
    out = np.empty((n, 3), dtype=np.float32)
    for j, i in enumerate(ix):
        out[:, j] = np.frombuffer(raw, dtype=h.dtype_of(i), count=n, offset=int(blocks[i]))
    return out


# ----------------------------------------------------------------------------------
# NPY
# ----------------------------------------------------------------------------------


def _read_npy(view: memoryview) -> np.ndarray:
    prefix = bytes(view[:_MAX_HEADER_BYTES])
    if not prefix.startswith(b"\x93NUMPY"):
        pickled = prefix[:1] == b"\x80"
        raise _err("npy", "not an NPY file (no \\x93NUMPY signature)"
                   + ("; it looks like a Python pickle, which is never loaded" if pickled else "")
                   + _hint(view, "npy"))
    stream = io.BytesIO(prefix)
    fmt_lib = np.lib.format
    try:
        version = fmt_lib.read_magic(stream)
        if version == (1, 0):
            shape, fortran, dtype = fmt_lib.read_array_header_1_0(stream)
        elif version in ((2, 0), (3, 0)):
            # 3.0 differs from 2.0 only in allowing UTF-8 field names, which an
            # (n, 3) array has none of; latin-1 decoding reads its header the same.
            shape, fortran, dtype = fmt_lib.read_array_header_2_0(stream)
        else:
            raise _err("npy", f"unsupported NPY version {version[0]}.{version[1]}")
    except PointCloudFormatError:
        raise
    except (ValueError, SyntaxError, EOFError) as exc:
        raise _err("npy", f"bad header: {exc}") from None
    body = stream.tell()

    if dtype.hasobject:
        raise _err("npy", "the array holds Python objects, which would need unpickling; "
                   "refused (as np.load(allow_pickle=False) does). Save a numeric (n, 3) array.")
    if dtype.names is not None:
        if len(shape) != 1 or any(a not in dtype.names for a in _XYZ):
            raise _err("npy", f"structured array {dtype} of shape {shape}: expected a 1-D "
                       "array with fields x, y, z, or a numeric (n, 3) array")
        kinds = {dtype.fields[a][0].kind for a in _XYZ}
    else:
        if len(shape) != 2 or shape[1] < 3:
            raise _err("npy", f"array of shape {shape}: expected (n, 3), or (n, k) with "
                       "k >= 3 whose first three columns are x, y, z")
        kinds = {dtype.kind}
    if not kinds <= {"f", "i", "u"}:
        raise _err("npy", f"dtype {dtype} is not an integer or floating-point type")

    count = int(np.prod(shape, dtype=np.int64)) if shape else 1
    need = count * dtype.itemsize
    if need > len(view) - body:
        raise _err("npy", f"truncated: shape {shape} of {dtype} needs {need} bytes, but only "
                   f"{len(view) - body} follow the header")
    flat = np.frombuffer(view, dtype=dtype, count=count, offset=body)
    if dtype.names is not None:
        return _xyz_from_fields(flat)
    arr = flat.reshape(shape[::-1]).T if fortran else flat.reshape(shape)
    return np.array(arr[:, :3], dtype=np.float32, order="C")  # always a fresh copy


# ----------------------------------------------------------------------------------
# KITTI .bin
# ----------------------------------------------------------------------------------


def _read_bin(view: memoryview) -> np.ndarray:
    if len(view) % 16:
        raise _err("bin", f"length {len(view)} bytes is not a multiple of 16 (one record is "
                   "float32 x, y, z, intensity); the file is truncated or not a KITTI scan")
    rec = np.frombuffer(view, dtype="<f4").reshape(-1, 4)
    return np.array(rec[:, :3], dtype=np.float32, order="C")


def _read_las(view: memoryview) -> np.ndarray:
    from .lasio import read_las  # laspy is imported only when a LAS / LAZ file comes

    return read_las(view)


_READERS: dict[str, Callable[[memoryview], np.ndarray]] = {
    "ply": _read_ply,
    "pcd": _read_pcd,
    "npy": _read_npy,
    "bin": _read_bin,
    "las": _read_las,
    "laz": _read_las,
}


# ----------------------------------------------------------------------------------
# Writers (for tests and tools). All store float32 x, y, z.
# ----------------------------------------------------------------------------------


def _as_points(points: np.ndarray) -> np.ndarray:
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
    pts = _as_points(points)
    vertex = np.empty(len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    vertex["x"], vertex["y"], vertex["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    ply = plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex")],
                          text=not binary, byte_order="<")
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
    pts = _as_points(points)
    encoding = encoding.lower()
    if encoding not in _PCD_ENCODINGS:
        raise ValueError(f"encoding must be one of {_PCD_ENCODINGS}, got {encoding!r}")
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
    pts = _as_points(points)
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
    pts = _as_points(points)
    with open(path, "wb") as fh:
        np.save(fh, pts, allow_pickle=False)
