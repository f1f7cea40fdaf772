"""The pipeline end to end: real pairs with oracle and shipped networks, its refusals,
and the descriptors it computes only for models that take them."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

import model.registration.pipeline as pipeline_module
from model.engine.contract import EngineOutput
from model.geometry.metrics import rotation_error_deg, translation_error_m
from model.geometry.profiles import PROFILES
from model.geometry.transforms import compose, invert_transform, make_transform, random_rotation, transform_points
from model.registration import (
    AmbiguousPoseError,
    InvalidOptionError,
    InvalidPointsError,
    LowFitnessError,
    NonFiniteOutputError,
    NoOverlapError,
    NotEnoughPointsError,
    Options,
    Pipeline,
    register,
)
from model.registration.acceptance import poses_apart
from model.registration.config import RegistrationConfig, VerificationConfig
from model.registration.worker_pool import submitter

from .engines import NoNetwork, OracleEngine, by_id, load, shipped_engine

#: the verification only reports its confidence, never refuses
REPORT_ONLY = RegistrationConfig(verification=VerificationConfig(refuse=False))


def moved_pair(pair: dict, rng: np.random.Generator, scale: float = 2.0):
    src, tgt = load(pair)
    M = make_transform(random_rotation(rng), rng.normal(size=3) * scale)
    return transform_points(M, src).astype(np.float32), tgt, compose(pair["T"], invert_transform(M))


@pytest.mark.parametrize("idx", range(7))
def test_oracle_features_register_every_real_pair_with_every_network_solver(real_pairs, idx):
    pair = real_pairs[idx]
    prof = PROFILES[pair["profile"]]
    rng = np.random.default_rng(idx)
    src, tgt, T_gt = moved_pair(pair, rng)
    engine = OracleEngine.for_pair(src, tgt, T_gt, prof, rng)
    for solver in ("regression", "correspondence", "auto"):
        res = register(src, tgt, engine, prof, solver=solver, refine_pose=True)
        re, te = rotation_error_deg(res.T_target_source, T_gt), translation_error_m(res.T_target_source, T_gt)
        assert re < prof.max_re_deg / 3 and te < prof.max_te_m / 3, (solver, re, te)
        assert res.fitness > 0.3 and res.refined and res.solver == solver
        assert set(res.timings_ms) >= {"preprocess", "inference", "solve", "refine", "score", "total"}
        assert "fitness=" in repr(res)
        R = res.T_target_source[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)  # a rotation, exactly


def test_an_unknown_solver_or_profile_fails_before_any_work():
    never = lambda *a: pytest.fail("the engine ran")  # noqa: E731
    with pytest.raises(InvalidOptionError, match="unknown solver") as exc:
        register(np.zeros((10, 3)), np.zeros((10, 3)), never, "indoor", solver="magic")
    assert exc.value.field == "solver" and exc.value.code == "invalid_choice" and isinstance(exc.value, ValueError)
    with pytest.raises(InvalidOptionError, match="unknown profile") as exc:
        register(np.zeros((10, 3)), np.zeros((10, 3)), never, "underwater")
    assert exc.value.field == "profile"


def test_bad_clouds_are_named_source_before_target():
    rng = np.random.default_rng(0)
    good = rng.uniform(0, 3, (5000, 3)).astype(np.float32)
    pipe = Pipeline("indoor")
    with pytest.raises(NotEnoughPointsError, match="^target: ") as exc:
        pipe.prepare(good, good[:10], fields=("source.data", "target.data"))
    assert exc.value.field == "target.data" and exc.value.code == "too_few_points"
    with ThreadPoolExecutor(1) as pool:
        with pytest.raises(NotEnoughPointsError, match="^source: "):  # both bad: the source is named
            pipe.prepare(good[:10], good[:5], submit=submitter(pool))
    with pytest.raises(InvalidPointsError, match="source: expected an \\(n, 3\\)") as exc:
        pipe.prepare(np.zeros((10, 2)), good)
    assert exc.value.code == "invalid_points"


def test_auto_keeps_the_better_candidate(real_pairs):
    """A regression head that answers identity on a moved pair loses to good features."""
    pair = by_id(real_pairs, "indoor-1-0")
    rng = np.random.default_rng(7)
    src, tgt = load(pair)
    M = make_transform(random_rotation(rng), [1.0, 0.5, 0.0])
    src = transform_points(M, src).astype(np.float32)
    T_gt = compose(pair["T"], invert_transform(M))
    oracle = OracleEngine.for_pair(src, tgt, T_gt, "indoor", rng, length_scale=0.2)

    def wrong_head(s, t):
        o = oracle(s, t)
        return EngineOutput(np.array([[1.0, 0, 0, 0]]), np.zeros((1, 3)), o.source_features, o.target_features)

    res = register(src, tgt, wrong_head, "indoor", solver="auto", refine_pose=False)
    assert rotation_error_deg(res.T_target_source, T_gt) < 5.0 and res.candidate == "correspondence"
    reg_only = register(
        src, tgt, wrong_head, "indoor", solver="regression", refine_pose=False, min_fitness=0.0, config=REPORT_ONLY
    )  # the identity pose is wrong: the verification would refuse it
    assert reg_only.fitness < res.fitness and reg_only.confidence < res.confidence


def test_non_finite_network_outputs_fall_back_or_give_no_pose(real_pairs):
    pair = by_id(real_pairs, "lidar-small-gicp")
    src, tgt = load(pair)
    pipe = Pipeline("outdoor")
    prepared = pipe.prepare(src, tgt)
    n = pipe.n_points
    nan = EngineOutput(
        np.full((1, 4), np.nan), np.zeros((1, 3)), np.full((1, n, 8), np.nan), np.full((1, n, 8), np.nan)
    )
    with pytest.raises(NonFiniteOutputError) as exc:
        pipe.finish(prepared, nan, Options("correspondence"))
    assert exc.value.code == "registration_failed"
    with pytest.raises(NonFiniteOutputError):
        pipe.finish(prepared, nan, Options("regression"))
    res = pipe.finish(prepared, nan, Options("hybrid"))  # its FPFH candidate registers
    assert res.solver == "hybrid" and res.candidate == "fpfh" and res.refined
    assert translation_error_m(res.T_target_source, pair["T"]) < PROFILES["outdoor"].max_te_m


def test_a_pose_below_the_fitness_floor_is_not_returned():
    rng = np.random.default_rng(11)
    a = rng.uniform(0, 1, (8000, 3)).astype(np.float32)  # a dense cube
    g = np.arange(16, dtype=np.float32)
    b = np.stack(np.meshgrid(g, g, g), -1).reshape(-1, 3) + np.float32(50)  # a sparse 1 m lattice: nothing fits
    with pytest.raises(LowFitnessError, match="^no_overlap: only") as exc:
        register(a, b, NoNetwork(), "indoor", solver="correspondence")
    assert exc.value.fitness < 0.2 and exc.value.min_fitness == 0.2 and exc.value.code == "no_overlap"
    res = register(a, b, NoNetwork(), "indoor", solver="correspondence", min_fitness=0.0, config=REPORT_ONLY)
    assert res.fitness < 0.2 and res.confidence < 0.1
    with pytest.raises(NoOverlapError):  # without the floor, the verification still refuses it
        register(a, b, NoNetwork(), "indoor", solver="correspondence", min_fitness=0.0)


def test_finish_with_a_shut_down_pool_still_gets_a_pose(real_pairs):
    pair = by_id(real_pairs, "lidar-small-gicp")
    pipe = Pipeline("outdoor")
    prepared = pipe.prepare(*load(pair))
    pool = ThreadPoolExecutor(2)
    submit = submitter(pool)
    pool.shutdown()
    assert submit(sum, [4, 5]).result() == 9  # inline now, results and errors alike
    with pytest.raises(ZeroDivisionError):
        submit(lambda: 1 / 0).result()
    res = pipe.finish(
        prepared, NoNetwork()(prepared.inputs.source_points, prepared.inputs.target_points), Options("fpfh"), submit
    )  # fpfh uses the pool for the KD-tree and the source's FPFH
    assert translation_error_m(res.T_target_source, pair["T"]) < PROFILES["outdoor"].max_te_m and res.refined


def test_a_partial_indoor_scan_with_two_fitting_places_gets_no_pose(real_pairs):
    """Fragment 4 cut to its half with x above the median, against fragment 1: the
    network's and the FPFH candidate's refined poses are both wrong and score alike
    (``benchmarks/cropped_pairs.py``); the pipeline refuses instead of returning one:
    as hybrid's ambiguity, or (with the v2 models) as a pose the verification does not
    confirm."""
    pair = by_id(real_pairs, "indoor-4-1")
    src, tgt = load(pair)
    src = src[src[:, 0] > np.median(src[:, 0])]
    with pytest.raises((AmbiguousPoseError, NoOverlapError)) as exc:
        register(src, tgt, shipped_engine("indoor"), "indoor")
    if exc.value.code == "ambiguous" and exc.value.ambiguity is not None:
        a = exc.value.ambiguity
        assert abs(a.fitness[0] - a.fitness[1]) < 0.1
    else:
        assert exc.value.code in ("no_overlap", "ambiguous") and "confidence" in exc.value.message


def test_a_pair_far_from_the_origin_is_not_called_ambiguous(real_pairs):
    """indoor-4-1 moved about 1 km away (both clouds): its two candidates agree at the
    scan, though their translations differ by metres out there. A right pose comes back."""
    pair = by_id(real_pairs, "indoor-4-1")
    off = np.array([1000.0, 600.0, 0.0])
    src, tgt = (c.astype(np.float64) + off for c in load(pair))
    T_gt = make_transform(np.eye(3), off) @ pair["T"] @ make_transform(np.eye(3), -off)
    r = register(src.astype(np.float32), tgt.astype(np.float32), shipped_engine("indoor"), "indoor")
    prof = PROFILES["indoor"]
    re, te = poses_apart(r.T_target_source, T_gt, src.mean(axis=0))
    assert re < prof.max_re_deg and te < prof.max_te_m


class DescriptorEcho:
    """A descriptor model: its features are the descriptors it is given."""

    needs_descriptors = True

    def __init__(self):
        self.calls = 0

    def __call__(self, src, tgt, src_desc=None, tgt_desc=None):
        assert src_desc is not None and tgt_desc is not None and src_desc.shape == src.shape[:2] + (64,)
        self.calls += 1
        B = len(src)
        return EngineOutput(np.tile([1.0, 0, 0, 0], (B, 1)), np.zeros((B, 3)), src_desc, tgt_desc)


def test_descriptors_are_computed_only_for_a_model_that_takes_them(real_pairs, monkeypatch):
    """Intrinsic descriptors matched as features register a moved real pair; a
    points-only engine never pays for them."""
    calls = []
    real = pipeline_module.keypoint_descriptors
    monkeypatch.setattr(pipeline_module, "keypoint_descriptors", lambda *a: (calls.append(len(a[0])), real(*a))[1])
    pair = by_id(real_pairs, "outdoor-1-0")
    src, tgt, T_gt = moved_pair(pair, np.random.default_rng(3), scale=1.0)
    echo = DescriptorEcho()
    res = register(src, tgt, echo, "outdoor", solver="correspondence")
    assert echo.calls == 1 and calls == [1024, 1024]
    assert rotation_error_deg(res.T_target_source, T_gt) < 5.0 and translation_error_m(res.T_target_source, T_gt) < 0.6
    calls.clear()
    register(src, tgt, NoNetwork(), "outdoor", solver="fpfh")
    assert calls == []
