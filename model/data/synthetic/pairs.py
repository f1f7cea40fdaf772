"""``make_pair``: one entry point for both profiles, drawing a sensor preset, a mount and a
scene type by seed; ``rebuild_scene`` for exact checks."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable

import numpy as np

from model.data.synthetic.pairs_indoor import make_indoor_pair
from model.data.synthetic.pairs_outdoor import make_outdoor_pair
from model.data.synthetic.pairs_tls import make_tls_pair
from model.data.synthetic.raycast import Scene
from model.data.synthetic.scene_types import SCENES, scene_type
from model.data.synthetic.seeds import rng_stream
from model.data.synthetic.sensors import SENSORS, SPLITS, SensorPreset
from model.data.synthetic.synthetic_pair import SyntheticPair
from model.data.synthetic.trajectories import MOUNTS
from model.geometry.transforms import rotation_angle_deg

#: Bump when a change alters the pairs a seed produces (cache keys include it).
GENERATOR_VERSION = "3"

_DRAW_STREAM = 7  # rng_stream(seed, 7): the preset, scene type, mount and jitter draws


def _choose(rng: np.random.Generator, names: list[str]) -> str:
    return names[int(rng.integers(len(names)))]


def _preset(
    profile: str,
    split: str | None,
    sensor: str | None,
    exclude_scenes: set[str],
    rng: np.random.Generator,
    scene: str | None = None,
) -> SensorPreset:
    if split is not None and split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {SPLITS}")
    if sensor is not None:
        if sensor not in SENSORS:
            raise ValueError(f"unknown sensor {sensor!r}; known: {list(SENSORS)}")
        p = SENSORS[sensor]
        if p.profile != profile:
            raise ValueError(f"sensor {sensor!r} is {p.profile}, not {profile}")
        if split is not None and p.split != split:
            raise ValueError(f"sensor {sensor!r} is in the {p.split} split, not {split}")
        return p
    names = [
        p.name
        for p in SENSORS.values()
        if p.profile == profile
        and p.split == (split or "train")
        and set(p.scenes) - exclude_scenes
        and (scene is None or scene in p.scenes)
    ]
    if not names:
        what = f"scene {scene!r}" if scene is not None else f"a scene outside {sorted(exclude_scenes)}"
        raise ValueError(f"no {split or 'train'} {profile} sensor scans {what}")
    return SENSORS[_choose(rng, names)]


@dataclass(frozen=True)
class PairRecipe:
    """What ``make_pair`` draws for a seed before it scans anything."""

    preset: SensorPreset
    scene: str
    mount: str
    noise_scale: float
    frames: int


def draw_recipe(
    profile: str,
    seed: int,
    *,
    split: str | None = None,
    sensor: str | None = None,
    scene: str | None = None,
    mount: str | None = None,
    exclude_scenes: Iterable[str] = (),
) -> PairRecipe:
    """The sensor preset, scene type, mount and jitter of ``make_pair(profile, seed, ...)``
    (same arguments), cheaply: nothing is built or scanned. Raises ValueError as
    ``make_pair``."""
    if profile not in ("indoor", "outdoor"):
        raise ValueError(f"unknown profile {profile!r}; expected 'indoor' or 'outdoor'")
    excluded = set(exclude_scenes)
    unknown = excluded - set(SCENES)
    if unknown:
        raise ValueError(f"unknown scene types {sorted(unknown)}; known: {sorted(SCENES)}")
    rng = rng_stream(seed, _DRAW_STREAM)
    preset = _preset(profile, split, sensor, excluded, rng, scene)
    if scene is None:
        scene = _choose(rng, [s for s in preset.scenes if s not in excluded])
    else:
        scene_type(scene, profile)
        if scene not in preset.scenes:
            raise ValueError(f"sensor {preset.name!r} scans {preset.scenes}, not {scene!r}")
    if mount is None:
        mount = _choose(rng, list(preset.mounts))
    elif mount not in preset.mounts:
        raise ValueError(f"sensor {preset.name!r} has mounts {preset.mounts}, not {mount!r}")
    scale = float(rng.uniform(*preset.noise_scale))
    frames = int(rng.integers(preset.frames[0], preset.frames[1] + 1))
    return PairRecipe(preset, scene, mount, scale, frames)


def make_pair(
    profile: str,
    seed: int,
    *,
    split: str | None = None,
    sensor: str | None = None,
    scene: str | None = None,
    mount: str | None = None,
    exclude_scenes: Iterable[str] = (),
    **options: Any,
) -> SyntheticPair:
    """A synthetic pair of ``profile``, deterministic by ``seed``.

    Args:
        profile: ``indoor`` or ``outdoor``.
        split: which presets are drawn when ``sensor`` is None: ``train`` (default) or
            ``heldout``. With a named sensor it only checks that the sensor belongs to it.
        sensor: a name in ``SENSORS``; default drawn by seed.
        scene: a scene type in ``SCENES`` that the sensor scans; default drawn by seed
            among the sensor's scene types less ``exclude_scenes``.
        mount: one of the sensor's mounts; default drawn by seed.
        exclude_scenes: scene types never drawn (leave-one-scene-type-out training);
            sensors that scan only those are not drawn either.
        **options: passed to the pair maker (``make_indoor_pair``: min_overlap,
            max_overlap, ...; ``make_tls_pair``: min_overlap, max_overlap, min_distance,
            max_distance; ``make_outdoor_pair``: min_distance, max_distance,
            min_yaw_deg, max_yaw_deg, max_tilt_deg, min_overlap, ...), over the preset's
            defaults. A ``camera`` / ``lidar`` / ``scanner`` option replaces the preset's sensor
            model.

    Returns:
        The pair; ``info`` adds sensor, split, scene, mount, noise_scale, overlap, distance
        (m between the sensor origins), yaw_deg (heading change) and rotation_deg.

    Raises:
        ValueError: unknown profile, split, sensor, scene or mount, or one that does not
        fit the others.
    """
    r = draw_recipe(profile, seed, split=split, sensor=sensor, scene=scene, mount=mount, exclude_scenes=exclude_scenes)
    preset = r.preset
    opts = {**preset.options, **options}
    if preset.kind == "rgbd":
        opts.setdefault("camera", preset.scaled_sensor(r.noise_scale))
        opts.setdefault("frames_per_fragment", r.frames)
        pair = make_indoor_pair(seed, scene_type=r.scene, **opts)
    elif preset.kind == "lidar":
        opts.setdefault("lidar", preset.scaled_sensor(r.noise_scale))
        pair = make_outdoor_pair(seed, mount=MOUNTS[r.mount], scene_type=r.scene, **opts)
    elif preset.kind == "tls":
        opts.setdefault("scanner", preset.scaled_sensor(r.noise_scale))
        pair = make_tls_pair(seed, scene_type=r.scene, mount=MOUNTS[r.mount], **opts)
    else:
        raise ValueError(f"preset kind {preset.kind!r} has no pair maker")
    pair.info.update(
        {
            "sensor": preset.name,
            "split": preset.split,
            "scene": r.scene,
            "mount": r.mount,
            "noise_scale": r.noise_scale,
            "overlap": pair.overlap,
            "rotation_deg": float(rotation_angle_deg(pair.T_target_source[:3, :3])),
        }
    )
    return pair


def rebuild_scene(pair: SyntheticPair) -> Scene:
    """The scene a pair was scanned in, rebuilt from its seed stream (``info["scene_key"]``)
    and scene type (``info["scene"]``, default the profile's first); with
    ``info["P_world_source"]`` / ``["P_world_target"]`` it allows exact checks and pictures."""
    key = pair.info["scene_key"]
    name = pair.info.get("scene", "room" if pair.profile == "indoor" else "street")
    return scene_type(name, pair.profile).build(rng_stream(*key))
