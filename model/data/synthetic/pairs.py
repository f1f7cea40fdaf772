"""``make_pair``: one entry point for both profiles, and ``rebuild_scene`` for exact checks."""

from __future__ import annotations

from typing import Any

from model.data.synthetic.pairs_indoor import make_indoor_pair
from model.data.synthetic.pairs_outdoor import make_outdoor_pair
from model.data.synthetic.raycast import Scene
from model.data.synthetic.scenes_indoor import IndoorScene
from model.data.synthetic.scenes_outdoor import OutdoorScene
from model.data.synthetic.seeds import rng_stream
from model.data.synthetic.synthetic_pair import SyntheticPair


#: Bump when a change alters the pairs a seed produces (cache keys include it).
GENERATOR_VERSION = "1"



def rebuild_scene(pair: SyntheticPair) -> Scene:
    """The scene a pair was scanned in, rebuilt from its seed stream (``info["scene_key"]``);
    with ``info["P_world_source"]`` / ``["P_world_target"]`` it allows exact checks and
    pictures."""
    key = pair.info["scene_key"]
    if pair.profile == "indoor":
        return IndoorScene.random(rng_stream(*key))
    return OutdoorScene.random(rng_stream(*key))


def make_pair(profile: str, seed: int, **options: Any) -> SyntheticPair:
    """``make_indoor_pair`` or ``make_outdoor_pair`` by profile name."""
    if profile == "indoor":
        return make_indoor_pair(seed, **options)
    if profile == "outdoor":
        return make_outdoor_pair(seed, **options)
    raise ValueError(f"unknown profile {profile!r}; expected 'indoor' or 'outdoor'")
