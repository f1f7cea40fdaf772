"""Whitespace-separated numeric rows (the bodies of ascii PLY and PCD), parsed by numpy.

One row per line, as PLY and PCD write them. ``skip_lines`` finds where a run of rows
ends by counting newlines a chunk at a time (no per-row Python, no array the size of the
body), so a reader can take exactly its rows, skip another element's rows, and check
that nothing follows them. ``loadtxt`` parses a run of rows with numpy's C parser.
"""

from __future__ import annotations

import io

import numpy as np

from .errors import format_error

__all__ = ["loadtxt", "ascii_shape_message", "skip_lines", "is_blank", "ascii_decode_bytes"]

_CHUNK = 1 << 20
_NEWLINE = 10


def skip_lines(view: memoryview, start: int, lines: int) -> int:
    """The offset just after ``lines`` more newline-terminated lines from ``start``.

    A last line without its newline counts when it holds more than whitespace. Returns
    -1 when fewer lines follow ``start``.
    """
    pos, left, end = start, lines, len(view)
    line_start = start  # where the line after the last newline seen begins
    while left > 0 and pos < end:
        n = min(_CHUNK, end - pos)
        newlines = np.flatnonzero(np.frombuffer(view, np.uint8, count=n, offset=pos) == _NEWLINE)
        if len(newlines) >= left:
            return pos + int(newlines[left - 1]) + 1
        left -= len(newlines)
        if len(newlines):
            line_start = pos + int(newlines[-1]) + 1
        pos += n
    if left == 0:
        return pos
    if left == 1 and not is_blank(view, line_start):
        return end  # the last row has no newline after it
    return -1


def is_blank(view: memoryview, start: int) -> bool:
    """True when ``view[start:]`` holds only whitespace (or nothing)."""
    return not bytes(view[start:]).strip() if len(view) - start < _CHUNK else _blank_chunked(view, start)


def _blank_chunked(view: memoryview, start: int) -> bool:
    for pos in range(start, len(view), _CHUNK):
        if bytes(view[pos : pos + _CHUNK]).strip():
            return False
    return True


def ascii_decode_bytes(text_bytes: int, rows: int, cols: int) -> int:
    """What ``loadtxt`` allocates for ``rows`` x ``cols`` values in ``text_bytes`` of text:
    a copy of the text, the float64 table, and the parser's chunk buffers."""
    return text_bytes + rows * cols * 8 + (1 << 20)


def loadtxt(text_view: memoryview, rows: int, fmt: str, usecols: tuple[int, ...] | None = None) -> np.ndarray:
    """Parse up to ``rows`` whitespace-separated numeric rows as float64 (rows, cols);
    with ``usecols``, only those columns (rows may then hold more values than that)."""
    raw = np.frombuffer(text_view, np.uint8)
    if raw.size and int(raw.max()) > 127:
        bad = int(np.argmax(raw > 127))
        raise format_error(fmt, f"ascii body contains a non-ASCII byte at offset {bad}")

    def parse(view: memoryview) -> np.ndarray:
        if is_blank(view, 0):
            # loadtxt would warn "input contained no data"; warnings.catch_warnings is
            # not thread-safe, so avoid the warning instead of silencing it.
            return np.empty((0, 0), dtype=np.float64)
        # Without usecols, parsing every column is what makes loadtxt reject rows whose
        # column count differs. A binary stream: loadtxt reads it a chunk at a time.
        return np.loadtxt(
            io.BytesIO(view), dtype=np.float64, comments=None, ndmin=2, max_rows=rows, encoding="ascii", usecols=usecols
        )

    try:
        return parse(text_view)
    except ValueError as exc:
        # A body cut mid-line fails on its partial last line; without that line it
        # parses to fewer rows than declared, which the caller reports as truncation.
        text = bytes(text_view[-min(len(text_view), 4096) :])
        cut = text.rfind(b"\n")
        if not text.endswith(b"\n") and cut >= 0:
            keep = len(text_view) - (len(text) - cut - 1)
            try:
                table = parse(text_view[:keep])
            except ValueError:
                pass
            else:
                if table.shape[0] < rows:
                    return table
        raise format_error(fmt, f"malformed ascii body: {exc}") from None


def ascii_shape_message(table: np.ndarray, rows: int, cols: int, what: str) -> str:
    if table.shape[0] < rows:
        return f"truncated ascii body: the header declares {rows} {what} rows but only {table.shape[0]} are present"
    return f"ascii rows have {table.shape[1]} values; the header declares {cols}"
