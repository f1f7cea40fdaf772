"""Evaluation cases that the dev pairs cannot give: synthetic pairs the training never
saw, grouped in named sets (numpy only).

The seven real dev pairs say little about scans from other sensors, larger baselines
or low overlap. These sets do, with exact ground truth, from seeds far from any
training seed (``SEED_BASE``) and, where named, from sensors the training never draws
(the ``heldout`` split of ``model.data.synthetic.SENSORS``):

- ``heldout-<sensor>``: every heldout preset of the profile (indoor: a time-of-flight
  RGB-D camera; outdoor: VLP-16, a hand-held Ouster OS0-128 with a +-45 deg field tilted
  up to 30 deg, Livox-like forward-looking sensors);
- indoor ``overlap-25-40``: RGB-D fragments of the training sensors overlapping by only
  25-40 %;
- outdoor ``baseline-10-15m``: training sensors 10-15 m apart with any heading change;
- ``scene-<type>``: each scene type (for reading beside a leave-one-scene-type-out run).

Each pair is also moved by a random rigid motion, as the real cases are
(``model.data.cases.random_motion``: any rotation indoors; outdoors any yaw with a tilt
of up to 5 deg), so the network sees them in arbitrary frames.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np

from model.data.cases import random_motion
from model.geometry.transforms import compose, invert_transform, transform_points

__all__ = ["SEED_BASE", "SyntheticCase", "generalisation_sets", "synthetic_cases"]

#: synthetic evaluation seeds start here (training pools use seeds below 10^7)
SEED_BASE = 50_000_000


@dataclass
class SyntheticCase:
    """A case with the interface of ``model.data.cases.Case``: ``load()`` returns the
    moved source, the target and the moved source's sensor origin."""

    id: str
    profile: str
    set: str
    seed: int
    make: dict[str, Any]
    motion: np.ndarray
    info: dict = field(default_factory=dict)

    @property
    def T_target_source(self) -> np.ndarray:
        return compose(_pair(self.profile, self.seed, _key(self.make)).T_target_source, invert_transform(self.motion))

    def load(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p = _pair(self.profile, self.seed, _key(self.make))
        self.info = {k: v for k, v in p.info.items() if isinstance(v, (int, float, str))}
        origin = np.zeros(3) if p.source_origin is None else np.asarray(p.source_origin, np.float64)
        return transform_points(self.motion, p.source), p.target, transform_points(self.motion, origin[None])[0]


def _key(make: dict[str, Any]) -> tuple:
    return tuple(sorted(make.items()))


@lru_cache(maxsize=64)
def _pair(profile: str, seed: int, make: tuple):
    from model.data.synthetic import make_pair

    return make_pair(profile, seed, **dict(make))


def generalisation_sets(profile: str) -> dict[str, dict[str, Any]]:
    """Set name -> ``make_pair`` keyword arguments, for one profile."""
    from model.data.synthetic import SCENES, SENSORS

    sets: dict[str, dict[str, Any]] = {}
    for name, preset in SENSORS.items():
        if preset.profile == profile and preset.split == "heldout":
            sets[f"heldout-{name}"] = {"sensor": name, "split": "heldout"}
    if profile == "indoor":
        rgbd = [n for n, p in SENSORS.items() if p.profile == "indoor" and p.split == "train" and n != "tls"]
        for n in rgbd[:1]:
            sets["overlap-25-40"] = {"sensor": n, "min_overlap": 0.25, "max_overlap": 0.4}
    else:
        sets["baseline-10-15m"] = {"min_distance": 10.0, "max_distance": 15.0, "max_yaw_deg": 180.0}
    for scene, spec in SCENES.items():
        if spec.profile == profile:
            sets[f"scene-{scene}"] = {"scene": scene}
    return sets


def synthetic_cases(
    profile: str, per_set: int = 10, seed: int = 0, sets: list[str] | None = None, max_translation: float = 2.0
) -> list[SyntheticCase]:
    """``per_set`` cases of every generalisation set of ``profile`` (or of ``sets``)."""
    out = []
    for k, (name, make) in enumerate(sorted(generalisation_sets(profile).items())):
        if sets is not None and name not in sets:
            continue
        rng = np.random.default_rng([seed, sum(map(ord, name))])
        for i in range(per_set):
            s = SEED_BASE + 10_000 * k + i
            out.append(
                SyntheticCase(f"{name}#{i}", profile, name, s, make, random_motion(rng, profile, max_translation))
            )
    return out
