"""Synthetic pair generator: determinism, contracts, exact ground truth, sensor models."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from scipy.spatial import cKDTree

from model.data.synthetic import (
    HDL64E_ELEVATIONS_DEG,
    DepthCamera,
    Scene,
    SpinningLidar,
    SyntheticPair,
    box,
    make_indoor_pair,
    make_pair,
    overlap_ratio,
    plane,
    rebuild_scene,
)
from model.geometry.transforms import invert_transform, is_rigid, rotation_angle_deg, transform_points

PROFILES = ("indoor", "outdoor")
#: the presets of the original generator: Kinect fragments of a room, HDL-64E on a car in a street
LEGACY = {
    "indoor": {"sensor": "kinect", "scene": "room"},
    "outdoor": {"sensor": "hdl64", "mount": "car", "scene": "street"},
}
NOISE_FREE = {
    "indoor": {"camera": DepthCamera(noise_a=0.0, noise_b=0.0)},
    "outdoor": {"lidar": SpinningLidar(range_noise=0.0)},
}


@functools.lru_cache(maxsize=None)
def _pair(profile: str, seed: int, noise_free: bool = False, **options) -> SyntheticPair:
    extra = NOISE_FREE[profile] if noise_free else {}
    return make_pair(profile, seed, **LEGACY[profile], **extra, **options)


def _nn(pair: SyntheticPair, T: np.ndarray | None = None) -> np.ndarray:
    """Distance of each source point, mapped by T (default: the ground truth), to its
    nearest target point."""
    T = pair.T_target_source if T is None else T
    d, _ = cKDTree(pair.target).query(transform_points(T, pair.source.astype(np.float64)))
    return d


@pytest.mark.parametrize("profile", PROFILES)
def test_deterministic_by_seed(profile):
    a = _pair(profile, 0)
    b = make_pair(profile, 0, **LEGACY[profile])
    assert a.source.tobytes() == b.source.tobytes()
    assert a.target.tobytes() == b.target.tobytes()
    assert a.T_target_source.tobytes() == b.T_target_source.tobytes()
    assert a.overlap == b.overlap


@pytest.mark.parametrize("profile", PROFILES)
def test_different_seeds_differ(profile):
    a, b = _pair(profile, 0), _pair(profile, 1)
    assert a.source.shape != b.source.shape or not np.array_equal(a.source, b.source)
    assert not np.allclose(a.T_target_source, b.T_target_source)


@pytest.mark.parametrize("profile", PROFILES)
def test_shapes_dtypes_finite(profile):
    p = _pair(profile, 0)
    assert p.profile == profile and p.seed == 0
    for cloud in (p.source, p.target):
        assert cloud.dtype == np.float32 and cloud.ndim == 2 and cloud.shape[1] == 3
        assert cloud.flags.c_contiguous and np.isfinite(cloud).all()
    assert p.T_target_source.dtype == np.float64 and is_rigid(p.T_target_source)
    assert isinstance(p.overlap, float) and 0.0 <= p.overlap <= 1.0
    np.testing.assert_array_equal(p.source_origin, np.zeros(3))
    np.testing.assert_array_equal(p.target_origin, np.zeros(3))
    if profile == "indoor":  # fragments, returned voxel-downsampled at 1.5 cm
        assert 5_000 < len(p.source) < 200_000 and 5_000 < len(p.target) < 200_000
    else:  # raw HDL-64E sweeps
        assert 60_000 < len(p.source) < 131_000 and 60_000 < len(p.target) < 131_000


@pytest.mark.parametrize("profile", PROFILES)
def test_no_points_at_the_origin(profile):
    p = _pair(profile, 0)
    for cloud in (p.source, p.target):
        r = np.linalg.norm(cloud, axis=1)
        # outdoor: the LiDAR's minimum range; indoor: the union of 50 frames may pass
        # near the first camera's centre, but never onto it
        assert r.min() > (0.9 if profile == "outdoor" else 1e-3)


@pytest.mark.parametrize("profile", PROFILES)
def test_ground_truth_aligns_the_overlap(profile):
    """With noise: after T_target_source, the overlapping part of the source lies on the
    target surface (median NN distance of a few mm indoor, a few cm outdoor), and a
    slightly wrong transform is clearly worse."""
    p = _pair(profile, 0)
    loose, tight = (0.10, 0.02) if profile == "indoor" else (0.5, 0.15)
    d = _nn(p)
    part = d < loose
    assert part.mean() > 0.5 * p.overlap
    assert np.median(d[part]) < tight
    # 3 degrees about the vertical through the source centroid (camera y indoor, LiDAR z
    # outdoor): the overlap part drifts off the surface. NN distances to sampled clouds
    # saturate at the sample spacing (about 1 cm indoor, 10 cm outdoor), hence 1.5x.
    c = p.source.mean(axis=0).astype(np.float64)
    a = np.radians(3.0)
    ca, sa = np.cos(a), np.sin(a)
    R = (
        np.array([[ca, 0, sa], [0, 1, 0], [-sa, 0, ca]])
        if profile == "indoor"
        else np.array([[ca, -sa, 0], [sa, ca, 0], [0, 0, 1.0]])
    )
    W = np.eye(4)
    W[:3, :3], W[:3, 3] = R, c - R @ c
    d_wrong = _nn(p, p.T_target_source @ W)
    assert np.median(d_wrong[part]) > 1.5 * np.median(d[part])


@pytest.mark.parametrize("profile", PROFILES)
def test_ground_truth_is_exact(profile):
    """Noise-free sensors: every source point mapped by T_target_source into the target
    frame lies exactly where a ray from the target sensor meets the scene (for the
    points the target sensor can see), to float32 precision."""
    p = _pair(profile, 2, noise_free=True)
    scene = rebuild_scene(p)
    P_t = np.asarray(p.info["P_world_target"])
    x = transform_points(P_t @ p.T_target_source, p.source.astype(np.float64))  # world
    if profile == "indoor":  # voxel centroids sit on planes but inside corners: subsample
        x = x[:: max(1, len(x) // 20_000)]
    o = P_t[:3, 3]
    v = x - o
    dist = np.linalg.norm(v, axis=1)
    hits = scene.caster.cast(o[None], v / dist[:, None], np.array([0]), np.array([len(v)]), np.random.default_rng(0))
    err = np.abs(hits.t - dist)
    visible = np.isfinite(err) & (err < 0.05)
    assert visible.mean() > 0.3
    # float32 coordinates: ~1e-7 m relative; indoor voxel centroids at edges and corners
    # sit off the surface (a 1 cm error in T fails both checks)
    assert np.median(err[visible]) < 1e-5
    assert np.mean(err[visible] < 1e-4) > 0.9


def test_indoor_overlap_in_requested_range():
    for seed in (3, 4):
        p = _pair("indoor", seed, min_overlap=0.3, max_overlap=0.45)
        assert 0.3 <= p.overlap <= 0.45
        assert p.overlap == overlap_ratio(p.source, p.target, p.T_target_source, "indoor")


def test_indoor_default_overlaps_span_the_range():
    ov = [_pair("indoor", s).overlap for s in range(3)]
    assert all(0.1 <= o <= 0.9 for o in ov)


def test_outdoor_poses_along_the_road_mostly_yaw():
    for seed in range(3):
        p = _pair("outdoor", seed)
        T = p.T_target_source
        assert 0.5 <= np.linalg.norm(T[:3, 3]) <= 15.0
        tilt = np.degrees(np.arccos(np.clip(T[2, 2], -1, 1)))  # angle between the z axes
        assert tilt < 1.5
        assert rotation_angle_deg(T[:3, :3]) <= 20.5
        # the motion is mostly horizontal (along the road), in the sensor's x-y plane
        assert abs(T[2, 3]) < 0.1 * np.linalg.norm(T[:3, 3]) + 0.05
        assert p.overlap == overlap_ratio(p.source, p.target, T, "outdoor")


def test_indoor_depth_range_of_one_frame():
    p = _pair("indoor", 0)
    scene = rebuild_scene(p)
    cam = DepthCamera()
    pts = cam.scan(scene, np.asarray(p.info["P_world_source"]), np.random.default_rng(0))
    assert len(pts) > 1000
    assert pts[:, 2].min() >= cam.min_depth and pts[:, 2].max() <= cam.max_depth
    assert np.linalg.norm(pts, axis=1).min() >= cam.min_depth
    # a fragment spans the range, seen from cameras that moved a few decimetres
    r = np.linalg.norm(p.source, axis=1)
    assert np.percentile(r, 1) > 0.3 and np.percentile(r, 99) < 4.8


def _rings(cloud: np.ndarray) -> np.ndarray:
    """Elevation clusters (deg) of a cloud: sorted elevations split at gaps > 0.1 deg."""
    el = np.sort(np.degrees(np.arctan2(cloud[:, 2], np.hypot(cloud[:, 0], cloud[:, 1]))))
    cuts = np.flatnonzero(np.diff(el) > 0.1)
    return np.array([np.median(g) for g in np.split(el, cuts + 1)])


def test_lidar_rings_in_the_pair():
    p = _pair("outdoor", 0)
    for cloud in (p.source, p.target):
        rings = _rings(cloud)
        assert rings.min() > -24.85 and rings.max() < 2.05
        assert len(rings) == 64  # 64 distinct elevation rings
        np.testing.assert_allclose(rings, np.sort(HDL64E_ELEVATIONS_DEG), atol=0.01)


def test_lidar_ground_rings_and_ego_shadow():
    """Flat ground only: ring k lies at radius h / tan(-elevation_k); the ego vehicle
    hides the lowest rings ahead and behind, not beside the car."""
    lidar = SpinningLidar(dropout=0.0, range_noise=0.0)
    h = 1.73
    pose = np.eye(4)
    pose[2, 3] = h
    scan = lidar.scan(Scene([plane((0, 0, 0), (0, 0, 1), reflectivity=0.5)]), pose, np.random.default_rng(0))
    assert set(np.unique(scan.ring)) <= set(range(64))
    r = np.hypot(scan.points[:, 0], scan.points[:, 1])
    np.testing.assert_allclose(scan.points[:, 2], -h, atol=1e-9)
    el = HDL64E_ELEVATIONS_DEG
    for k in np.flatnonzero(el < -3.0):
        rk = r[scan.ring == k]
        assert len(rk) > (500 if el[k] > -21.0 else 50)
        np.testing.assert_allclose(rk, h / np.tan(np.radians(-el[k])), rtol=1e-6)
    beside = np.abs(scan.points[:, 1]) > 3 * np.abs(scan.points[:, 0])
    ahead = np.abs(scan.points[:, 0]) > 3 * np.abs(scan.points[:, 1])
    assert 3.7 < r[beside].min() < 3.8  # the lowest ring, 1.73 / tan(24.8 deg)
    assert r[ahead].min() > 4.1  # the roof hides the lowest rings ahead and behind


def test_depth_noise_grows_with_depth():
    cam = DepthCamera(dropout=0.0)
    for z0 in (1.0, 3.0):
        scene = Scene([plane((0, 0, z0), (0, 0, -1))])  # a wall facing the camera
        pts = np.concatenate([cam.scan(scene, np.eye(4), np.random.default_rng(i)) for i in range(3)])
        assert abs(np.std(pts[:, 2] - z0) / cam.depth_sigma(z0) - 1.0) < 0.1


def test_projector_shadow_matches_3d_visibility():
    """Pixels the camera sees but the IR projector (7.5 cm to the right) cannot are
    missing, and only those: compare with rays cast from the projector."""
    scene = Scene([plane((0, 0, 2.0), (0, 0, -1)), box((0, 0, 1.0), (0.4, 0.4, 0.1))])
    kw = dict(pixel_step=2, dropout=0.0, noise_a=0.0, noise_b=0.0, grazing_deg=(89.9, 90.0))
    with_shadow = DepthCamera(**kw).scan(scene, np.eye(4), np.random.default_rng(0))
    without = DepthCamera(baseline=0.0, **kw).scan(scene, np.eye(4), np.random.default_rng(0))
    d, _ = cKDTree(with_shadow).query(without)
    missing = d > 1e-9
    assert missing.sum() > 200
    assert np.all(without[missing, 0] < 0)  # the shadow band lies left of the box
    projector = np.array([DepthCamera.baseline, 0.0, 0.0])
    v = without - projector
    dist = np.linalg.norm(v, axis=1)
    hits = scene.caster.cast(
        projector[None], v / dist[:, None], np.array([0]), np.array([len(v)]), np.random.default_rng(0)
    )
    blocked = hits.t < dist - 1e-3
    assert np.mean(blocked == missing) > 0.99


def test_make_pair_rejects_unknown_profile():
    with pytest.raises(ValueError):
        make_pair("underwater", 0)
    with pytest.raises(ValueError):
        make_indoor_pair(0, min_overlap=0.8, max_overlap=0.2)


def test_ground_truth_from_the_sensor_poses():
    for profile in PROFILES:
        p = _pair(profile, 0)
        P_s, P_t = np.asarray(p.info["P_world_source"]), np.asarray(p.info["P_world_target"])
        np.testing.assert_allclose(p.T_target_source, invert_transform(P_t) @ P_s, atol=1e-12)
