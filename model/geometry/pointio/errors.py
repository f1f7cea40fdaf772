"""The error types of the point-cloud readers, and their message prefix per format."""

from __future__ import annotations

__all__ = ["PointCloudFormatError", "TooManyPointsError", "DecodeTooLargeError", "format_error"]

_LABELS = {"ply": "PLY", "pcd": "PCD", "npy": "NPY", "bin": "KITTI .bin", "las": "LAS", "laz": "LAZ"}


class PointCloudFormatError(ValueError):
    """The input is not a readable point cloud: unknown, empty, truncated or corrupt.

    The message says which format was assumed and what is wrong, in terms a user
    can act on. ``fmt`` is the format name when one was determined, else None.
    """

    def __init__(self, message: str, fmt: str | None = None) -> None:
        super().__init__(message)
        self.fmt = fmt


class TooManyPointsError(PointCloudFormatError):
    """The header declares more points (``count``) than the caller allows (``limit``);
    raised before any of them is read."""

    def __init__(self, fmt: str, count: int, limit: int) -> None:
        super().__init__(
            f"{_LABELS.get(fmt, fmt)}: the header declares {count} points, over the limit of {limit} points per cloud",
            fmt,
        )
        self.count = count
        self.limit = limit


class DecodeTooLargeError(PointCloudFormatError):
    """Reading the file would allocate ``nbytes`` (a decompressed block, an ascii table),
    more than the caller allows (``limit``); raised before allocating."""

    def __init__(self, fmt: str, nbytes: int, limit: int, what: str) -> None:
        super().__init__(
            f"{_LABELS.get(fmt, fmt)}: {what} needs {nbytes} bytes to decode, over the limit of {limit} bytes", fmt
        )
        self.nbytes = nbytes
        self.limit = limit


def format_error(fmt: str, message: str) -> PointCloudFormatError:
    return PointCloudFormatError(f"{_LABELS.get(fmt, fmt)}: {message}", fmt)
