"""The one error type of the point-cloud readers, and its message prefix per format."""

from __future__ import annotations

__all__ = ["PointCloudFormatError", "format_error"]


class PointCloudFormatError(ValueError):
    """The input is not a readable point cloud: unknown, empty, truncated or corrupt.

    The message says which format was assumed and what is wrong, in terms a user
    can act on. ``fmt`` is the format name when one was determined, else None.
    """

    def __init__(self, message: str, fmt: str | None = None) -> None:
        super().__init__(message)
        self.fmt = fmt


def format_error(fmt: str, message: str) -> PointCloudFormatError:
    labels = {"ply": "PLY", "pcd": "PCD", "npy": "NPY", "bin": "KITTI .bin"}
    return PointCloudFormatError(f"{labels.get(fmt, fmt)}: {message}", fmt)
