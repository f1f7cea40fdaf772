"""PLY (ascii, binary_little_endian, binary_big_endian): plyfile parses the header, numpy
the vertex block (see the package docstring)."""

from __future__ import annotations

import io

import numpy as np
import plyfile

from .ascii_rows import ascii_shape_message, loadtxt
from .detect import MAX_HEADER_BYTES, wrong_format_hint
from .errors import format_error
from .fields import XYZ, xyz_from_fields

__all__ = ["read_ply"]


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


def read_ply(view: memoryview) -> np.ndarray:
    prefix = bytes(view[:MAX_HEADER_BYTES])
    if not prefix.startswith((b"ply\n", b"ply\r\n", b"ply\r")):
        raise format_error("ply", "not a PLY file: it does not start with 'ply' and a newline"
                   + wrong_format_hint(view, "ply"))
    stream = io.BytesIO(prefix)
    try:
        # plyfile's own header parser (private, stable across plyfile 1.x; pinned).
        header = plyfile.PlyData._parse_header(stream)
    except UnicodeDecodeError:
        raise format_error("ply", "the header contains non-ASCII bytes") from None
    except plyfile.PlyHeaderParseError as exc:
        if "early end-of-file" in str(exc):
            where = (f"within the first {MAX_HEADER_BYTES} bytes"
                     if len(view) > MAX_HEADER_BYTES else "before the data ends")
            raise format_error("ply", f"truncated header: no 'end_header' line {where}") from None
        raise format_error("ply", f"bad header: {exc}") from None
    body = stream.tell()
    remaining = len(view) - body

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
        raise format_error("ply", f"vertex element has no {'/'.join(missing)} propert"
                   f"{'y' if len(missing) == 1 else 'ies'} "
                   f"(properties: {', '.join(props) or 'none'})")
    if any(isinstance(props[a], plyfile.PlyListProperty) for a in XYZ):
        raise format_error("ply", "vertex x/y/z are list properties; expected scalars")

    text, order = header.text, header.byte_order
    # Which elements must be read to reach the vertices; the fast paths stop there.
    before = elements[: index + 1]
    has_lists = any(isinstance(p, plyfile.PlyListProperty) for e in before for p in e.properties)
    fast = not has_lists and (not text or index == 0)
    needed = elements[: index + 1] if fast else elements
    min_bytes = sum(e.count * _ply_min_row_bytes(e, text, order) for e in needed)
    # +1: an ascii body may lack the newline after its last token.
    if min_bytes > remaining + (1 if text else 0):
        raise format_error("ply", f"truncated body: the header declares {vertex.count} vertices"
                   f"{' (and other elements)' if len(needed) > 1 else ''}, which need at "
                   f"least {min_bytes} bytes, but only {remaining} bytes follow the header")

    if vertex.count == 0:
        return np.empty((0, 3), dtype=np.float32)

    if fast and not text:
        offset = body + sum(e.count * e.dtype(order).itemsize for e in elements[:index])
        rec = np.frombuffer(view, dtype=vertex.dtype(order), count=vertex.count, offset=offset)
        return xyz_from_fields(rec)

    if fast and text:
        table = loadtxt(view[body:], vertex.count, "ply")
        if table.shape != (vertex.count, len(vertex.properties)):
            raise format_error("ply", ascii_shape_message(table, vertex.count,
                                                   len(vertex.properties), "vertex"))
        cols = [[p.name for p in vertex.properties].index(a) for a in XYZ]
        return np.ascontiguousarray(table[:, cols], dtype=np.float32)

    # Rare layouts (list properties in or before the vertex element, ascii elements
    # before it): plyfile reads everything. Sizes were checked above.
    data = plyfile.PlyData.read(io.BytesIO(view), mmap=False)
    return xyz_from_fields(data["vertex"].data)
