"""Whitespace-separated numeric rows (the bodies of ascii PLY and PCD), parsed by numpy."""

from __future__ import annotations

import io

import numpy as np

from .errors import format_error

__all__ = ["loadtxt", "ascii_shape_message"]


def loadtxt(text_view: memoryview, rows: int, fmt: str) -> np.ndarray:
    """Parse up to ``rows`` whitespace-separated numeric rows as float64 (rows, cols)."""
    try:
        text = bytes(text_view).decode("ascii")
    except UnicodeDecodeError as exc:
        raise format_error(fmt, f"ascii body contains a non-ASCII byte at offset {exc.start}") from None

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
        raise format_error(fmt, f"malformed ascii body: {exc}") from None


def ascii_shape_message(table: np.ndarray, rows: int, cols: int, what: str) -> str:
    if table.shape[0] < rows:
        return (f"truncated ascii body: the header declares {rows} {what} rows "
                f"but only {table.shape[0]} are present")
    return f"ascii rows have {table.shape[1]} values; the header declares {cols}"
