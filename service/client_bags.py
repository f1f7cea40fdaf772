"""ROS bags as scan sources: ``sensor_msgs/PointCloud2`` from rosbag2 (sqlite3 or mcap) and
ROS 1 bags, with the pure-Python ``rosbags`` package (no ROS install).

- ``read_bag_scans(path, topic, start, end, stride)``: the clouds of one topic in
  recording order, each with its header stamp (what trajectories are written with);
- ``pointcloud2_xyz(msg)``: x, y, z of a PointCloud2 as (n, 3) float32, for any field
  layout (float32 or float64 fields, padding, row padding, either byte order); NaN points
  are kept, as every reader keeps invalid points (preprocessing drops them);
- ``BagRef``: a message named in a batch manifest (``BAG:TOPIC@N`` or ``BAG:TOPIC@tSEC``),
  and ``extract_messages`` to read the messages that several pairs name in one pass;
- ``write_bag``: a bag of PointCloud2 messages (tests, tools).

``start`` / ``end`` are seconds from the beginning of the bag (as ``ros2 bag play
--start-offset``), on the recording clock; ``stride`` k keeps every k-th message.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import numpy as np

__all__ = [
    "BagScan",
    "BagRef",
    "bag_message_indices",
    "is_bag",
    "bag_pointcloud_topics",
    "read_bag_scans",
    "pointcloud2_xyz",
    "extract_messages",
    "write_bag",
    "POINTCLOUD2",
]

POINTCLOUD2 = ("sensor_msgs/msg/PointCloud2", "sensor_msgs/PointCloud2")
_FLOAT_FIELDS = {7: "f4", 8: "f8"}  # sensor_msgs/PointField FLOAT32, FLOAT64
_BAG_SUFFIXES = (".mcap", ".db3", ".bag")
_NS = 1_000_000_000


@dataclass(frozen=True)
class BagScan:
    """One cloud of a bag. Shapes: ``points`` (n, 3) float32."""

    index: int  # position among the topic's messages in the bag (0-based, before the time range and stride)
    stamp: float  # header stamp, s
    log_time_ns: int  # when it was recorded
    points: np.ndarray


def is_bag(path: str | Path) -> bool:
    """A rosbag2 folder (with metadata.yaml), or a .mcap / .db3 / ROS 1 .bag file."""
    p = Path(path)
    return (p.is_dir() and (p / "metadata.yaml").is_file()) or (p.is_file() and p.suffix.lower() in _BAG_SUFFIXES)


def _reader(path: Path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    if not path.exists():
        raise FileNotFoundError(f"no such bag: {path}")
    # the bag's own message definitions win; the typestore covers bags without them
    return AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))


def _open(path: Path):
    from rosbags.highlevel import AnyReaderError

    reader = _reader(path)
    try:
        reader.open()
    except AnyReaderError as exc:
        raise ValueError(f"{path}: not a readable ROS bag ({exc})") from None
    return reader


def bag_pointcloud_topics(path: str | Path) -> dict[str, int]:
    """The PointCloud2 topics of a bag and their message counts."""
    reader = _open(Path(path))
    try:
        return {c.topic: c.msgcount for c in reader.connections if c.msgtype in POINTCLOUD2}
    finally:
        reader.close()


def _connections(reader: Any, path: Path, topic: str | None) -> list:
    clouds = [c for c in reader.connections if c.msgtype in POINTCLOUD2]
    topics = sorted({c.topic for c in clouds})
    if topic is None:
        if len(topics) != 1:
            raise ValueError(
                f"{path}: name the topic with --topic; PointCloud2 topics in the bag: {', '.join(topics) or 'none'}"
            )
        topic = topics[0]
    chosen = [c for c in clouds if c.topic == topic]
    if not chosen:
        other = [c.msgtype for c in reader.connections if c.topic == topic]
        what = f"its type is {other[0]}, not sensor_msgs/msg/PointCloud2" if other else "no such topic"
        raise ValueError(f"{path}: topic {topic!r}: {what}; PointCloud2 topics: {', '.join(topics) or 'none'}")
    return chosen


def read_bag_scans(
    path: str | Path,
    topic: str | None = None,
    *,
    start: float | None = None,
    end: float | None = None,
    stride: int = 1,
) -> Iterator[BagScan]:
    """The clouds of ``topic`` (default: the bag's only PointCloud2 topic), in recording order.

    Args:
        start, end: seconds from the bag's first message (recording clock); None: open.
        stride: keep every ``stride``-th message of the range.

    Raises:
        ValueError: not a bag, no such PointCloud2 topic, or a message without x, y, z.
        FileNotFoundError: no such path.
    """
    path = Path(path)
    reader = _open(path)
    try:
        for index, conn, log_ns, raw in _in_range(reader, path, topic, start, end, stride):
            msg = reader.deserialize(raw, conn.msgtype)
            stamp = msg.header.stamp
            secs = float(getattr(stamp, "sec", getattr(stamp, "secs", 0))) + 1e-9 * float(
                getattr(stamp, "nanosec", getattr(stamp, "nsecs", 0))
            )
            try:
                pts = pointcloud2_xyz(msg)
            except ValueError as exc:
                raise ValueError(f"{path}: message {index} on {conn.topic}: {exc}") from None
            yield BagScan(index=index, stamp=secs, log_time_ns=int(log_ns), points=pts)
    finally:
        reader.close()


def _in_range(
    reader: Any, path: Path, topic: str | None, start: float | None, end: float | None, stride: int
) -> Iterator[tuple[int, Any, int, bytes]]:
    """(index on the topic, connection, log time ns, raw message) of the messages that
    ``read_bag_scans`` keeps, not deserialised."""
    if stride < 1:
        raise ValueError("stride must be at least 1")
    conns = _connections(reader, path, topic)
    t0 = reader.start_time
    lo = None if start is None else t0 + int(round(start * _NS))
    hi = None if end is None else t0 + int(round(end * _NS)) + 1  # rosbags' stop is exclusive
    kept = 0
    for index, (conn, log_ns, raw) in enumerate(reader.messages(connections=conns)):
        if (lo is not None and log_ns < lo) or (hi is not None and log_ns >= hi):
            continue
        kept += 1
        if (kept - 1) % stride == 0:
            yield index, conn, log_ns, raw


def bag_message_indices(
    path: str | Path,
    topic: str | None = None,
    *,
    start: float | None = None,
    end: float | None = None,
    stride: int = 1,
) -> tuple[str, list[int]]:
    """(the topic, the indices on it) of the messages ``read_bag_scans`` keeps for these
    arguments, without decoding a cloud (``equigspr batch`` on a bag)."""
    path = Path(path)
    reader = _open(path)
    try:
        name = _connections(reader, path, topic)[0].topic
        indices = [r[0] for r in _in_range(reader, path, topic, start, end, stride)]
    finally:
        reader.close()
    return name, indices


def pointcloud2_xyz(msg: Any) -> np.ndarray:
    """x, y, z of a ``sensor_msgs/PointCloud2`` as a new float32 array (height * width, 3).

    Raises:
        ValueError: no x, y or z field, a field that is not FLOAT32 / FLOAT64, or a data
            block shorter than ``height * row_step``.
    """
    fields = {f.name: f for f in msg.fields}
    missing = [n for n in "xyz" if n not in fields]
    if missing:
        raise ValueError(f"PointCloud2 has no field {', '.join(missing)} (fields: {', '.join(fields)})")
    order = ">" if msg.is_bigendian else "<"
    formats = []
    for n in "xyz":
        f = fields[n]
        if f.datatype not in _FLOAT_FIELDS or f.count != 1:
            raise ValueError(
                f"PointCloud2 field {n} has datatype {f.datatype} x {f.count}; expected one FLOAT32 (7) or FLOAT64 (8)"
            )
        formats.append(order + _FLOAT_FIELDS[f.datatype])
    height, width, step, row = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
    n = height * width
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if n == 0:
        return np.empty((0, 3), np.float32)
    if step <= 0 or row < width * step or data.size < (height - 1) * row + width * step:
        raise ValueError(
            f"PointCloud2 data holds {data.size} bytes, too few for {height} x {width} points of "
            f"{step} bytes (row_step {row})"
        )
    dtype = np.dtype(
        {"names": list("xyz"), "formats": formats, "offsets": [int(fields[c].offset) for c in "xyz"], "itemsize": step}
    )
    if row == width * step:
        rec = np.frombuffer(data[: n * step].tobytes(), dtype=dtype)
    else:  # rows padded past their points
        rows = np.lib.stride_tricks.as_strided(data, shape=(height, width * step), strides=(row, 1))
        rec = np.frombuffer(np.ascontiguousarray(rows).tobytes(), dtype=dtype)
    out = np.empty((n, 3), np.float32)
    for k, c in enumerate("xyz"):
        out[:, k] = rec[c]
    return out


_REF = re.compile(r"^(?P<bag>.+?):(?P<topic>/[^@]*)@(?P<sel>t?)(?P<value>[0-9]+(?:\.[0-9]*)?)$")


@dataclass(frozen=True)
class BagRef:
    """One message of a bag, as a manifest names it: ``BAG:TOPIC@N`` (the N-th message
    on TOPIC, 0-based, in recording order) or ``BAG:TOPIC@tSECONDS`` (the message whose
    header stamp is within 1 ms of SECONDS)."""

    bag: str
    topic: str
    index: int | None = None
    stamp: float | None = None

    @classmethod
    def parse(cls, text: str) -> BagRef | None:
        """The reference written in ``text``, or None when it is a plain path."""
        m = _REF.match(str(text))
        if m is None:
            return None
        if m["sel"] == "t":
            return cls(m["bag"], m["topic"], stamp=float(m["value"]))
        if "." in m["value"]:
            return None
        return cls(m["bag"], m["topic"], index=int(m["value"]))

    def resolved(self, base: Path) -> BagRef:
        """The same message with the bag's path made absolute against ``base``."""
        p = Path(self.bag).expanduser()
        return BagRef(str(p if p.is_absolute() else base / p), self.topic, self.index, self.stamp)

    def __str__(self) -> str:
        sel = f"t{self.stamp!r}" if self.stamp is not None else str(self.index)
        return f"{self.bag}:{self.topic}@{sel}"


def extract_messages(refs: Sequence[BagRef], folder: Path) -> dict[BagRef, Path | Exception]:
    """Read the messages ``refs`` name, one pass per bag and topic, each into ``folder`` as
    .npy; a message that cannot be read maps to its error (ValueError / OSError)."""
    out: dict[BagRef, Path | Exception] = {}
    groups: dict[tuple[str, str], list[BagRef]] = {}
    for r in dict.fromkeys(refs):
        groups.setdefault((r.bag, r.topic), []).append(r)
    for (bag, topic), wanted in groups.items():
        try:
            scans = list(_selected(read_bag_scans(bag, topic), wanted))
        except (ValueError, OSError) as exc:
            out.update({r: exc for r in wanted})
            continue
        for r, scan in scans:
            if scan is None:
                out[r] = ValueError(
                    f"{r}: no such message ({'no stamp within 1 ms' if r.stamp is not None else 'index past the last message'})"
                )
                continue
            dest = folder / f"{len(out):06d}.npy"
            np.save(dest, scan.points)
            out[r] = dest
    return out


def _selected(scans: Iterable[BagScan], wanted: list[BagRef]) -> Iterator[tuple[BagRef, BagScan | None]]:
    by_index = {r.index: r for r in wanted if r.index is not None}
    by_stamp = [r for r in wanted if r.stamp is not None]
    found: dict[BagRef, BagScan] = {}
    for scan in scans:
        if scan.index in by_index:
            found[by_index[scan.index]] = scan
        for r in by_stamp:
            if abs(scan.stamp - r.stamp) <= 1e-3:
                found[r] = scan
    for r in wanted:
        yield r, found.get(r)


def write_bag(
    path: str | Path,
    clouds: Sequence[np.ndarray],
    stamps: Sequence[float],
    topic: str = "/points",
    *,
    storage: str = "mcap",
    frame_id: str = "lidar",
) -> Path:
    """A bag of PointCloud2 messages with float32 x, y, z, stamped ``stamps`` (s, rounded to
    the microsecond) and recorded at those times.

    Args:
        storage: "mcap" or "sqlite3" (a rosbag2 folder at ``path``), or "ros1" (a ROS 1
            ``.bag`` file at ``path``).
    """
    from rosbags.typesys import Stores, get_typestore

    msgtype = "sensor_msgs/msg/PointCloud2"
    path = Path(path)
    if storage == "ros1":
        from rosbags.rosbag1 import Writer as Ros1Writer

        ts = get_typestore(Stores.ROS1_NOETIC)
        writer, serialize = Ros1Writer(path), ts.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        ts = get_typestore(Stores.ROS2_HUMBLE)
        plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
        writer, serialize = Writer(path, version=9, storage_plugin=plugin), ts.serialize_cdr
    T = ts.types
    with writer:
        conn = writer.add_connection(topic, msgtype, typestore=ts)
        fields = [
            T["sensor_msgs/msg/PointField"](name=n, offset=4 * k, datatype=7, count=1) for k, n in enumerate("xyz")
        ]
        for seq, (pts, stamp) in enumerate(zip(clouds, stamps)):
            pts = np.ascontiguousarray(pts, dtype="<f4")
            ns = int(round(stamp * 1e6)) * 1000
            time = T["builtin_interfaces/msg/Time"](sec=ns // _NS, nanosec=ns % _NS)
            # ROS 1's Header also counts its messages (seq)
            header = (
                T["std_msgs/msg/Header"](seq=seq, stamp=time, frame_id=frame_id)
                if storage == "ros1"
                else T["std_msgs/msg/Header"](stamp=time, frame_id=frame_id)
            )
            msg = T[msgtype](
                header=header,
                height=1,
                width=len(pts),
                fields=fields,
                is_bigendian=False,
                point_step=12,
                row_step=12 * len(pts),
                data=pts.view(np.uint8).reshape(-1),
                is_dense=True,
            )
            writer.write(conn, ns, serialize(msg, msgtype))
    return path
