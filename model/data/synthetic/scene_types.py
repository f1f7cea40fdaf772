"""The registry of scene types, by name: what ``make_pair(..., scene=...)`` and
``exclude_scenes=`` refer to, for leave-one-scene-type-out validation."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from model.data.synthetic.raycast import Scene
from model.data.synthetic.scenes_indoor import IndoorScene
from model.data.synthetic.scenes_office_hall import HallScene, OfficeScene
from model.data.synthetic.scenes_outdoor import OutdoorScene, ParkScene, SuburbScene
from model.data.synthetic.synthetic_pair import Profile


@dataclass(frozen=True)
class SceneType:
    """A named scene generator: ``build(rng)`` returns a new random scene."""

    name: str
    profile: Profile
    build: Callable[[np.random.Generator], Scene]
    description: str


SCENES: dict[str, SceneType] = {
    s.name: s
    for s in (
        SceneType(
            "room",
            "indoor",
            IndoorScene.random,
            "a furnished room 3-8 m (3DMatch-like): shelves, cabinets, sofas, tables, clutter",
        ),
        SceneType(
            "office",
            "indoor",
            OfficeScene.random,
            "an open-plan office 8-15 m: desk clusters with partitions along an aisle, cabinets, ceiling panels",
        ),
        SceneType(
            "hall",
            "indoor",
            HallScene.random,
            "a hall 10-30 m across, 4-10 m high: warehouse racks, a lobby or a large open-plan office",
        ),
        SceneType(
            "street",
            "outdoor",
            OutdoorScene.random,
            "an urban canyon (KITTI-like): building rows, sidewalks, poles, trees, parked cars",
        ),
        SceneType(
            "suburb",
            "outdoor",
            SuburbScene.random,
            "detached houses with gable roofs set back from a narrow road, fences, hedges, many trees",
        ),
        SceneType(
            "park",
            "outdoor",
            ParkScene.random,
            "open sloped ground with mounds, tree clusters, bushes, rocks, a path, sparse structures",
        ),
    )
}


def scene_type(name: str, profile: str | None = None) -> SceneType:
    """The scene type ``name``; Raises ValueError when unknown or of another profile."""
    if name not in SCENES:
        raise ValueError(f"unknown scene type {name!r}; known: {sorted(SCENES)}")
    st = SCENES[name]
    if profile is not None and st.profile != profile:
        raise ValueError(f"scene type {name!r} is {st.profile}, not {profile}")
    return st
