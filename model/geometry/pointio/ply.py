"""PLY (ascii, binary_little_endian, binary_big_endian): plyfile parses and validates the
header, numpy reads the vertex rows.

plyfile's own body reader goes one property of one row at a time in Python when the
input is a stream or when list properties come before the vertices (seconds per
million rows), so it is not used for bodies:

1. ``_layout`` finds where the vertex rows start and end. In a binary body every
   element is a run of fixed-size rows; an element with list properties is one only
   when each of its lists has the same length in every row (triangles: always 3),
   which is checked on a strided view of the count fields. Lists of varying length
   before the vertices (or in them) are refused with a clear error. In an ascii body
   every row is a line, so other elements' rows are skipped by counting newlines;
2. the header's counts are checked against the bytes present (truncation) and, where
   every element's size is known, against the bytes present the other way too: a body
   holding more rows than the header declares is an error, never a silently cut cloud;
3. the vertex rows are viewed (binary, no copy) or parsed by numpy's C parser (ascii).
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np
import plyfile

from .ascii_rows import ascii_decode_bytes, ascii_shape_message, is_blank, loadtxt, skip_lines
from .detect import MAX_HEADER_BYTES, wrong_format_hint
from .errors import format_error
from .fields import XYZ, xyz_from_fields
from .limits import NO_LIMITS, CloudHeader, ReadLimits

__all__ = ["read_ply", "probe_ply"]


@dataclass
class _Layout:
    """Where the vertex rows are: ``start`` and ``end`` offsets in the file, their
    record ``dtype`` (binary) or column count (ascii), and whether the rest of the body
    was checked to hold exactly what the header declares."""

    text: bool
    count: int
    start: int
    end: int
    dtype: np.dtype | None
    columns: list[str]
    token_of: tuple[int, int, int] | None = None  # ascii rows with lists: the tokens of x, y, z


def _header(view: memoryview) -> tuple[plyfile.PlyHeaderLines, int]:
    prefix = bytes(view[:MAX_HEADER_BYTES])
    if not prefix.startswith((b"ply\n", b"ply\r\n", b"ply\r")):
        raise format_error(
            "ply", "not a PLY file: it does not start with 'ply' and a newline" + wrong_format_hint(view, "ply")
        )
    stream = io.BytesIO(prefix)
    try:
        # plyfile's own header parser (private, stable across plyfile 1.x; pinned).
        header = plyfile.PlyData._parse_header(stream)
    except UnicodeDecodeError:
        raise format_error("ply", "the header contains non-ASCII bytes") from None
    except plyfile.PlyHeaderParseError as exc:
        if "early end-of-file" in str(exc):
            where = (
                f"within the first {MAX_HEADER_BYTES} bytes" if len(view) > MAX_HEADER_BYTES else "before the data ends"
            )
            raise format_error("ply", f"truncated header: no 'end_header' line {where}") from None
        raise format_error("ply", f"bad header: {exc}") from None
    return header, stream.tell()


def _row_dtype(view: memoryview, element: plyfile.PlyElement, offset: int, order: str) -> np.dtype:
    """The record dtype of ``element``'s rows, with each list as a fixed-length subarray
    (the lengths of its first row); raises when the rows are not all that long."""
    fields: list[tuple] = []
    pos = offset
    lists: list[tuple[str, int]] = []
    for prop in element.properties:
        if isinstance(prop, plyfile.PlyListProperty):
            len_t, item_t = (np.dtype(t) for t in prop.list_dtype(order))
            if pos + len_t.itemsize > len(view):
                raise format_error("ply", f"truncated body: element '{element.name}' ends early")
            n = int(np.frombuffer(view, len_t, count=1, offset=pos)[0])
            if n < 0:
                raise format_error("ply", f"element '{element.name}': list '{prop.name}' has a negative length")
            fields.append((f"{prop.name}__len", len_t))
            fields.append((prop.name, item_t, (n,)))
            lists.append((f"{prop.name}__len", n))
            pos += len_t.itemsize + n * item_t.itemsize
        else:
            t = np.dtype(prop.dtype(order))
            fields.append((prop.name, t))
            pos += t.itemsize
    dtype = np.dtype(fields)
    if lists and element.count:
        need = element.count * dtype.itemsize
        if offset + need > len(view):
            raise format_error(
                "ply",
                f"element '{element.name}' before the vertices has lists of varying length "
                "or a truncated body; only fixed-length lists can be skipped. Write the vertex "
                "element first",
            )
        rows = np.frombuffer(view, dtype, count=element.count, offset=offset)
        for name, n in lists:
            if not (rows[name] == n).all():
                raise format_error(
                    "ply",
                    f"element '{element.name}' has lists of varying length "
                    f"('{name[:-5]}': {n} in the first row, not in every row); the vertices are "
                    "read only past fixed-length rows. Write the vertex element first",
                )
    return dtype


def _layout(view: memoryview, limits: ReadLimits = NO_LIMITS) -> _Layout:
    header, body = _header(view)
    elements = list(header.elements)
    names = [e.name for e in elements]
    if "vertex" not in names:
        raise format_error("ply", f"no 'vertex' element (elements: {', '.join(names) or 'none'})")
    for e in elements:
        if e.count < 0:
            raise format_error("ply", f"element '{e.name}' has a negative count ({e.count})")
    index = names.index("vertex")
    vertex = elements[index]
    props = {p.name: p for p in vertex.properties}
    missing = [a for a in XYZ if a not in props]
    if missing:
        raise format_error(
            "ply",
            f"vertex element has no {'/'.join(missing)} propert"
            f"{'y' if len(missing) == 1 else 'ies'} "
            f"(properties: {', '.join(props) or 'none'})",
        )
    if any(isinstance(props[a], plyfile.PlyListProperty) for a in XYZ):
        raise format_error("ply", "vertex x/y/z are list properties; expected scalars")
    limits.check_points("ply", vertex.count)  # before the body is looked at
    remaining = len(view) - body
    if header.text:
        return _ascii_layout(view, elements, index, body, remaining)
    return _binary_layout(view, elements, index, body, remaining, header.byte_order)


def _truncated(vertex: plyfile.PlyElement, several: bool, need: int, remaining: int) -> Exception:
    return format_error(
        "ply",
        f"truncated body: the header declares {vertex.count} vertices"
        f"{' (and other elements)' if several else ''}, which need at least {need} bytes, "
        f"but only {remaining} bytes follow the header",
    )


def _binary_layout(view: memoryview, elements: list, index: int, body: int, remaining: int, order: str) -> _Layout:
    vertex = elements[index]
    # a quick lower bound first: a header claiming 10**12 rows never gets further
    least = sum(
        e.count
        * sum(
            np.dtype(p.list_dtype(order)[0] if isinstance(p, plyfile.PlyListProperty) else p.dtype(order)).itemsize
            for p in e.properties
        )
        for e in elements[: index + 1]
    )
    if least > remaining:
        raise _truncated(vertex, index > 0, least, remaining)
    pos = body
    for e in elements[:index]:
        pos += e.count * _row_dtype(view, e, pos, order).itemsize
    dtype = _row_dtype(view, vertex, pos, order)
    start, end = pos, pos + vertex.count * dtype.itemsize
    if end > len(view):
        raise _truncated(vertex, index > 0, end - body, remaining)
    # the rest must hold exactly the elements after the vertices (when their size is knowable)
    tail = end
    for e in elements[index + 1 :]:
        try:
            tail += e.count * _row_dtype(view, e, tail, order).itemsize
        except Exception:
            tail = -1  # varying-length lists after the vertices: their size is not knowable cheaply
            break
    if tail >= 0 and tail != len(view):
        extra = len(view) - tail
        what = (
            f"{extra // dtype.itemsize} vertices"
            if index == len(elements) - 1 and extra > 0 and extra % dtype.itemsize == 0
            else f"{abs(extra)} bytes"
        )
        raise format_error(
            "ply",
            f"the body holds {what} {'more' if extra > 0 else 'less'} than the header "
            f"declares ({vertex.count} vertices); fix the header's counts",
        )
    return _Layout(False, vertex.count, start, end, dtype, [p.name for p in vertex.properties])


def _ascii_layout(view: memoryview, elements: list, index: int, body: int, remaining: int) -> _Layout:
    vertex = elements[index]
    # at least one character and one separator per token
    least = sum(e.count * 2 * len(e.properties) for e in elements[: index + 1])
    if least > remaining + 1:  # +1: the last row may lack its newline
        raise _truncated(vertex, index > 0, least, remaining)
    before = sum(e.count for e in elements[:index])
    start = skip_lines(view, body, before)
    if start < 0:
        raise format_error(
            "ply", f"truncated ascii body: fewer than the {before} rows the elements before the vertices declare"
        )
    end = skip_lines(view, start, vertex.count)
    if end < 0:
        end = len(view)  # short: the parser reports how many rows there are
    else:
        after = sum(e.count for e in elements[index + 1 :])
        tail = skip_lines(view, end, after)
        if tail < 0:
            raise format_error(
                "ply",
                f"truncated body: the header declares {after} rows after the "
                f"{vertex.count} vertices, fewer follow them",
            )
        if not is_blank(view, tail):
            raise format_error(
                "ply",
                f"the ascii body holds more rows than the header declares ({vertex.count} "
                f"vertices{f' and {after} other rows' if after else ''}); fix the header's counts",
            )
    token_of = None
    if any(isinstance(p, plyfile.PlyListProperty) for p in vertex.properties):
        names = [p.name for p in vertex.properties]
        first_list = next(i for i, p in enumerate(vertex.properties) if isinstance(p, plyfile.PlyListProperty))
        if max(names.index(a) for a in XYZ) > first_list:
            raise format_error(
                "ply",
                "ascii vertex rows with a list property before x, y or z: the coordinates "
                "are not at fixed positions; put x, y, z first",
            )
        token_of = tuple(names.index(a) for a in XYZ)
    return _Layout(True, vertex.count, start, end, None, [p.name for p in vertex.properties], token_of)


def _decode_bytes(layout: _Layout) -> int:
    if layout.text:
        return ascii_decode_bytes(layout.end - layout.start, layout.count, len(layout.columns))
    return 0  # a view of the body


def probe_ply(view: memoryview) -> CloudHeader:
    """The vertex count and decode size the header declares (the body's layout checked)."""
    layout = _layout(view)
    return CloudHeader("ply", layout.count, _decode_bytes(layout))


def read_ply(view: memoryview, limits: ReadLimits = NO_LIMITS) -> np.ndarray:
    layout = _layout(view, limits)
    limits.check(CloudHeader("ply", layout.count, _decode_bytes(layout)), "the ascii vertex rows")
    if layout.count == 0:
        return np.empty((0, 3), dtype=np.float32)
    if not layout.text:
        rec = np.frombuffer(view, dtype=layout.dtype, count=layout.count, offset=layout.start)
        return xyz_from_fields(rec)
    if layout.token_of is not None:  # list properties: x, y, z at fixed token positions
        table = loadtxt(view[layout.start : layout.end], layout.count, "ply", layout.token_of)
        if table.shape[0] != layout.count:
            raise format_error("ply", ascii_shape_message(table, layout.count, len(layout.columns), "vertex"))
        return np.ascontiguousarray(table, dtype=np.float32)
    table = loadtxt(view[layout.start : layout.end], layout.count, "ply")
    if table.shape != (layout.count, len(layout.columns)):
        raise format_error("ply", ascii_shape_message(table, layout.count, len(layout.columns), "vertex"))
    cols = [layout.columns.index(a) for a in XYZ]
    return np.ascontiguousarray(table[:, cols], dtype=np.float32)
