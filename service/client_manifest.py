"""The pairs ``equigspr batch`` registers: a CSV / JSONL manifest (``read_manifest``),
or the messages of a ROS bag (``bag_pairs``). A cloud is a file path, or a bag message
written ``BAG:TOPIC@N`` / ``BAG:TOPIC@tSECONDS`` (``service.client_bags``)."""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass
from pathlib import Path

__all__ = ["PROFILE_NAMES", "ManifestPair", "read_manifest", "bag_pairs"]

PROFILE_NAMES = ("indoor", "outdoor")


@dataclass(frozen=True)
class ManifestPair:
    id: str
    source: str  # as written in the manifest
    target: str
    profile: str
    source_path: Path  # resolved against the manifest's folder
    target_path: Path


def _resolve(base: Path, p: str) -> Path:
    """A manifest entry against the manifest's folder: a path, or a bag reference whose
    bag part is resolved the same way (``BAG:TOPIC@N``)."""
    from .client_bags import BagRef

    ref = BagRef.parse(p)
    if ref is not None:
        return Path(str(ref.resolved(base)))
    q = Path(p).expanduser()
    return q if q.is_absolute() else base / q


def read_manifest(path: str | Path, default_profile: str = "indoor") -> list[ManifestPair]:
    """Pairs of a CSV (header: source,target[,profile][,id]) or JSONL manifest.

    The format is chosen by extension (.csv; .jsonl / .ndjson / .json), else by the first
    non-blank character ('{' means JSONL). The default id is ``source|target`` as written
    (not the resolved paths), so moving the data and the manifest together keeps resume
    working. Duplicate ids are an error: resume counts on each id naming one pair.
    """
    path = Path(path)
    text = path.read_text(encoding="utf-8-sig")
    base = path.parent
    ext = path.suffix.lower()
    jsonl = ext in (".jsonl", ".ndjson", ".json") or (ext != ".csv" and text.lstrip().startswith("{"))
    rows: list[tuple[int, dict]] = []
    if jsonl:
        for n, line in enumerate(text.splitlines(), 1):
            if not line.strip():
                continue
            try:
                obj = json.loads(line)
            except json.JSONDecodeError as exc:
                raise ValueError(f"{path}:{n}: not a JSON object: {exc}") from None
            if not isinstance(obj, dict):
                raise ValueError(f"{path}:{n}: expected a JSON object, got {type(obj).__name__}")
            rows.append((n, obj))
    else:
        reader = csv.DictReader(io.StringIO(text))
        names = [h.strip().lower() for h in (reader.fieldnames or [])]
        if "source" not in names or "target" not in names:
            raise ValueError(f"{path}: the CSV header must name 'source' and 'target' (got {reader.fieldnames})")
        reader.fieldnames = names
        for n, row in enumerate(reader, 2):
            if not any((v or "").strip() for v in row.values() if isinstance(v, str)):
                continue
            rows.append((n, {k: (v.strip() if isinstance(v, str) else v) for k, v in row.items() if k}))
    pairs: list[ManifestPair] = []
    seen: dict[str, int] = {}
    for n, row in rows:
        src, tgt = row.get("source"), row.get("target")
        if not src or not tgt:
            raise ValueError(f"{path}:{n}: 'source' and 'target' are required")
        profile = row.get("profile") or default_profile
        if profile not in PROFILE_NAMES:
            raise ValueError(f"{path}:{n}: unknown profile {profile!r}; expected one of {list(PROFILE_NAMES)}")
        pid = str(row.get("id") or f"{src}|{tgt}")
        if pid in seen:
            raise ValueError(f"{path}:{n}: duplicate id {pid!r} (first on line {seen[pid]})")
        seen[pid] = n
        pairs.append(ManifestPair(pid, str(src), str(tgt), profile, _resolve(base, str(src)), _resolve(base, str(tgt))))
    return pairs


def bag_pairs(
    bag: str | Path,
    topic: str | None = None,
    *,
    start: float | None = None,
    end: float | None = None,
    stride: int = 1,
    gap: int = 1,
    profile: str = "indoor",
) -> list[ManifestPair]:
    """The pairs of a bag's messages (``equigspr batch BAG``): the messages that
    ``odometry`` would read for ``topic`` / ``start`` / ``end`` / ``stride``, each kept
    message k as the source against kept message k - ``gap`` as the target (T_target_source
    is then the motion from the earlier scan's frame to the later one's). Ids are the
    ``BAG:TOPIC@N|BAG:TOPIC@M`` references, so a rerun resumes.

    Raises:
        ValueError: not a bag, no such topic, ``stride`` or ``gap`` below 1, or fewer than
            ``gap + 1`` messages in the range.
    """
    from .client_bags import BagRef, bag_message_indices

    if gap < 1:
        raise ValueError("gap must be at least 1")
    if profile not in PROFILE_NAMES:
        raise ValueError(f"unknown profile {profile!r}; expected one of {list(PROFILE_NAMES)}")
    name, idx = bag_message_indices(bag, topic, start=start, end=end, stride=stride)
    if len(idx) <= gap:
        raise ValueError(f"{bag}: {len(idx)} message(s) of {name} in the range; a pair needs {gap + 1}")
    bag = Path(bag)
    written = [str(BagRef(str(bag), name, index=i)) for i in idx]
    resolved = [Path(str(BagRef(str(bag.resolve()), name, index=i))) for i in idx]
    return [
        ManifestPair(
            f"{written[k]}|{written[k - gap]}", written[k], written[k - gap], profile, resolved[k], resolved[k - gap]
        )
        for k in range(gap, len(idx))
    ]
