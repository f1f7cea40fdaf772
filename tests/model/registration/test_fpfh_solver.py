"""The classical FPFH candidate: registers real pairs without a useful network, bounds
its work by counted sizes (a coarser grid, thinned matches), and gives the same pose
with or without worker threads."""

from __future__ import annotations

import numpy as np
import pytest

import model.registration.fpfh_solver as fpfh_solver
from model.engine.contract import EngineOutput
from model.geometry.correspondence import mutual_matches
from model.geometry.metrics import rotation_error_deg, translation_error_m
from model.geometry.preprocess import voxel_downsample
from model.geometry.profiles import PROFILES
from model.geometry.transforms import compose, invert_transform, make_transform, random_rotation, transform_points
from model.registration import FpfhConfig, Options, Pipeline, RegistrationConfig
from model.registration.config import VerificationConfig
from model.registration.fpfh_solver import describe, description_grid, fpfh_pose
from model.registration.pair_cache import PairCache
from model.registration.worker_pool import geometry_pool, submitter

from .engines import NoNetwork, by_id, load


def no_network(prepared):
    return NoNetwork()(prepared.inputs.source_points, prepared.inputs.target_points)


def assert_right(T, T_gt, prof):
    assert rotation_error_deg(T, T_gt) < prof.max_re_deg and translation_error_m(T, T_gt) < prof.max_te_m


@pytest.mark.parametrize("pair_id", ["indoor-4-1", "lidar-small-gicp"])
def test_fpfh_and_hybrid_register_real_pairs_without_a_useful_network(real_pairs, pair_id):
    """indoor-4-1 is the lowest-overlap indoor pair. With random network features the
    hybrid solver must still pick the FPFH candidate, by fitness after ICP. (The
    verification stage reports here without refusing: its threshold is its own test,
    ``test_verification.py``; at the shipped threshold it refuses this FPFH pose, a right
    one, as ambiguous: docs/verification.md counts such losses.)"""
    pair = by_id(real_pairs, pair_id)
    prof = PROFILES[pair["profile"]]
    rng = np.random.default_rng(5)
    M = make_transform(random_rotation(rng), rng.normal(size=3))
    src, tgt = load(pair)
    T_gt = compose(pair["T"], invert_transform(M))
    pipe = Pipeline(prof, RegistrationConfig(verification=VerificationConfig(refuse=False)))
    prepared = pipe.prepare(transform_points(M, src), tgt)
    for solver in ("fpfh", "hybrid"):
        res = pipe.finish(prepared, no_network(prepared), Options(solver))
        assert_right(res.T_target_source, T_gt, prof)
        assert res.candidate == "fpfh" and res.refined


def test_a_pool_changes_nothing(real_pairs):
    """Describing the clouds and matching both directions at once gives the same pose."""
    pair = next(p for p in real_pairs if p["profile"] == "indoor")
    prepared = Pipeline("indoor").prepare(*load(pair)).pair
    config = FpfhConfig()
    par = fpfh_pose(prepared, PairCache(prepared, submitter(geometry_pool())), config)
    ser = fpfh_pose(prepared, PairCache(prepared), config)
    np.testing.assert_array_equal(par.T, ser.T)
    assert (par.n_correspondences, par.inlier_ratio) == (ser.n_correspondences, ser.inlier_ratio)
    assert rotation_error_deg(par.T, pair["T"]) < PROFILES["indoor"].max_re_deg
    rng = np.random.default_rng(3)
    fa, fb = rng.normal(size=(700, 33)), rng.normal(size=(900, 33))
    for got, want in zip(mutual_matches(fa, fb, submit=geometry_pool().submit), mutual_matches(fa, fb)):
        np.testing.assert_array_equal(got, want)


def test_a_large_cloud_is_described_on_a_coarser_common_grid(real_pairs, monkeypatch):
    """Over ``max_described`` points the clouds are described on one coarser grid
    (bounded work and memory), and the pose is still found."""
    pair = by_id(real_pairs, "indoor-1-0")
    prof = PROFILES["indoor"]
    pipe = Pipeline(prof, RegistrationConfig(fpfh=FpfhConfig(max_described=5150)))
    prepared = pipe.prepare(*load(pair))
    # only the target (5182 voxels) is over the bound: both clouds must use one coarser grid
    assert len(prepared.pair.source.voxels) < 5150 < len(prepared.pair.target.voxels)
    calls = []
    real = fpfh_solver.fpfh
    monkeypatch.setattr(fpfh_solver, "fpfh", lambda P, n, r, **k: (calls.append((len(P), r)), real(P, n, r, **k))[1])
    res = pipe.finish(prepared, no_network(prepared), Options("fpfh"))
    assert len(calls) == 2 and max(n for n, _ in calls) <= 5150
    assert calls[0][1] == calls[1][1] > FpfhConfig().radius_voxels * prof.voxel_size  # same, coarser radius
    assert_right(res.T_target_source, pair["T"], prof)


def test_scattered_points_are_counted_onto_a_grid_that_holds_the_bound():
    """Points that do not shrink like a surface (uniform in a cube of 200 km): the grid is
    coarsened until the counted cloud holds the bound, in a few passes."""
    rng = np.random.default_rng(0)
    scattered = rng.uniform(-1e5, 1e5, (40000, 3)).astype(np.float32)
    surface = np.c_[rng.uniform(0, 60, (40000, 2)), np.zeros(40000)].astype(np.float32)
    config = FpfhConfig(max_described=2000)
    passes = []
    grid, (a, b) = description_grid((scattered, surface), 0.3, config, lambda: passes.append(1))
    assert max(len(a), len(b)) <= 2000 and len(a) > 0 and len(b) > 0
    assert max(len(a), len(b)) > 200  # searched back from the coarse grid a grown step overshot to
    assert len(passes) <= 12  # a fixed 1.5x step would need over 25
    # a surface shrinks step by step: plain 1.5x steps, the first grid that holds the bound
    g2, (c,) = description_grid((surface,), 0.3, config)
    k = round(np.log(g2 / 0.3) / np.log(1.5))
    assert g2 == pytest.approx(0.3 * 1.5**k) and len(c) <= 2000
    assert len(voxel_downsample(surface, g2 / 1.5)[0]) > 2000


def test_matches_beyond_the_solver_bound_are_thinned_evenly(real_pairs, monkeypatch):
    pair = by_id(real_pairs, "indoor-1-0")
    prof = PROFILES["indoor"]
    pipe = Pipeline(prof, RegistrationConfig(fpfh=FpfhConfig(max_matches=400)))  # the pair has about 1300
    prepared = pipe.prepare(*load(pair))
    seen = []
    real = fpfh_solver.consistent_pose
    monkeypatch.setattr(
        fpfh_solver, "consistent_pose", lambda src, *a, **k: (seen.append(len(src)), real(src, *a, **k))[1]
    )
    res = pipe.finish(prepared, no_network(prepared), Options("fpfh"))
    assert seen == [400]
    assert_right(res.T_target_source, pair["T"], prof)


def test_descriptors_of_a_moved_cloud_match_whatever_the_normal_signs(real_pairs):
    """Normals oriented towards the centroid: the descriptors of a rigidly moved cloud
    equal the original's (eigenvector signs would otherwise flip some)."""
    pair = by_id(real_pairs, "indoor-1-0")
    vs = PROFILES["indoor"].voxel_size
    vox = Pipeline("indoor").prepare(*load(pair)).pair.source.voxels.astype(np.float64)
    rng = np.random.default_rng(9)
    M = make_transform(random_rotation(rng), rng.normal(size=3))
    a = describe(vox, vs, FpfhConfig())
    b = describe(transform_points(M, vox), vs, FpfhConfig())
    na, nb = a / np.linalg.norm(a, axis=1, keepdims=True), b / np.linalg.norm(b, axis=1, keepdims=True)
    assert np.median(np.einsum("ij,ij->i", na, nb)) > 0.999


def test_hybrid_keeps_a_good_network_pose_without_the_fpfh_candidate(real_pairs, monkeypatch):
    """Oracle features (a function of the ground-truth-aligned position): the network's
    pose passes the fitness test after ICP, so FPFH is never computed."""
    import model.registration.solvers as solvers

    pair = by_id(real_pairs, "indoor-1-0")
    prof = PROFILES["indoor"]
    pipe = Pipeline(prof)
    prepared = pipe.prepare(*load(pair))
    W = np.random.default_rng(4).normal(size=(3, 16)) / 0.15

    def feats(p: np.ndarray) -> np.ndarray:
        z = p @ W
        return np.concatenate([np.sin(z), np.cos(z)], axis=1).astype(np.float32)[None]

    aligned = transform_points(pair["T"], prepared.pair.source.caller_points.astype(np.float64))
    out = EngineOutput(
        np.array([[1.0, 0, 0, 0]]),
        np.zeros((1, 3)),
        feats(aligned),
        feats(prepared.pair.target.caller_points.astype(np.float64)),
    )
    monkeypatch.setattr(solvers, "fpfh_pose", lambda *a, **k: pytest.fail("the FPFH candidate was computed"))
    res = pipe.finish(prepared, out, Options("hybrid"))
    assert res.candidate == "correspondence" and res.fitness >= pipe.config.acceptance.hybrid_accept_fitness
    assert_right(res.T_target_source, pair["T"], prof)
