"""FPFH descriptors and the classical (fpfh) and hybrid solvers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from model.geometry.fpfh import fpfh
from model.geometry.metrics import rotation_error_deg, translation_error_m
from model.geometry.pointio import read_points
from model.geometry.preprocess import prepare_pair
from model.geometry.profiles import PROFILES
from model.geometry.registration import EngineOutput, refined_pose, solve
from model.geometry.transforms import compose, invert_transform, make_transform, random_rotation, transform_points

REF = Path(__file__).parent / "data" / "fpfh_open3d.npz"


def test_matches_open3d_given_the_same_normals():
    """tests/model/data/fpfh_open3d.npz: Open3D 0.20's compute_fpfh_feature of a fixed
    scene (written by Open3D itself, with all neighbours inside the radius)."""
    ref = np.load(REF)
    got = fpfh(ref["points"], ref["normals"], float(ref["radius"]), max_neighbours=1000)
    np.testing.assert_allclose(got, ref["fpfh"], atol=1e-3)
    assert got.shape == (600, 33) and np.isfinite(got).all()


def test_invariant_to_rigid_motion_and_normal_sign_conventions():
    ref = np.load(REF)
    rng = np.random.default_rng(3)
    T = make_transform(random_rotation(rng), rng.normal(size=3) * 10)
    P, N = ref["points"], ref["normals"]
    a = fpfh(P, N, 0.3)
    b = fpfh(transform_points(T, P), N @ T[:3, :3].T, 0.3)
    # values move only where an angle sits on a bin edge (float rounding)
    assert np.mean(np.abs(a - b)) < 1e-3 * np.mean(np.abs(a))


def test_isolated_points_get_zeros():
    P = np.array([[0.0, 0, 0], [10.0, 0, 0], [0, 10.0, 0]])
    f = fpfh(P, np.tile([0.0, 0, 1], (3, 1)), radius=1.0)
    assert f.shape == (3, 33) and not f.any()
    assert fpfh(np.zeros((0, 3)), np.zeros((0, 3)), 1.0).shape == (0, 33)


class NoNetwork:
    """Features that match nothing (constant): the correspondence candidate is arbitrary."""

    def __call__(self, src, tgt):
        B, N = src.shape[:2]
        rng = np.random.default_rng(0)
        f = lambda: rng.normal(size=(B, N, 16)).astype(np.float32)  # noqa: E731
        return EngineOutput(np.tile([1.0, 0, 0, 0], (B, 1)), np.zeros((B, 3)), f(), f())


@pytest.mark.parametrize("pair_id", ["indoor-4-1", "lidar-small-gicp"])
def test_fpfh_and_hybrid_solvers_register_real_pairs_without_a_useful_network(real_pairs, pair_id):
    """indoor-4-1 is the lowest-overlap indoor pair. With random network features the
    hybrid solver must still pick the FPFH candidate, by fitness after ICP."""
    pair = next(p for p in real_pairs if p["id"] == pair_id)
    prof = PROFILES[pair["profile"]]
    rng = np.random.default_rng(5)
    M = make_transform(random_rotation(rng), rng.normal(size=3))
    src = transform_points(M, read_points(pair["source_path"]))
    T_gt = compose(pair["T"], invert_transform(M))
    prepared = prepare_pair(src, read_points(pair["target_path"]), prof)
    out = NoNetwork()(prepared.source.points[None], prepared.target.points[None])
    for solver in ("fpfh", "hybrid"):
        cache: dict = {}
        T, info = solve(prepared, out, 0, solver, cache)
        T = refined_pose(prepared, T, info, cache)
        assert rotation_error_deg(T, T_gt) < prof.max_re_deg, solver
        assert translation_error_m(T, T_gt) < prof.max_te_m, solver
        if solver == "hybrid":
            assert info["chosen"] == "fpfh" and "T_refined" in info


def test_a_huge_cloud_is_described_on_a_coarser_grid(real_pairs, monkeypatch):
    """Above FPFH_MAX_DESCRIBED voxels the descriptors use a coarser grid (bounded
    memory) and the pose is still found."""
    import model.geometry.registration as reg

    pair = next(p for p in real_pairs if p["id"] == "indoor-1-0")
    prof = PROFILES["indoor"]
    prepared = prepare_pair(read_points(pair["source_path"]), read_points(pair["target_path"]), prof)
    calls = []
    real_fpfh = reg.fpfh
    monkeypatch.setattr(reg, "fpfh", lambda P, n, r, **k: (calls.append((len(P), r)), real_fpfh(P, n, r, **k))[1])
    # only the target (5182 voxels) is over the bound: both clouds must use one coarser grid
    monkeypatch.setattr(reg, "FPFH_MAX_DESCRIBED", 5150)
    assert len(prepared.source.voxels) < 5150 < len(prepared.target.voxels)
    cache: dict = {}
    T, info = solve(prepared, NoNetwork()(prepared.source.points[None], prepared.target.points[None]), 0, "fpfh", cache)
    assert len(calls) == 2 and max(n for n, _ in calls) < 5150
    assert calls[0][1] == calls[1][1] > reg.FPFH_RADIUS_VOXELS * prof.voxel_size  # same, coarser radius
    T = refined_pose(prepared, T, info, cache)
    assert rotation_error_deg(T, pair["T"]) < prof.max_re_deg and translation_error_m(T, pair["T"]) < prof.max_te_m


def test_matches_beyond_the_solver_bound_are_thinned_evenly(real_pairs, monkeypatch):
    import model.geometry.registration as reg

    pair = next(p for p in real_pairs if p["id"] == "indoor-1-0")
    prof = PROFILES["indoor"]
    prepared = prepare_pair(read_points(pair["source_path"]), read_points(pair["target_path"]), prof)
    seen = []
    real = reg.consistent_pose
    monkeypatch.setattr(reg, "consistent_pose", lambda src, *a, **k: (seen.append(len(src)), real(src, *a, **k))[1])
    monkeypatch.setattr(reg, "FPFH_MAX_MATCHES", 400)  # the pair has about 1300 mutual matches
    cache: dict = {}
    T, info = solve(prepared, NoNetwork()(prepared.source.points[None], prepared.target.points[None]), 0, "fpfh", cache)
    assert seen == [400]
    T = refined_pose(prepared, T, info, cache)
    assert rotation_error_deg(T, pair["T"]) < prof.max_re_deg and translation_error_m(T, pair["T"]) < prof.max_te_m


def test_descriptors_of_a_moved_cloud_match_whatever_the_normal_signs(real_pairs):
    """_fpfh_cloud orients normals towards the centroid: the descriptors of a rigidly
    moved cloud equal the original's (eigenvector signs would otherwise flip some)."""
    import model.geometry.registration as reg

    pair = next(p for p in real_pairs if p["id"] == "indoor-1-0")
    vs = PROFILES["indoor"].voxel_size
    prepared = prepare_pair(read_points(pair["source_path"]), read_points(pair["target_path"]), "indoor")
    vox = prepared.source.voxels.astype(np.float64)
    rng = np.random.default_rng(9)
    M = make_transform(random_rotation(rng), rng.normal(size=3))
    _, a = reg._fpfh_cloud(vox, vs, vs)
    _, b = reg._fpfh_cloud(transform_points(M, vox), vs, vs)
    na, nb = a / np.linalg.norm(a, axis=1, keepdims=True), b / np.linalg.norm(b, axis=1, keepdims=True)
    assert np.median(np.einsum("ij,ij->i", na, nb)) > 0.999


def test_hybrid_keeps_a_good_network_pose_without_the_fpfh_candidate(real_pairs, monkeypatch):
    """Oracle features (a function of the ground-truth-aligned position): the network's
    pose passes the fitness test after ICP, so FPFH is never computed."""
    import model.geometry.registration as reg

    pair = next(p for p in real_pairs if p["id"] == "indoor-1-0")
    prof = PROFILES["indoor"]
    prepared = prepare_pair(read_points(pair["source_path"]), read_points(pair["target_path"]), prof)
    W = np.random.default_rng(4).normal(size=(3, 16)) / 0.15

    def feats(p: np.ndarray) -> np.ndarray:
        z = p @ W
        return np.concatenate([np.sin(z), np.cos(z)], axis=1).astype(np.float32)[None]

    aligned = transform_points(pair["T"], prepared.source.caller_points.astype(np.float64))
    out = EngineOutput(np.array([[1.0, 0, 0, 0]]), np.zeros((1, 3)), feats(aligned),
                       feats(prepared.target.caller_points.astype(np.float64)))
    monkeypatch.setattr(reg, "fpfh_pose", lambda *a, **k: pytest.fail("the FPFH candidate was computed"))
    cache: dict = {}
    T, info = solve(prepared, out, 0, "hybrid", cache)
    assert info["chosen"] == "correspondence" and info["fitness_refined"] >= reg.HYBRID_ACCEPT_FITNESS
    T = refined_pose(prepared, T, info, cache)
    assert rotation_error_deg(T, pair["T"]) < prof.max_re_deg and translation_error_m(T, pair["T"]) < prof.max_te_m
