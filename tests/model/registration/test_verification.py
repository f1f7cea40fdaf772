"""The verification stage: each cue on geometry whose answer is known, the calibrated
model and its table, and the decision with its reasons."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from model.geometry.correspondence import consistent_pose
from model.geometry.icp import TargetIndex
from model.geometry.transforms import make_transform, random_rotation, transform_points
from model.registration.errors import AmbiguousPoseError, NoOverlapError
from model.registration.verification import FEATURES, Cues, ProfileModel, decide, fit_logistic, load_calibration
from model.registration.verification.freespace import free_space_violation
from model.registration.verification.normals import normal_agreement
from model.registration.verification.overlap import overlap


def grid(xs, ys, z=0.0, step=0.05):
    x, y = np.meshgrid(np.arange(*xs, step), np.arange(*ys, step), indexing="ij")
    return np.c_[x.ravel(), y.ravel(), np.full(x.size, z)]


def wall_x(x, ys, zs, step=0.05):
    y, z = np.meshgrid(np.arange(*ys, step), np.arange(*zs, step), indexing="ij")
    return np.c_[np.full(y.size, x), y.ravel(), z.ravel()]


def box(lo, hi, step=0.05):
    """The surface of an axis-aligned box."""
    pts = []
    for ax in range(3):
        for v in (lo[ax], hi[ax]):
            o = [a for a in range(3) if a != ax]
            u, w = np.meshgrid(np.arange(lo[o[0]], hi[o[0]], step), np.arange(lo[o[1]], hi[o[1]], step), indexing="ij")
            p = np.zeros((u.size, 3))
            p[:, ax], p[:, o[0]], p[:, o[1]] = v, u.ravel(), w.ravel()
            pts.append(p)
    return np.concatenate(pts)


def test_points_in_front_of_what_a_sensor_saw_violate_its_free_space_and_points_behind_do_not():
    wall = wall_x(5.0, (-2, 2), (-1, 1))  # a wall 5 m in front of a sensor at the origin
    in_front = wall_x(2.0, (-1, 1), (-0.5, 0.5))
    on_it = wall_x(5.0, (-1, 1), (-0.5, 0.5))
    behind = wall_x(8.0, (-1, 1), (-0.5, 0.5))  # occluded: the sensor could not see there
    beside = wall_x(2.0, (40, 41), (-0.5, 0.5))  # a direction the sensor has no return in
    o = np.zeros(3)
    assert free_space_violation(wall, o, in_front, margin=0.2) > 0.95
    assert free_space_violation(wall, o, on_it, margin=0.2) == 0.0
    assert free_space_violation(wall, o, behind, margin=0.2) == 0.0
    assert free_space_violation(wall, o, beside, margin=0.2) == 0.0  # not observed: no evidence


def test_the_free_space_of_a_sensor_is_measured_from_its_origin_not_the_frames():
    wall = wall_x(5.0, (-2, 2), (-1, 1)) + [100.0, 0, 0]
    in_front = wall_x(2.0, (-1, 1), (-0.5, 0.5)) + [100.0, 0, 0]
    assert free_space_violation(wall, np.array([100.0, 0, 0]), in_front, margin=0.2) > 0.95


def room():
    """A floor, a wall at x = 0, and a table the wall's other stretch does not have."""
    return np.concatenate(
        [grid((0, 10), (0, 20)), wall_x(0.0, (0, 20), (0, 2.5)), box((0.5, 14.5, 0.0), (2.5, 17.5, 0.8))]
    )


def test_reverse_overlap_tells_a_slid_pose_that_one_way_fitness_passes():
    """A floor-and-wall crop slid along the wall onto a stretch with a table: every source
    point still lies on the target (fitness 1), but the target around it holds the table
    that the source does not explain."""
    tgt = room()
    src = tgt[(tgt[:, 1] >= 8) & (tgt[:, 1] < 12) & (tgt[:, 0] < 3)]
    tt, st = cKDTree(tgt), cKDTree(src)
    right = overlap(src, tgt, np.eye(4), 0.1, tt, st)
    slid = overlap(src, tgt, make_transform(np.eye(3), [0, 6.5, 0]), 0.1, tt, st)
    assert right.fitness > 0.99 and slid.fitness > 0.99
    assert right.reverse > 0.95  # the crop's edge: target points just past it
    assert slid.reverse < right.reverse - 0.05


def test_a_small_source_laid_on_a_large_target_is_judged_by_the_target_around_it_only():
    """Scan-to-map: the right pose of a small crop of a large target passes both ways,
    although the source explains almost none of the whole target."""
    tgt = room()
    src = tgt[(tgt[:, 1] >= 8) & (tgt[:, 1] < 10) & (tgt[:, 0] < 2)]
    ov = overlap(src, tgt, np.eye(4), 0.1, cKDTree(tgt), cKDTree(src))
    assert len(src) < 0.05 * len(tgt)
    assert ov.fitness > 0.99 and ov.reverse > 0.95
    assert ov.residual_median < 0.05 and ov.tight_share > 0.95


def test_residuals_of_a_pose_that_is_off_spread_over_the_inlier_ball():
    tgt = grid((0, 4), (0, 4))
    off = overlap(tgt, tgt, make_transform(np.eye(3), [0, 0, 0.07]), 0.1, cKDTree(tgt), cKDTree(tgt))
    assert off.fitness > 0.99 and off.residual_median > 0.6 and off.tight_share < 0.05


def test_normals_agree_on_a_right_pose_and_not_on_a_wall_laid_on_a_floor():
    floor = grid((0, 3), (0, 3))
    wall = wall_x(0.0, (0, 3), (0, 3))
    fi, wi = TargetIndex(floor), TargetIndex(wall)
    rows = np.arange(0, len(floor), 7)
    assert normal_agreement(np.eye(4), fi, fi, rows, rows) > 0.99
    assert normal_agreement(np.eye(4), wi, fi, rows[rows < len(wall)], rows[rows < len(wall)]) < 0.05


def test_the_runner_up_hypothesis_of_a_two_way_symmetric_match_set_is_as_strong_as_the_best():
    rng = np.random.default_rng(3)
    src = rng.uniform(-5, 5, (200, 3))
    T1 = make_transform(random_rotation(rng), [1.0, 2.0, 0.0])
    T2 = make_transform(random_rotation(rng), [-3.0, 0.0, 1.0])
    both = np.r_[transform_points(T1, src[:100]), transform_points(T2, src[100:])]
    est = consistent_pose(src, both, inlier_threshold=0.1)
    assert est.inliers.sum() >= 95 and est.second_inliers >= 90
    one = consistent_pose(src, transform_points(T1, src), inlier_threshold=0.1)
    assert one.inliers.sum() == 200 and one.second_inliers < 20


def test_the_logistic_fit_recovers_a_known_model():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(4000, 3))
    p = 1 / (1 + np.exp(-(0.5 + 2.0 * X[:, 0] - 1.0 * X[:, 1])))
    y = rng.random(4000) < p
    mean, scale, coef, b = fit_logistic(X, y, l2=0.1)
    np.testing.assert_allclose(coef / scale * [1, 1, 1], [2.0, -1.0, 0.0], atol=0.2)


def test_the_shipped_calibration_has_a_model_and_a_threshold_for_each_profile_and_says_how_it_was_made():
    cal = load_calibration()
    for prof in ("indoor", "outdoor"):
        m = cal.model(prof)
        assert m.features == FEATURES and 0.0 < m.threshold < 1.0
        assert np.isfinite(m.coef).all() and (m.scale > 0).all()
    assert "verification_calibrate.py fit" in cal.provenance["command"] and cal.provenance["rows"]


def cues(**kw) -> Cues:
    base = dict(
        fitness=0.8,
        reverse_overlap=0.8,
        residual_median=0.2,
        tight_share=0.6,
        normal_agreement=0.9,
        free_space=float("nan"),
        n_inliers=60,
        inlier_ratio=0.5,
        hypothesis_margin=0.8,
        candidate_margin=float("nan"),
        winner="network",
        n_correspondences=120,
    )
    base.update(kw)
    return Cues(**base)


@pytest.fixture
def toy_model() -> ProfileModel:
    """A model whose terms are easy to reason about: +1 per unit of a few cues."""
    coef = np.zeros(len(FEATURES))
    for f, w in {"fitness": 4.0, "reverse_overlap": 4.0, "hypothesis_margin": 4.0, "residual_median": -4.0}.items():
        coef[FEATURES.index(f)] = w
    return ProfileModel(FEATURES, np.full(len(FEATURES), 0.5), np.ones(len(FEATURES)), coef, 0.0, 0.5)


def test_a_pose_whose_cues_agree_is_returned_with_its_confidence(toy_model):
    conf = decide(cues(), toy_model)
    assert 0.5 <= conf <= 1.0 and conf == pytest.approx(toy_model.confidence(cues().features()))


def test_a_pose_that_overlaps_one_way_only_is_refused_as_no_overlap_with_the_numbers(toy_model):
    with pytest.raises(NoOverlapError) as exc:
        decide(cues(fitness=0.9, reverse_overlap=0.05, residual_median=0.7, hypothesis_margin=0.5), toy_model)
    assert exc.value.code == "no_overlap" and exc.value.confidence < 0.5
    assert "90 % of the source" in exc.value.message and "5 % of the target" in exc.value.message


def test_a_pose_with_a_runner_up_as_strong_is_refused_as_ambiguous_with_the_numbers(toy_model):
    with pytest.raises(AmbiguousPoseError) as exc:
        decide(cues(hypothesis_margin=-0.9, fitness=0.6, reverse_overlap=0.6), toy_model)
    assert exc.value.code == "ambiguous" and "60 matches" in exc.value.message
    assert "190 % as many" in exc.value.message


def test_a_caller_threshold_overrides_the_calibrations(toy_model):
    c = cues(fitness=0.5, reverse_overlap=0.5, residual_median=0.5, hypothesis_margin=0.5)
    assert decide(c, toy_model, min_confidence=0.4) == pytest.approx(0.5)
    with pytest.raises(NoOverlapError):
        decide(c, toy_model, min_confidence=0.6)


def test_a_solver_without_correspondences_has_neutral_solver_cues(toy_model):
    c = cues(n_correspondences=0, n_inliers=0, hypothesis_margin=0.0)
    x = c.features()
    assert np.isnan(x[FEATURES.index("hypothesis_margin")])
    assert toy_model.logit_terms(x)[FEATURES.index("hypothesis_margin")] == 0.0


# -- the stage in the pipeline, on the dev scans -----------------------------------------


def test_every_returned_pose_carries_its_confidence_and_which_candidate_won(real_pairs):
    from model.geometry.metrics import rotation_error_deg
    from model.registration import register

    from .engines import by_id, load, shipped_engine

    pair = by_id(real_pairs, "outdoor-1-0")
    src, tgt = load(pair)
    res = register(src, tgt, shipped_engine("outdoor"), "outdoor", source_origin=np.zeros(3), target_origin=np.zeros(3))
    assert rotation_error_deg(res.T_target_source, pair["T"]) < 5.0
    assert res.confidence >= load_calibration().model("outdoor").threshold and res.confidence <= 1.0
    assert res.winner in ("network", "classical") and "verify" in res.timings_ms
    assert res.cues is not None and np.isfinite(res.cues.free_space)  # the origins were given
    assert f"confidence={res.confidence:.3f}" in repr(res)


@pytest.mark.parametrize("pair_id, cut, profile", [("indoor-4-1", "half", "indoor")])
def test_a_wrong_pose_of_a_partial_scan_that_passes_the_fitness_floor_is_refused(real_pairs, pair_id, cut, profile):
    """Dev scans cut as a partial scan would be (``benchmarks/verification_table.py``,
    motion 0): today's pipeline returns a wrong pose over the fitness floor; the
    verification reports a confidence under the threshold, and refuses it."""
    from model.geometry.metrics import rotation_error_deg, translation_error_m
    from model.geometry.profiles import PROFILES
    from model.registration import RegistrationConfig, register
    from model.registration.config import VerificationConfig

    from .engines import by_id, load, shipped_engine

    pair = by_id(real_pairs, pair_id)
    src, tgt = load(pair)
    keep = src[:, 0] > np.median(src[:, 0])
    if cut == "quarter":
        keep &= src[:, 1] > np.median(src[:, 1])
    src, engine = src[keep], shipped_engine(profile)
    report = register(
        src, tgt, engine, profile, config=RegistrationConfig(verification=VerificationConfig(refuse=False))
    )
    T = report.T_target_source
    wrong = not PROFILES[profile].success(rotation_error_deg(T, pair["T"]), translation_error_m(T, pair["T"]))
    assert wrong and report.fitness >= 0.2  # the fitness floor lets it through
    assert report.confidence < load_calibration().model(profile).threshold
    with pytest.raises((NoOverlapError, AmbiguousPoseError)) as exc:
        register(src, tgt, engine, profile)
    assert exc.value.code in ("no_overlap", "ambiguous") and "confidence" in exc.value.message
