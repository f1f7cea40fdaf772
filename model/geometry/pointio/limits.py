"""What a file's header declares (``CloudHeader``) and what a caller allows (``ReadLimits``).

Every reader parses its header first and checks it against the limits before it
allocates anything of the declared size, so a caller that reads untrusted uploads (the
service) bounds both the points and the memory a file can make it hold. ``decode_bytes``
counts what a reader allocates besides the (n, 3) float32 result: a decompressed LZF
block, the copy and float64 table of an ascii body, LAS point records.
"""

from __future__ import annotations

from dataclasses import dataclass

from .errors import DecodeTooLargeError, TooManyPointsError

__all__ = ["CloudHeader", "ReadLimits", "NO_LIMITS"]


@dataclass(frozen=True)
class CloudHeader:
    """A file's declared size: ``fmt``, ``points`` and the reader's ``decode_bytes``."""

    fmt: str
    points: int
    decode_bytes: int

    @property
    def result_bytes(self) -> int:
        """Bytes of the (points, 3) float32 result."""
        return self.points * 12


@dataclass(frozen=True)
class ReadLimits:
    """Most points a file may declare, and most bytes its reader may allocate besides the
    result; None: no limit."""

    max_points: int | None = None
    max_bytes: int | None = None

    def check_points(self, fmt: str, points: int) -> None:
        """Raises TooManyPointsError when ``points`` is over ``max_points``."""
        if self.max_points is not None and points > self.max_points:
            raise TooManyPointsError(fmt, points, self.max_points)

    def check(self, header: CloudHeader, what: str = "the file") -> None:
        """Raises TooManyPointsError or DecodeTooLargeError when ``header`` is over a limit."""
        self.check_points(header.fmt, header.points)
        if self.max_bytes is not None and header.decode_bytes > self.max_bytes:
            raise DecodeTooLargeError(header.fmt, header.decode_bytes, self.max_bytes, what)


NO_LIMITS = ReadLimits()
