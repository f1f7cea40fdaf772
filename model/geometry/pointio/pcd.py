"""PCD (ascii, binary, binary_compressed): a hand-written header parser and body decoder,
LZF through python-neo-lzf (see the package docstring for why not pypcd4)."""

from __future__ import annotations

import struct

import numpy as np

from .ascii_rows import ascii_decode_bytes, ascii_shape_message, is_blank, loadtxt, skip_lines
from .detect import MAX_HEADER_BYTES, wrong_format_hint
from .errors import format_error
from .fields import XYZ, xyz_from_fields
from .limits import NO_LIMITS, CloudHeader, ReadLimits

__all__ = ["read_pcd", "probe_pcd", "PCD_ENCODINGS"]

# LZF's longest back-reference encodes 264 bytes in 3, so no valid block expands by
# more than 88x; a larger declared size is corruption, not a reason to allocate it.
_LZF_MAX_RATIO = 88
PCD_ENCODINGS = ("ascii", "binary", "binary_compressed")
_PCD_TYPES = {"F": "f", "U": "u", "I": "i"}
_PCD_SIZES = {"F": (4, 8), "U": (1, 2, 4, 8), "I": (1, 2, 4, 8)}
_PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")


class _PcdHeader:
    """The parts of a PCD header needed to locate x, y, z."""

    def __init__(
        self,
        fields: list[str],
        sizes: list[int],
        types: list[str],
        counts: list[int],
        points: int,
        encoding: str,
        body: int,
    ) -> None:
        self.fields, self.sizes, self.types, self.counts = fields, sizes, types, counts
        self.points, self.encoding, self.body = points, encoding, body

    def dtype_of(self, i: int) -> np.dtype:
        return np.dtype(f"<{_PCD_TYPES[self.types[i]]}{self.sizes[i]}")


def _pcd_ints(key: str, values: list[str]) -> list[int]:
    try:
        return [int(v) for v in values]
    except ValueError:
        raise format_error("pcd", f"bad header: {key} must be integers, got {' '.join(values)!r}") from None


def _parse_pcd_header(view: memoryview) -> _PcdHeader:
    prefix = bytes(view[:MAX_HEADER_BYTES])
    entries: dict[str, list[str]] = {}
    pos = 0
    while True:
        nl = prefix.find(b"\n", pos)
        if nl < 0:
            where = (
                f"within the first {MAX_HEADER_BYTES} bytes" if len(view) > MAX_HEADER_BYTES else "before the data ends"
            )
            raise format_error("pcd", f"truncated or bad header: no 'DATA' line {where}")
        raw, pos = prefix[pos:nl], nl + 1
        if raw.lstrip().startswith(b"#"):
            continue  # comments may hold any bytes (e.g. UTF-8 names)
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise format_error(
                "pcd", f"bad header: non-ASCII bytes in line {raw[:40]!r}" + wrong_format_hint(view, "pcd")
            ) from None
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        key = key.upper()
        if key == "COLUMNS":  # the pre-0.7 name of FIELDS, still accepted by PCL
            key = "FIELDS"
        if key not in _PCD_KEYS:
            raise format_error(
                "pcd",
                f"bad header: unknown line {line[:60]!r}; expected one of "
                f"{', '.join(_PCD_KEYS)}" + wrong_format_hint(view, "pcd"),
            )
        if key in entries:
            raise format_error("pcd", f"bad header: {key} appears twice")
        entries[key] = values
        if key == "DATA":
            break

    if "FIELDS" not in entries:
        raise format_error("pcd", "bad header: the FIELDS line is missing")
    if "WIDTH" not in entries and "POINTS" not in entries:
        raise format_error("pcd", "bad header: neither WIDTH nor POINTS gives the number of points")
    fields = entries["FIELDS"]
    # Defaults as in PCL's reader for older files: SIZE 4, TYPE F, COUNT 1.
    sizes = _pcd_ints("SIZE", entries["SIZE"]) if "SIZE" in entries else [4] * len(fields)
    types = [t.upper() for t in entries.get("TYPE", ["F"] * len(fields))]
    counts = _pcd_ints("COUNT", entries["COUNT"]) if "COUNT" in entries else [1] * len(fields)
    if not fields or not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise format_error(
            "pcd",
            f"bad header: FIELDS, SIZE, TYPE and COUNT must list the same "
            f"number of entries (got {len(fields)}, {len(sizes)}, {len(types)}, "
            f"{len(counts)})",
        )
    for f, s, t, c in zip(fields, sizes, types, counts):
        if t not in _PCD_SIZES or s not in _PCD_SIZES[t]:
            raise format_error("pcd", f"bad header: field {f!r} has unsupported TYPE {t} SIZE {s}")
        if c < 1:
            raise format_error("pcd", f"bad header: field {f!r} has COUNT {c}; must be >= 1")
    for axis in XYZ:
        if fields.count(axis) != 1:
            raise format_error(
                "pcd",
                f"field {axis!r} {'is missing' if axis not in fields else 'appears twice'}"
                f" (fields: {' '.join(fields)})",
            )
        if counts[fields.index(axis)] != 1:
            raise format_error("pcd", f"field {axis!r} has COUNT {counts[fields.index(axis)]}; expected 1")

    declared = _pcd_ints("POINTS", entries["POINTS"][:1]) if "POINTS" in entries else None
    if declared is not None and (len(declared) != 1 or declared[0] < 0):
        raise format_error("pcd", "bad header: POINTS must be a non-negative integer")
    if "WIDTH" in entries:
        width = _pcd_ints("WIDTH", entries["WIDTH"][:1])
        height = _pcd_ints("HEIGHT", entries.get("HEIGHT", ["1"])[:1])
        if len(width) != 1 or len(height) != 1 or width[0] < 0 or height[0] < 0:
            raise format_error("pcd", "bad header: WIDTH and HEIGHT must be non-negative integers")
        points = width[0] * height[0]
        if declared is not None and declared[0] != points:
            raise format_error("pcd", f"bad header: POINTS {declared[0]} does not equal WIDTH x HEIGHT = {points}")
    else:
        points = declared[0]  # old files: POINTS alone, an unorganised cloud
    encoding = (entries["DATA"] or [""])[0].lower()
    if encoding not in PCD_ENCODINGS:
        raise format_error("pcd", f"bad header: DATA {encoding!r} is not one of {', '.join(PCD_ENCODINGS)}")
    return _PcdHeader(fields, sizes, types, counts, points, encoding, pos)


def _ascii_counts(h: _PcdHeader) -> dict[int, list[int]]:
    # PCL's reader expects tokens for "_" padding fields, its writer emits none:
    # accept rows with or without them ({values per row: values per field}).
    return {
        sum(h.counts): h.counts,
        sum(0 if f == "_" else c for f, c in zip(h.fields, h.counts)): [
            0 if f == "_" else c for f, c in zip(h.fields, h.counts)
        ],
    }


def _plan(view: memoryview, limits: ReadLimits) -> tuple[_PcdHeader, int]:
    """The header, checked against the body and the limits; and the decode size."""
    h = _parse_pcd_header(view)
    limits.check_points("pcd", h.points)  # before the body is looked at
    n = h.points
    remaining = len(view) - h.body
    point_size = sum(s * c for s, c in zip(h.sizes, h.counts))
    if h.encoding == "ascii":
        counts = _ascii_counts(h)
        least = min(counts) * n * 2
        if least > remaining + 1:
            raise format_error(
                "pcd",
                f"truncated ascii body: {n} points of {min(counts)} values need "
                f"at least {least} bytes, but only {remaining} follow the header",
            )
        end = skip_lines(view, h.body, n)
        if end >= 0 and not is_blank(view, end):
            raise format_error(
                "pcd",
                f"the ascii body holds more rows than the header declares ({n} points); fix WIDTH, HEIGHT and POINTS",
            )
        decode = ascii_decode_bytes((end if end >= 0 else len(view)) - h.body, n, max(counts))
    elif h.encoding == "binary":
        if n * point_size > remaining:
            raise format_error(
                "pcd",
                f"truncated binary body: the header declares {n} points of "
                f"{point_size} bytes ({n * point_size} bytes), but only {remaining} "
                "bytes follow the header",
            )
        if n * point_size < remaining:
            extra = remaining - n * point_size
            what = f"{extra // point_size} points" if extra % point_size == 0 else f"{extra} bytes"
            raise format_error(
                "pcd",
                f"the binary body holds {what} more than the header declares ({n} points); "
                "fix WIDTH, HEIGHT and POINTS",
            )
        decode = 0
    else:
        decode = 0 if n == 0 else _compressed_size(view, h, remaining, point_size)
    return h, decode


def _compressed_size(view: memoryview, h: _PcdHeader, remaining: int, point_size: int) -> int:
    """Bytes a binary_compressed body decodes through: its compressed and raw blocks."""
    n = h.points
    if remaining < 8:
        raise format_error("pcd", "truncated binary_compressed body: the 8-byte size prefix is missing")
    csize, usize = struct.unpack_from("<II", view, h.body)
    if csize > remaining - 8:
        raise format_error(
            "pcd", f"truncated binary_compressed body: the block is {csize} bytes but only {remaining - 8} follow"
        )
    unpadded = sum(0 if f == "_" else s * c for f, s, c in zip(h.fields, h.sizes, h.counts))
    if usize not in (n * point_size, n * unpadded):
        raise format_error(
            "pcd",
            f"corrupt binary_compressed body: the header declares {n} points "
            f"of {point_size} bytes ({n * point_size} bytes) but the block says it "
            f"holds {usize} bytes",
        )
    if usize > _LZF_MAX_RATIO * csize + 64:
        raise format_error(
            "pcd",
            f"corrupt binary_compressed body: {csize} compressed bytes cannot "
            f"hold {usize} bytes (LZF expands at most {_LZF_MAX_RATIO}x)",
        )
    return csize + usize


def probe_pcd(view: memoryview) -> CloudHeader:
    """The point count and decode size the header declares (checked against the body)."""
    h, decode = _plan(view, NO_LIMITS)
    return CloudHeader("pcd", h.points, decode)


def read_pcd(view: memoryview, limits: ReadLimits = NO_LIMITS) -> np.ndarray:
    h, decode = _plan(view, limits)
    limits.check(CloudHeader("pcd", h.points, decode), f"the {h.encoding} body")
    n = h.points
    widths = [s * c for s, c in zip(h.sizes, h.counts)]  # bytes per point per field
    point_size = sum(widths)
    ix = [h.fields.index(a) for a in XYZ]
    if n == 0:
        return np.empty((0, 3), dtype=np.float32)

    if h.encoding == "ascii":
        counts = _ascii_counts(h)
        table = loadtxt(view[h.body :], n, "pcd")
        if table.shape[0] != n or table.shape[1] not in counts:
            raise format_error("pcd", ascii_shape_message(table, n, sum(h.counts), "point"))
        starts = np.cumsum([0] + counts[table.shape[1]])
        return np.ascontiguousarray(table[:, [starts[i] for i in ix]], dtype=np.float32)

    if h.encoding == "binary":
        offsets = np.cumsum([0] + widths)
        rec_dtype = np.dtype(
            {
                "names": list(XYZ),
                "formats": [h.dtype_of(i) for i in ix],
                "offsets": [int(offsets[i]) for i in ix],
                "itemsize": point_size,
            }
        )
        rec = np.frombuffer(view, dtype=rec_dtype, count=n, offset=h.body)
        return xyz_from_fields(rec)

    # binary_compressed: uint32 compressed size, uint32 raw size, then one LZF block
    # holding each field's values for all points, field after field (PCL layout).
    # PCL's writer skips "_" padding fields in this encoding; accept either layout.
    csize, usize = struct.unpack_from("<II", view, h.body)
    layout = widths if usize == n * point_size else [0 if f == "_" else w for f, w in zip(h.fields, widths)]
    import lzf  # python-neo-lzf, installed with pypcd4

    try:
        # the output buffer is exactly the declared (and checked) size: lzf stops there
        raw = lzf.decompress(bytes(view[h.body + 8 : h.body + 8 + csize]), usize)
    except Exception as exc:  # lzf raises its own error types on corrupt input
        raise format_error("pcd", f"corrupt binary_compressed body: LZF decompression failed ({exc})") from None
    if raw is None or len(raw) != usize:
        got = "more" if raw is None else len(raw)
        raise format_error(
            "pcd", f"corrupt binary_compressed body: LZF block decompressed to {got} bytes, expected {usize}"
        )
    blocks = np.cumsum([0] + [n * w for w in layout])
    out = np.empty((n, 3), dtype=np.float32)
    for j, i in enumerate(ix):
        out[:, j] = np.frombuffer(raw, dtype=h.dtype_of(i), count=n, offset=int(blocks[i]))
    return out
