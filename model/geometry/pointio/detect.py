"""Format names, and telling a file's format from its name or its first bytes."""

from __future__ import annotations

from pathlib import Path
from typing import Union

from .errors import PointCloudFormatError

__all__ = [
    "SUPPORTED_FORMATS",
    "MAX_HEADER_BYTES",
    "BytesLike",
    "normalise_format",
    "sniff",
    "detect_format",
    "wrong_format_hint",
]

SUPPORTED_FORMATS: tuple[str, ...] = ("ply", "pcd", "npy", "bin", "las", "laz")  # las / laz: ../lasio.py


BytesLike = Union[bytes, bytearray, memoryview]


# Headers are parsed from a bounded prefix: a real PLY/PCD/NPY header is a few
# hundred bytes; 1 MiB leaves room for long comment blocks while bounding the work.
MAX_HEADER_BYTES = 1 << 20


def normalise_format(fmt: str) -> str:
    name = str(fmt).strip().lower().lstrip(".")
    if name not in SUPPORTED_FORMATS:
        raise PointCloudFormatError(f"unknown point-cloud format {fmt!r}; supported: {', '.join(SUPPORTED_FORMATS)}")
    return name


def sniff(data: BytesLike) -> str | None:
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
    sniffed = sniff(data)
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


def wrong_format_hint(view: memoryview, fmt: str) -> str:
    """A suffix for 'wrong magic' errors when the content is clearly another format."""
    other = sniff(view)
    return f" (the content looks like {other.upper()})" if other and other != fmt else ""
