"""The local frame: shifting both clouds by one vector (up to 1e6 m) leaves the pose as it was."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from model.geometry.metrics import rotation_error_deg
from model.geometry.preprocess import prepare_cloud, prepare_pair, voxel_downsample
from model.geometry.transforms import make_transform
from model.registration import Pipeline
from model.registration.frames import SHARED_FRAME_RADIUS_M, local_frame
from model.registration.pair_cache import PairCache
from model.registration.solvers import get_solver
from tests.conftest import SHARED_DATA, load_pairs

from .engines import NoNetwork, load

PAIRS = load_pairs() if (SHARED_DATA / "pairs.json").exists() else []
needs_data = pytest.mark.skipif(not PAIRS, reason=f"real data not found at {SHARED_DATA}")


@functools.lru_cache(maxsize=None)
def clouds(pair_id: str) -> tuple[np.ndarray, np.ndarray]:
    """A dev pair as float64 (a caller's map-frame coordinates are float64 in process)."""
    src, tgt = load(next(p for p in PAIRS if p["id"] == pair_id))
    return src.astype(np.float64), tgt.astype(np.float64)


def local_pose(src: np.ndarray, tgt: np.ndarray, profile: str) -> np.ndarray:
    """prepare (local frame) -> FPFH -> ICP -> back to the caller's frames: the stages
    the frame touches, without the network or the verification."""
    pipe = Pipeline(profile)
    prepared = pipe.prepare(src, tgt)
    cache = PairCache(prepared.pair)
    cand = pipe.solve(
        prepared.pair,
        NoNetwork()(prepared.inputs.source_points, prepared.inputs.target_points),
        get_solver("fpfh"),
        cache,
    )
    T, refined = pipe.refine(prepared.pair, pipe.verify(cand, "fpfh"), cand, cache)
    assert refined
    return prepared.pair.from_local(T)


@functools.lru_cache(maxsize=None)
def reference(pair_id: str) -> np.ndarray:
    p = next(p for p in PAIRS if p["id"] == pair_id)
    return local_pose(*clouds(pair_id), p["profile"])


def apart(T1: np.ndarray, T2: np.ndarray, at: np.ndarray) -> tuple[float, float]:
    """(deg, m) between two poses: rotation, and displacement of the point ``at``."""
    d = np.linalg.norm((T1[:3, :3] - T2[:3, :3]) @ at + T1[:3, 3] - T2[:3, 3])
    return float(rotation_error_deg(T1[:3, :3], T2[:3, :3])), float(d)


@needs_data
@settings(max_examples=8, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(
    pair_id=st.sampled_from([p["id"] for p in PAIRS] or ["none"]),
    shift=st.tuples(*[st.floats(-1e6, 1e6, allow_nan=False)] * 3),
)
def test_shifting_both_clouds_by_up_to_1e6_m_changes_the_pose_by_under_0_05_deg_and_1_cm(pair_id, shift):
    src, tgt = clouds(pair_id)
    v = np.asarray(shift)
    p = next(p for p in PAIRS if p["id"] == pair_id)
    T0 = reference(pair_id)
    T = local_pose(src + v, tgt + v, p["profile"])
    # the same motion seen in the shifted frames: Trans(v) T0 Trans(-v)
    expected = make_transform(np.eye(3), v) @ T0 @ make_transform(np.eye(3), -v)
    deg, m = apart(T, expected, src.mean(axis=0) + v)
    assert deg < 0.05 and m < 0.01, (pair_id, shift, deg, m)


def test_the_local_frame_is_the_target_mean_shared_unless_the_source_is_far():
    rng = np.random.default_rng(0)
    tgt = rng.normal(size=(500, 3)) + [5e5, -3e5, 20.0]
    near = tgt + [3.0, 0.0, 0.0]
    f = local_frame(near, tgt)
    assert f.shared and np.allclose(f.target_origin, tgt.mean(axis=0), atol=1e-6)
    far = tgt - [5e5, -3e5, 0.0]  # a scan in its sensor frame against a map in world coordinates
    f = local_frame(far, tgt)
    assert not f.shared and np.linalg.norm(f.source_origin - f.target_origin) > SHARED_FRAME_RADIUS_M
    assert np.allclose(f.source_origin, far.mean(axis=0), atol=1e-6)


def test_invalid_rows_do_not_move_the_frame():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(400, 3)) + 1e4
    dirty = np.vstack([pts, [[np.nan, 0, 0], [0, 0, 0], [np.inf, 1, 1]]])
    assert np.allclose(local_frame(dirty, dirty).target_origin, pts.mean(axis=0))


def test_a_grid_anchored_at_the_frame_origin_moves_with_the_cloud():
    rng = np.random.default_rng(2)
    pts = rng.uniform(-3, 3, size=(20000, 3))
    v = np.array([987654.321, -123456.789, 4321.5])
    a, ka = voxel_downsample(pts, 0.05, origin=pts.mean(axis=0))
    b, kb = voxel_downsample(pts + v, 0.05, origin=(pts + v).mean(axis=0))
    assert np.array_equal(ka, kb)
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_without_a_frame_origin_preprocessing_is_what_training_always_saw():
    """The training pool calls prepare_pair / prepare_cloud without a frame: the grid at
    (0, 0, 0), float32 points, ``voxels`` the array itself."""
    rng = np.random.default_rng(3)
    pts = rng.uniform(-4, 4, size=(30000, 3))
    c = prepare_cloud(pts, "indoor")
    ref, _ = voxel_downsample(pts.astype(np.float32), 0.05)
    assert c.voxels is c.local_voxels and np.array_equal(c.voxels, ref)
    assert not c.frame_origin.any()
    pair = prepare_pair(pts, pts[::2], "indoor")
    assert np.array_equal(pair.source.voxels, ref) and not pair.target.frame_origin.any()


def test_poses_go_between_the_caller_local_and_canonical_frames_exactly():
    rng = np.random.default_rng(4)
    pts = rng.uniform(-4, 4, size=(5000, 3)) + [2e5, 1e5, 0]
    o = pts.mean(axis=0)
    pair = prepare_pair(pts, pts + 1.0, "indoor", frame_origins=(o, o + 1.0))
    T = make_transform(np.eye(3), [1.0, 2.0, 3.0])
    np.testing.assert_allclose(pair.from_local(pair.to_local(T)), T, atol=1e-9)
    T_can = pair.to_canonical(T)
    np.testing.assert_allclose(pair.from_local(pair.local_from_canonical(T_can)), T, atol=1e-6)


@needs_data
@pytest.mark.parametrize(
    "pair_id,shift", [("indoor-1-0", (1000.0, -700.0, 50.0)), ("outdoor-1-0", (-6.5e5, 9.2e5, 120.0))]
)
def test_the_whole_pipeline_with_the_shipped_model_answers_the_same_for_shifted_clouds(pair_id, shift):
    """``register`` end to end (survey, network, solver, verification, ICP): the same
    answer, pose or refusal, for the pair and for the pair moved far away."""
    from model.registration import RegistrationError, register

    from .engines import shipped_engine

    p = next(p for p in PAIRS if p["id"] == pair_id)
    src, tgt = clouds(pair_id)
    v = np.asarray(shift)
    engine = shipped_engine(p["profile"])
    answers = []
    for a, b in ((src, tgt), (src + v, tgt + v)):
        try:
            answers.append(register(a, b, engine))
        except RegistrationError as exc:
            answers.append(exc.code)
    near, far = answers
    if isinstance(near, str) or isinstance(far, str):
        assert near == far  # the same refusal
        return
    assert near.profile == far.profile == p["profile"]  # inferred, and frame-independently
    expected = make_transform(np.eye(3), v) @ near.T_target_source @ make_transform(np.eye(3), -v)
    deg, m = apart(far.T_target_source, expected, src.mean(axis=0) + v)
    assert deg < 0.05 and m < 0.01, (deg, m)
    assert abs(far.fitness - near.fitness) < 1e-6
