"""A sequence of scans for odometry: a folder of scan files, or a topic of a ROS bag.

``open_scans`` gives a ``ScanSequence``: one file per scan (bag messages are written to a
scratch folder as .npy, in one pass), its name (file stem, or message index) and its
time stamp in seconds:

- bag: the message's header stamp;
- folder: the line of a ``times.txt`` (KITTI's layout: ``sequences/00/times.txt`` beside
  ``velodyne/``, or inside the folder; or ``--times FILE``), by frame number when the file
  names are numbers; without one, the scan's position in the sequence.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["ScanSequence", "open_scans"]


@dataclass(frozen=True)
class ScanSequence:
    """Scans in order. ``files[k]`` is scan k (a path the client reads), ``names[k]`` its
    name (file stem or bag message index), ``stamps[k]`` its time (s); ``stamp_source``
    says where the stamps came from."""

    files: list[Path]
    names: list[str]
    stamps: list[float]
    stamp_source: str
    label: str  # what the sequence is, for messages

    def __len__(self) -> int:
        return len(self.files)


def _natural_key(p: Path) -> list:
    return [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", p.name)]


def _folder_stamps(folder: Path, names: list[str], times: Path | None) -> tuple[list[float], str]:
    if times is not None and not times.is_file():
        raise ValueError(f"--times {times}: no such file")
    candidates = [times] if times is not None else [folder / "times.txt", folder.parent / "times.txt"]
    for c in candidates:
        if c is not None and c.is_file():
            t = np.loadtxt(c, dtype=np.float64, ndmin=1)
            if all(n.isdigit() for n in names) and max(int(n) for n in names) < len(t):
                return [float(t[int(n)]) for n in names], str(c)
            if len(t) >= len(names):
                return [float(v) for v in t[: len(names)]], str(c)
            if times is not None:
                raise ValueError(f"{times} has {len(t)} stamps for {len(names)} scans")
    return [float(k) for k in range(len(names))], "scan index (no times.txt)"


def open_scans(
    path: Path,
    *,
    glob: str = "*.bin",
    max_scans: int | None = None,
    topic: str | None = None,
    start: float | None = None,
    end: float | None = None,
    stride: int = 1,
    times: Path | None = None,
    scratch: Path | None = None,
) -> ScanSequence:
    """The scans of a folder (``glob``, natural name order) or of a bag (``topic``, time
    range ``start`` / ``end`` in s from the bag's start, every ``stride``-th message).

    ``scratch`` is where bag messages are written (required for a bag). ``max_scans``
    keeps the first N (after the range and stride). Raises ValueError / OSError.
    """
    from .client_bags import is_bag, read_bag_scans

    if stride < 1:
        raise ValueError("--stride must be at least 1")
    if is_bag(path):
        if scratch is None:
            raise ValueError("reading a bag needs a scratch folder")
        files, names, stamps = [], [], []
        for scan in read_bag_scans(path, topic, start=start, end=end, stride=stride):
            if max_scans is not None and len(files) >= max_scans:
                break
            f = scratch / f"{scan.index:08d}.npy"
            np.save(f, scan.points)
            files.append(f)
            names.append(str(scan.index))
            stamps.append(scan.stamp)
        return ScanSequence(files, names, stamps, "message header stamps", f"bag {path}")
    if not path.is_dir():
        raise ValueError(
            f"{path} is neither a folder of scans nor a ROS bag (a rosbag2 folder with "
            "metadata.yaml, a .mcap / .db3 file or a ROS 1 .bag)"
        )
    if topic is not None or start is not None or end is not None:
        raise ValueError("--topic, --start and --end are for bags; a folder takes --glob, --stride, --max-scans")
    scans = sorted((p for p in path.glob(glob) if p.is_file()), key=_natural_key)[::stride]
    if max_scans is not None:
        scans = scans[:max_scans]
    names = [p.stem for p in scans]
    stamps, source = _folder_stamps(path, names, times)
    return ScanSequence(scans, names, stamps, source, f"{path} ({glob})")
