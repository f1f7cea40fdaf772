"""Evaluation cases: real pairs multiplied by known random rigid motions (numpy only).

A case moves the source scan by a random motion M (and its sensor origin with it) and
composes the ground truth, T' = T M^-1, so the answer is known exactly. Indoors M has a
uniform random rotation; outdoors a yaw over the full circle and a tilt of at most
5 degrees (LiDAR scans stay roughly gravity-aligned); both with a translation of up to
``max_translation`` metres. Motion 0 is the identity (the pair as recorded). The same
seed gives the same cases for every method compared (ours, Open3D, ...).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from model.data.datasets import JsonPairs
from model.geometry.pointio import read_points
from model.geometry.transforms import (
    compose,
    invert_transform,
    make_transform,
    quaternion_to_matrix,
    random_rotation,
    transform_points,
    yaw_rotation,
)

__all__ = ["Case", "real_cases", "random_motion"]


@dataclass
class Case:
    id: str  # "<pair id>#<motion>"
    profile: str
    source_path: Path
    target_path: Path
    motion: np.ndarray  # (4, 4) applied to the source
    T_target_source: np.ndarray  # ground truth for the moved source

    def load(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(moved source, target, moved source sensor origin)."""
        src, tgt = _read(str(self.source_path)), _read(str(self.target_path))
        return transform_points(self.motion, src), tgt, self.motion[:3, 3].copy()


@lru_cache(maxsize=32)
def _read(path: str) -> np.ndarray:
    return read_points(path)


def random_motion(rng: np.random.Generator, profile: str, max_translation: float) -> np.ndarray:
    if profile == "indoor":
        R = random_rotation(rng)
    else:
        axis = np.array([*rng.normal(size=2), 0.0])
        axis /= np.linalg.norm(axis)
        tilt = np.radians(rng.uniform(0, 5.0))
        R = quaternion_to_matrix(np.r_[np.cos(tilt / 2), np.sin(tilt / 2) * axis]) @ yaw_rotation(
            rng.uniform(-np.pi, np.pi)
        )
    d = rng.normal(size=3)
    return make_transform(R, d / np.linalg.norm(d) * rng.uniform(0, max_translation))


def real_cases(
    pairs_json: str | Path,
    motions: int = 10,
    seed: int = 0,
    profiles: list[str] | None = None,
    max_translation: float = 2.0,
) -> list[Case]:
    """``motions`` cases per pair of ``pairs_json`` (the first is the identity)."""
    cases = []
    for s in JsonPairs(pairs_json, profiles):
        rng = np.random.default_rng([seed, sum(map(ord, s.id))])  # stable across processes
        for k in range(motions):
            M = np.eye(4) if k == 0 else random_motion(rng, s.profile, max_translation)
            cases.append(
                Case(
                    f"{s.id}#{k}",
                    s.profile,
                    s.source_path,
                    s.target_path,
                    M,
                    compose(s.T_target_source, invert_transform(M)),
                )
            )
    return cases
