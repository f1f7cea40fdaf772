"""Readers for real registration datasets, numpy only.

Every reader yields ``RegistrationSample``s with ``T_target_source`` in the project's
convention. Layouts:

- 3DMatch (test / geometric-registration benchmark): ``ROOT/<scene>/cloud_bin_<i>.ply``
  and ``ROOT/<scene>/gt.log`` (optionally ``gt.info``). A gt.log entry is a header line
  ``i j n`` followed by four rows of a 4x4 matrix that maps fragment j into fragment i,
  so source = j, target = i. Scene folders may also be ``ROOT/<scene>-evaluation/gt.log``
  beside ``ROOT/<scene>/`` (the benchmark's split layout); both are found.
- KITTI odometry: ``ROOT/sequences/<seq>/velodyne/<frame>.bin``,
  ``ROOT/sequences/<seq>/calib.txt`` (``Tr:`` velodyne -> camera 0) and
  ``ROOT/poses/<seq>.txt`` (camera-0 poses in the world, 12 numbers a line). The pose
  of scan j in scan i's LiDAR frame is ``Tr^-1 P_i^-1 P_j Tr``. As in FCGF and later
  work, pairs are frames at least ``min_distance`` metres apart, and the published poses
  are refined by ICP (``refine="icp"``) since they are off by decimetres for many frames;
  refined poses are cached in a JSON file beside the output of the first run.
- pairs.json (this project's format, as in ``../shared/data``): a list of objects with
  ``id``, ``profile``, ``source``, ``target`` (paths relative to the file) and a 4x4
  ``T_target_source``.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from model.geometry.pointio import read_points
from model.geometry.transforms import compose, invert_transform

__all__ = [
    "RegistrationSample",
    "parse_gt_log",
    "ThreeDMatchPairs",
    "KittiOdometryPairs",
    "JsonPairs",
    "read_kitti_calib",
    "read_kitti_poses",
]


@dataclass
class RegistrationSample:
    id: str
    profile: str
    source_path: Path
    target_path: Path
    T_target_source: np.ndarray
    meta: dict = field(default_factory=dict)

    def load(self) -> tuple[np.ndarray, np.ndarray]:
        return read_points(self.source_path), read_points(self.target_path)


def parse_gt_log(text: str) -> list[tuple[int, int, np.ndarray]]:
    """[(i, j, T (4, 4)), ...] from a 3DMatch gt.log text (T maps fragment j into i)."""
    rows = [ln.split() for ln in text.splitlines() if ln.strip()]
    if len(rows) % 5:
        raise ValueError(f"gt.log has {len(rows)} non-empty lines; expected a multiple of 5")
    out = []
    for k in range(0, len(rows), 5):
        head = rows[k]
        if len(head) < 2:
            raise ValueError(f"gt.log entry {k // 5}: bad header {' '.join(head)!r}")
        T = np.array([[float(v) for v in rows[k + r]] for r in range(1, 5)], dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"gt.log entry {k // 5}: matrix is not 4x4")
        out.append((int(head[0]), int(head[1]), T))
    return out


class _SampleList:
    """A list of samples with len, indexing and iteration."""

    samples: list[RegistrationSample]

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, k: int) -> RegistrationSample:
        return self.samples[k]

    def __iter__(self) -> Iterator[RegistrationSample]:
        return iter(self.samples)


class ThreeDMatchPairs(_SampleList):
    """All gt.log pairs of the scenes under ``root`` (or of ``scenes``)."""

    def __init__(self, root: str | Path, scenes: list[str] | None = None):
        self.root = Path(root)
        self.samples: list[RegistrationSample] = []
        logs = sorted(self.root.glob("*/gt.log"))
        if not logs:
            raise FileNotFoundError(f"no <scene>/gt.log under {self.root}")
        for log in logs:
            scene = re.sub(r"-evaluation$", "", log.parent.name)
            if scenes is not None and scene not in scenes:
                continue
            frag_dir = self.root / scene if (self.root / scene).is_dir() else log.parent
            for i, j, T in parse_gt_log(log.read_text()):
                self.samples.append(
                    RegistrationSample(
                        id=f"{scene}/{j}-{i}",
                        profile="indoor",
                        source_path=frag_dir / f"cloud_bin_{j}.ply",
                        target_path=frag_dir / f"cloud_bin_{i}.ply",
                        T_target_source=T,
                        meta={"scene": scene},
                    )
                )


def read_kitti_calib(path: str | Path) -> np.ndarray:
    """The 4x4 velodyne -> camera-0 transform (``Tr:`` line) of a KITTI calib.txt."""
    for line in Path(path).read_text().splitlines():
        if line.startswith("Tr:") or line.startswith("Tr_velo_to_cam:"):
            vals = np.array(line.split(":", 1)[1].split(), dtype=np.float64)
            T = np.eye(4)
            T[:3, :4] = vals.reshape(3, 4)
            return T
    raise ValueError(f"{path}: no 'Tr:' line")


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """(F, 4, 4) camera-0 poses in the world from a KITTI poses file."""
    vals = np.loadtxt(path, dtype=np.float64, ndmin=2)
    if vals.shape[1] != 12:
        raise ValueError(f"{path}: expected 12 numbers a line, got {vals.shape[1]}")
    P = np.tile(np.eye(4), (len(vals), 1, 1))
    P[:, :3, :4] = vals.reshape(-1, 3, 4)
    return P


class KittiOdometryPairs(_SampleList):
    """Scan pairs of KITTI odometry sequences with LiDAR-frame ground truth.

    ``refine``: ``None`` keeps the published poses; ``"icp"`` refines each pair with
    point-to-plane ICP on 0.3 m voxels (cached in ``cache_file``).
    """

    def __init__(
        self,
        root: str | Path,
        sequences: list[str],
        min_distance: float = 10.0,
        max_distance: float | None = None,
        refine: str | None = "icp",
        cache_file: str | Path | None = None,
    ):
        self.root = Path(root)
        self.samples: list[RegistrationSample] = []
        self.refine = refine
        self.cache_file = Path(cache_file) if cache_file else None
        self._cache: dict[str, list] = {}
        if self.cache_file and self.cache_file.exists():
            self._cache = json.loads(self.cache_file.read_text())
        for seq in sequences:
            seq_dir = self.root / "sequences" / seq
            Tr = read_kitti_calib(seq_dir / "calib.txt")
            P = read_kitti_poses(self.root / "poses" / f"{seq}.txt")
            L = P @ Tr[None]  # LiDAR poses in the world: velodyne -> camera 0 -> world
            velo = sorted((seq_dir / "velodyne").glob("*.bin"))
            frames = [int(p.stem) for p in velo]
            centres = L[frames, :3, 3]
            i = 0
            while i < len(frames):
                d = np.linalg.norm(centres[i + 1 :] - centres[i], axis=1)
                nxt = np.flatnonzero(d >= min_distance)
                if not len(nxt):
                    break
                j = i + 1 + int(nxt[0])
                if max_distance is None or d[nxt[0]] <= max_distance:
                    fi, fj = frames[i], frames[j]
                    # T maps scan fj (source) into scan fi (target): Tr^-1 P_i^-1 P_j Tr
                    T = compose(invert_transform(Tr), invert_transform(P[fi]), P[fj], Tr)
                    self.samples.append(
                        RegistrationSample(
                            id=f"{seq}/{fj:06d}-{fi:06d}",
                            profile="outdoor",
                            source_path=velo[j],
                            target_path=velo[i],
                            T_target_source=T,
                            meta={"sequence": seq, "distance_m": float(d[nxt[0]]), "refined": False},
                        )
                    )
                i = j

    def __getitem__(self, k: int) -> RegistrationSample:
        s = self.samples[k]
        if self.refine == "icp" and not s.meta["refined"]:
            s.T_target_source = self._refined(s)
            s.meta["refined"] = True
        return s

    def __iter__(self) -> Iterator[RegistrationSample]:
        return (self[k] for k in range(len(self)))

    def _refined(self, s: RegistrationSample) -> np.ndarray:
        if s.id in self._cache:
            return np.asarray(self._cache[s.id], dtype=np.float64)
        from model.geometry.icp import point_to_plane_icp
        from model.geometry.preprocess import clean_points, voxel_downsample

        src, tgt = s.load()
        S, _ = voxel_downsample(clean_points(src), 0.3)
        T_, _ = voxel_downsample(clean_points(tgt), 0.3)
        res = point_to_plane_icp(
            S, T_, s.T_target_source, max_distance=2.0, min_distance=0.3, iterations=50, max_source_points=20000
        )
        self._cache[s.id] = res.T.tolist()
        if self.cache_file:
            self.cache_file.parent.mkdir(parents=True, exist_ok=True)
            self.cache_file.write_text(json.dumps(self._cache))
        return res.T


class JsonPairs(_SampleList):
    """The pairs.json format of ``../shared/data``."""

    def __init__(self, path: str | Path, profiles: list[str] | None = None):
        self.path = Path(path)
        entries = json.loads(self.path.read_text())
        self.samples = [
            RegistrationSample(
                id=e["id"],
                profile=e["profile"],
                source_path=self.path.parent / e["source"],
                target_path=self.path.parent / e["target"],
                T_target_source=np.asarray(e["T_target_source"], dtype=np.float64),
                meta={k: v for k, v in e.items() if k not in ("source", "target", "T_target_source")},
            )
            for e in entries
            if profiles is None or e["profile"] in profiles
        ]
