"""Sensor presets, mounts and scene-type draws of the synthetic generator: every preset
makes a pair whose ground truth an oracle confirms, LiDAR fields of view and hand-held
tilts hold, and the heldout split never leaks into training draws."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest

from model.data.synthetic import (
    MOUNTS,
    SCENES,
    SENSORS,
    SPLITS,
    Scene,
    SpinningLidar,
    SyntheticPair,
    box,
    draw_recipe,
    make_pair,
    overlap_ratio,
    plane,
    rebuild_scene,
)
from model.data.synthetic.sensors import SensorPreset, _by_name
from model.geometry.transforms import invert_transform, is_rigid, transform_points


@functools.lru_cache(maxsize=None)
def _pair(name: str, seed: int = 0, **options) -> SyntheticPair:
    return make_pair(SENSORS[name].profile, seed, sensor=name, **options)


def _surface_error(pair: SyntheticPair, T: np.ndarray, n: int = 3000) -> tuple[float, float, float]:
    """Oracle: map source points by T into the target frame, then into the rebuilt scene's
    world, and cast rays at them from the target sensor. Returns (share of points whose
    ray hits the scene within 5 cm of them, median |hit distance - point distance| over
    those, their median distance from the target sensor). A right T puts most of the
    overlap on the surfaces the target sensor sees."""
    scene = rebuild_scene(pair)
    P_t = np.asarray(pair.info["P_world_target"])
    src = pair.source[:: max(1, len(pair.source) // n)].astype(np.float64)
    x = transform_points(P_t @ T, src)
    o = P_t[:3, 3]
    v = x - o
    dist = np.linalg.norm(v, axis=1)
    hits = scene.caster.cast(o[None], v / dist[:, None], np.array([0]), np.array([len(v)]), np.random.default_rng(0))
    err = np.abs(hits.t - dist)
    on = np.isfinite(err) & (err < 0.05)
    if not on.any():
        return 0.0, np.inf, np.inf
    return float(on.mean()), float(np.median(err[on])), float(np.median(dist[on]))


def test_preset_names_are_unique_and_refer_to_known_mounts_and_scenes():
    assert len(SENSORS) == len(set(SENSORS)) >= 10
    for name, p in SENSORS.items():
        assert p.name == name and p.split in SPLITS and p.profile in ("indoor", "outdoor")
        assert p.mounts and all(m in MOUNTS for m in p.mounts)
        assert p.scenes and all(SCENES[s].profile == p.profile for s in p.scenes)
    for profile in ("indoor", "outdoor"):  # each profile has both splits
        assert {p.split for p in SENSORS.values() if p.profile == profile} == set(SPLITS)
    dup = SensorPreset("kinect", "indoor", "train", "rgbd", None, ("handheld",), ("room",))
    with pytest.raises(ValueError, match="duplicate"):
        _by_name((SENSORS["kinect"], dup))


def _noise_sigma(name: str, scale: float, depth: float) -> float:
    """The preset's noise (range noise; RGB-D: depth noise at ``depth``), times the pair's
    scale."""
    s = SENSORS[name].sensor
    return scale * (float(s.depth_sigma(depth)) if hasattr(s, "depth_sigma") else s.range_noise)


@pytest.mark.parametrize("name", list(SENSORS))
def test_every_preset_makes_a_pair_with_an_exact_rigid_ground_truth(name):
    p = _pair(name)
    assert p.info["sensor"] == name and p.info["split"] == SENSORS[name].split
    assert p.info["scene"] in SENSORS[name].scenes and p.info["mount"] in SENSORS[name].mounts
    assert p.T_target_source.dtype == np.float64 and is_rigid(p.T_target_source)
    P_s, P_t = np.asarray(p.info["P_world_source"]), np.asarray(p.info["P_world_target"])
    np.testing.assert_allclose(p.T_target_source, invert_transform(P_t) @ P_s, atol=1e-12)
    for cloud in (p.source, p.target):
        assert cloud.dtype == np.float32 and len(cloud) > 5000 and np.isfinite(cloud).all()
    assert p.overlap == overlap_ratio(p.source, p.target, p.T_target_source, p.profile)
    assert p.info["overlap"] == p.overlap
    # the oracle: under T the source lies on the surfaces the target sensor sees (up to
    # the source's own noise: the median |N(0, sigma)| is 0.67 sigma), and a transform
    # 2 deg (about a horizontal axis: yaw alone keeps ground points on flat ground) and
    # 10 cm off does not
    share, median, depth = _surface_error(p, p.T_target_source)
    assert share > 0.25 and median < 0.005 + _noise_sigma(name, p.info["noise_scale"], depth)
    W = np.eye(4)
    a = np.radians(2.0)
    W[:3, :3] = [[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]]
    W[:3, 3] = [0.1, 0.0, 0.1]
    wrong_share, _, _ = _surface_error(p, p.T_target_source @ W)
    assert wrong_share < 0.6 * share


LIDARS = [n for n, p in SENSORS.items() if isinstance(p.sensor, SpinningLidar)]


@pytest.mark.parametrize("name", LIDARS)
def test_lidar_points_span_exactly_the_elevation_range(name):
    """Noise is along the ray, so each point's elevation in the sensor frame is one of the
    preset's beam elevations; together they span the preset's vertical field."""
    el_table = np.asarray(SENSORS[name].sensor.elevations_deg)
    p = _pair(name)
    for cloud in (p.source, p.target):
        c = cloud.astype(np.float64)
        el = np.degrees(np.arctan2(c[:, 2], np.hypot(c[:, 0], c[:, 1])))
        assert el.max() <= el_table.max() + 1e-3 and el.min() >= el_table.min() - 1e-3
        assert el.max() - el.min() > 0.8 * (el_table.max() - el_table.min())
        nearest = np.abs(el[:, None] - el_table[None, :]).min(axis=1)
        assert np.percentile(nearest, 99) < 1e-3


def _tilt_deg(P: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(np.asarray(P)[2, 2], -1.0, 1.0))))


def test_handheld_tilt_really_tilts_and_a_car_stays_level():
    hand = [make_pair("outdoor", s, sensor="os1-64", mount="handheld") for s in range(3)]
    tilts = [_tilt_deg(p.info[k]) for p in hand for k in ("P_world_source", "P_world_target")]
    assert max(tilts) > 5.0 and max(tilts) <= MOUNTS["handheld"].max_tilt_deg + 1e-6
    assert tilts == pytest.approx([t for p in hand for t in p.info["tilt_deg"]])
    # the tilt shows in the points: the ground (lowest decile) is not level in the sensor frame
    p = hand[int(np.argmax([max(q.info["tilt_deg"]) for q in hand]))]
    k = int(np.argmax(p.info["tilt_deg"]))
    cloud = (p.source, p.target)[k].astype(np.float64)
    R_ws = np.asarray(p.info[("P_world_source", "P_world_target")[k]])[:3, :3]
    up_in_sensor = R_ws.T @ np.array([0.0, 0.0, 1.0])
    assert np.degrees(np.arccos(up_in_sensor[2])) > 5.0
    low = cloud[cloud @ up_in_sensor < np.percentile(cloud @ up_in_sensor, 10)]
    # the lowest points in world terms are not the lowest in sensor z
    assert np.std(low[:, 2]) > np.std(low @ up_in_sensor)
    car = make_pair("outdoor", 0, sensor="hdl64", mount="car")
    assert max(car.info["tilt_deg"]) < MOUNTS["car"].max_tilt_deg + 2.0


def test_handheld_yaw_and_distance_options():
    p = make_pair(
        "outdoor",
        1,
        sensor="hdl64",
        mount="handheld",
        min_distance=8.0,
        max_distance=12.0,
        min_yaw_deg=90.0,
        max_yaw_deg=120.0,
    )
    assert 8.0 <= p.info["distance"] <= 12.0 and 90.0 <= abs(p.info["yaw_deg"]) <= 120.0
    assert 8.0 <= np.linalg.norm(p.T_target_source[:3, 3]) <= 12.0


def test_os0_handheld_preset_defaults():
    p = _pair("ouster-os0-128-handheld", 1)
    assert 3.0 <= p.info["distance"] <= 14.0 and 20.0 <= abs(p.info["yaw_deg"]) <= 170.0
    assert max(p.info["tilt_deg"]) <= 30.0 + 1e-6


@pytest.mark.parametrize("profile", ["indoor", "outdoor"])
def test_deterministic_by_seed(profile):
    a, b = make_pair(profile, 5), make_pair(profile, 5)
    assert a.info["sensor"] == b.info["sensor"] and a.info["scene"] == b.info["scene"]
    assert a.source.tobytes() == b.source.tobytes() and a.target.tobytes() == b.target.tobytes()
    assert a.T_target_source.tobytes() == b.T_target_source.tobytes()
    r = draw_recipe(profile, 5)
    assert (r.preset.name, r.scene, r.mount) == (a.info["sensor"], a.info["scene"], a.info["mount"])


@pytest.mark.parametrize("profile", ["indoor", "outdoor"])
def test_heldout_presets_are_never_drawn_for_training(profile):
    train = {r.preset.name for r in (draw_recipe(profile, s) for s in range(400))}
    assert train == {n for n, p in SENSORS.items() if p.profile == profile and p.split == "train"}
    held = {draw_recipe(profile, s, split="heldout").preset.name for s in range(400)}
    assert held == {n for n, p in SENSORS.items() if p.profile == profile and p.split == "heldout"}
    assert {draw_recipe(profile, s, split="train").preset.name for s in range(50)} <= train


def test_named_sensors_must_fit_profile_split_scene_and_mount():
    with pytest.raises(ValueError, match="heldout"):
        make_pair("outdoor", 0, split="train", sensor="vlp16")
    with pytest.raises(ValueError, match="outdoor"):
        make_pair("indoor", 0, sensor="hdl64")
    with pytest.raises(ValueError, match="unknown sensor"):
        make_pair("indoor", 0, sensor="kinect-v9")
    with pytest.raises(ValueError, match="mounts"):
        draw_recipe("outdoor", 0, sensor="hdl32", mount="handheld")
    with pytest.raises(ValueError, match="split"):
        draw_recipe("outdoor", 0, split="validation")
    with pytest.raises(ValueError, match="unknown scene"):
        draw_recipe("outdoor", 0, exclude_scenes=["moon"])
    with pytest.raises(ValueError):
        draw_recipe("outdoor", 0, scene="room")


SCENE_SENSOR = {
    "room": "kinect",
    "office": "structure-sensor",
    "hall": "tls",
    "street": "hdl32",
    "suburb": "pandar40",
    "park": "os1-64",
}


@pytest.mark.parametrize("scene", list(SCENES))
def test_every_scene_type_makes_a_pair_on_its_surfaces(scene):
    assert set(SCENE_SENSOR) == set(SCENES)
    p = make_pair(SCENES[scene].profile, 3, sensor=SCENE_SENSOR[scene], scene=scene)
    assert p.info["scene"] == scene and is_rigid(p.T_target_source)
    share, median, _ = _surface_error(p, p.T_target_source)
    assert share > 0.25 and median < 0.03
    assert type(rebuild_scene(p)) is type(SCENES[scene].build(np.random.default_rng(0)))


def test_scene_types_differ_in_content():
    """Primitive counts and extents differ between the scene types of a profile."""
    rng = np.random.default_rng
    size = {s: [len(SCENES[s].build(rng(i)).primitives) for i in range(3)] for s in SCENES}
    assert np.mean(size["office"]) > np.mean(size["room"])
    room = [SCENES["room"].build(rng(i)).room for i in range(3)]
    hall = [SCENES["hall"].build(rng(i)).room for i in range(3)]
    assert max(r[0] for r in room) <= 8.0 < min(h[0] for h in hall)
    park = SCENES["park"].build(rng(0))
    assert park.open_ground and not SCENES["street"].build(rng(0)).open_ground


def test_exclude_scenes_leaves_a_scene_type_out():
    for profile, left_out in (("indoor", "office"), ("indoor", "hall"), ("outdoor", "park")):
        drawn = [draw_recipe(profile, s, exclude_scenes=[left_out]) for s in range(300)]
        assert all(r.scene != left_out for r in drawn)
        assert {r.scene for r in drawn} == {n for n, t in SCENES.items() if t.profile == profile} - {left_out}
    # the TLS still scans offices when halls are left out; with both gone it is never drawn
    assert any(r.preset.name == "tls" for r in (draw_recipe("indoor", s, exclude_scenes=["hall"]) for s in range(100)))
    assert all(
        r.preset.name != "tls"
        for r in (draw_recipe("indoor", s, exclude_scenes=["hall", "office"]) for s in range(100))
    )


def test_tls_stations_elevation_field_and_level():
    p = _pair("tls", 2)
    assert 3.0 <= p.info["distance"] <= 12.0 and p.info["scene"] in ("hall", "office")
    for cloud, key in ((p.source, "P_world_source"), (p.target, "P_world_target")):
        c = cloud.astype(np.float64)
        el = np.degrees(np.arctan2(c[:, 2], np.hypot(c[:, 0], c[:, 1])))
        assert el.min() >= -60.5 and el.max() > 60.0  # the tripod's blind cone; up to the ceiling
        assert _tilt_deg(p.info[key]) < 0.1  # levelled: z up
        h = np.asarray(p.info[key])[2, 3]
        assert MOUNTS["tripod"].height[0] <= h <= MOUNTS["tripod"].height[1]


@pytest.mark.parametrize("name", ["tls", "realsense-d435"])
def test_indoor_overlap_option_down_to_a_quarter(name):
    p = make_pair("indoor", 4, sensor=name, min_overlap=0.25, max_overlap=0.45)
    assert 0.25 <= p.overlap <= 0.45


@pytest.mark.parametrize("name", ["livox-rosette", "livox-random"])
def test_livox_points_fill_a_forward_circular_field(name):
    lv = SENSORS[name].sensor
    p = _pair(name, 2)
    for cloud in (p.source, p.target):
        c = cloud.astype(np.float64)
        off_axis = np.degrees(np.arccos(np.clip(c[:, 0] / np.linalg.norm(c, axis=1), -1, 1)))
        assert off_axis.max() <= lv.fov_deg / 2 + 1e-3 and np.percentile(off_axis, 99) > 0.8 * lv.fov_deg / 2
        around = np.degrees(np.arctan2(c[:, 2], c[:, 1]))  # every direction around the axis is covered
        assert np.histogram(around, bins=12, range=(-180, 180))[0].min() > 0
    assert abs(p.info["yaw_deg"]) <= 30.0
    # the integration time sets the ray count: no more points than rate x longest time
    assert len(p.source) <= lv.rate_hz * lv.integration_s[1]


def test_livox_rosette_is_non_repetitive():
    """Longer integration covers more of the field: the share of occupied 1-deg cells grows."""
    lv = SENSORS["livox-rosette"].sensor
    rng = np.random.default_rng(0)
    cover = []
    for seconds in (0.05, 0.2, 0.5):
        a = np.degrees(lv.pattern_angles(rng, int(lv.rate_hz * seconds)))
        cover.append(len(np.unique(np.floor(a).astype(int), axis=0)))
    assert cover[0] < cover[1] < cover[2]


def test_tof_camera_flying_pixels_lie_between_surfaces_at_depth_edges():
    """A box 1 m in front of a wall 3 m away: the time-of-flight preset (noise off) returns
    points between the two depths, only near the box's silhouette; without flying pixels
    there are none; and with no projector no shadow band appears beside the box."""
    tof = dataclasses.replace(SENSORS["azure-kinect-nfov"].sensor, noise_a=0.0, noise_c=0.0, dropout=0.0, pixel_step=4)
    scene = Scene([plane((0, 0, 3.0), (0, 0, -1)), box((0, 0, 1.0), (0.6, 0.6, 0.05))])
    rngs = [np.random.default_rng(i) for i in range(2)]
    pts = np.concatenate([tof.scan(scene, np.eye(4), r) for r in rngs])
    between = (pts[:, 2] > 1.05) & (pts[:, 2] < 2.95)
    assert between.sum() > 20
    # on rays through the box's edge: |x| or |y| near the silhouette at 0.3 m / 1 m
    xy = np.abs(pts[between, :2] / pts[between, 2:3] * 1.0)
    assert np.all(np.abs(np.max(xy, axis=1) - 0.3) < 0.05)
    none = dataclasses.replace(tof, flying_pixels=0.0)
    clean = np.concatenate([none.scan(scene, np.eye(4), np.random.default_rng(i)) for i in range(2)])
    assert not np.any((clean[:, 2] > 1.05) & (clean[:, 2] < 2.95))
    # no shadow: the wall is seen right up to the box's silhouette on both sides
    wall = clean[clean[:, 2] > 2.9]
    u = wall[:, 0] / wall[:, 2]
    rows = np.abs(wall[:, 1] / wall[:, 2]) < 0.05
    assert u[rows & (u > 0)].min() < 0.3 * 1.05 and (-u[rows & (u < 0)]).min() < 0.3 * 1.05


def test_tof_noise_grows_linearly_with_depth():
    tof = dataclasses.replace(SENSORS["azure-kinect-nfov"].sensor, dropout=0.0, flying_pixels=0.0)
    for z0 in (1.0, 3.0):
        scene = Scene([plane((0, 0, z0), (0, 0, -1))])
        pts = np.concatenate([tof.scan(scene, np.eye(4), np.random.default_rng(i)) for i in range(3)])
        assert abs(np.std(pts[:, 2] - z0) / tof.depth_sigma(z0) - 1.0) < 0.1
    assert tof.depth_sigma(3.0) - tof.depth_sigma(2.0) == pytest.approx(tof.depth_sigma(2.0) - tof.depth_sigma(1.0))


def test_a_named_scene_draws_among_the_sensors_that_scan_it():
    """make_pair(scene=...) without a sensor picks one that scans that scene type
    (the TLS for halls), for every seed."""
    from model.data.synthetic import SENSORS, draw_recipe

    for seed in range(12):
        r = draw_recipe("indoor", seed, scene="hall")
        assert r.scene == "hall" and "hall" in SENSORS[r.preset.name].scenes
    assert {draw_recipe("indoor", s, scene="office").preset.name for s in range(40)} >= {"tls", "kinect"}
