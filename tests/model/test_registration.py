"""The torch-free pipeline end to end with an oracle engine on the real pairs.

The oracle's features are random Fourier features of the ground-truth-aligned
coordinates, so matching them is what a perfect descriptor would give: this checks the
preprocessing, solver, refinement and frame bookkeeping without a trained network.
"""

import numpy as np
import pytest

from model.geometry.metrics import rotation_error_deg, translation_error_m
from model.geometry.pointio import read_points
from model.geometry.profiles import PROFILES
from model.geometry.registration import EngineOutput, register
from model.geometry.transforms import compose, invert_transform, matrix_to_quaternion, random_rotation, make_transform


class OracleEngine:
    """Knows the canonical ground truth; returns it and oracle features."""

    def __init__(self, T_can_holder: dict, length_scale: float, rng: np.random.Generator):
        self.holder = T_can_holder
        self.W = rng.normal(size=(3, 32)) / length_scale

    def features(self, p: np.ndarray) -> np.ndarray:
        z = p @ self.W
        return np.concatenate([np.sin(z), np.cos(z)], axis=-1).astype(np.float32)

    def __call__(self, src: np.ndarray, tgt: np.ndarray) -> EngineOutput:
        T = self.holder["T_can"]
        moved = src[0].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        return EngineOutput(
            matrix_to_quaternion(T[:3, :3])[None], T[:3, 3][None],
            self.features(moved)[None], self.features(tgt[0].astype(np.float64))[None],
        )


def record_canonical_truth(monkeypatch, T_gt: np.ndarray) -> dict:
    """Make register's preprocessing store the canonical ground truth for the oracle."""
    import model.geometry.registration as reg

    holder: dict = {}
    orig = reg.prepare_pair

    def spy(*a, **k):
        p = orig(*a, **k)
        holder["T_can"] = p.to_canonical(T_gt)
        return p

    monkeypatch.setattr(reg, "prepare_pair", spy)
    return holder


@pytest.mark.parametrize("idx", range(7))
def test_register_real_pairs_with_oracle(real_pairs, idx, monkeypatch):
    pair = real_pairs[idx]
    prof = PROFILES[pair["profile"]]
    src, tgt = read_points(pair["source_path"]), read_points(pair["target_path"])
    rng = np.random.default_rng(idx)
    # move the source by a known random motion, compose the ground truth
    M = make_transform(random_rotation(rng), rng.normal(size=3) * 2.0)
    src_moved = (src.astype(np.float64) @ M[:3, :3].T + M[:3, 3]).astype(np.float32)
    T_gt = compose(pair["T"], invert_transform(M))
    holder = record_canonical_truth(monkeypatch, T_gt)
    engine = OracleEngine(holder, length_scale=4 * prof.voxel_size, rng=rng)
    for solver in ("regression", "correspondence", "auto"):
        res = register(src_moved, tgt, engine, prof, solver=solver, refine_pose=True)
        re, te = rotation_error_deg(res.T_target_source, T_gt), translation_error_m(res.T_target_source, T_gt)
        assert re < prof.max_re_deg / 3 and te < prof.max_te_m / 3, (solver, re, te)
        assert res.fitness > 0.3 and res.refined and res.solver == solver
        assert set(res.timings_ms) >= {"preprocess", "inference", "solve", "refine", "total"}
        assert "fitness=" in repr(res)


def test_unknown_solver():
    with pytest.raises(ValueError, match="unknown solver"):
        register(np.zeros((10, 3)), np.zeros((10, 3)), lambda a, b: None, "indoor", solver="magic")


def test_auto_keeps_the_better_candidate(real_pairs, monkeypatch):
    """A regression head that answers identity on a moved pair loses to good features."""
    pair = next(p for p in real_pairs if p["id"] == "indoor-1-0")
    src, tgt = read_points(pair["source_path"]), read_points(pair["target_path"])
    rng = np.random.default_rng(7)
    M = make_transform(random_rotation(rng), [1.0, 0.5, 0.0])
    src_moved = (src.astype(np.float64) @ M[:3, :3].T + M[:3, 3]).astype(np.float32)
    T_gt = compose(pair["T"], invert_transform(M))
    holder = record_canonical_truth(monkeypatch, T_gt)
    oracle = OracleEngine(holder, 0.2, rng)

    def wrong_head(s, t):
        o = oracle(s, t)
        return EngineOutput(np.array([[1.0, 0, 0, 0]]), np.zeros((1, 3)), o.source_features, o.target_features)

    res = register(src_moved, tgt, wrong_head, "indoor", solver="auto", refine_pose=False)
    assert rotation_error_deg(res.T_target_source, T_gt) < 5.0
    reg_only = register(src_moved, tgt, wrong_head, "indoor", solver="regression", refine_pose=False)
    assert reg_only.fitness < res.fitness


def _kitti_pair(real_pairs):
    from model.geometry.preprocess import prepare_pair

    pair = next(p for p in real_pairs if p["profile"] == "outdoor" and "kitti" in p["source"])
    prepared = prepare_pair(read_points(pair["source_path"]), read_points(pair["target_path"]), "outdoor")
    return pair, prepared


def test_score_thins_the_source_evenly_and_matches_the_full_fitness(real_pairs):
    from model.geometry.metrics import fitness_and_rmse
    from model.geometry.registration import FITNESS_MAX_POINTS, score

    pair, prepared = _kitti_pair(real_pairs)
    n = len(prepared.source.voxels)
    assert n > 2 * FITNESS_MAX_POINTS  # the case the bound is for
    stride = int(np.ceil(n / FITNESS_MAX_POINTS))
    fit, rmse = score(prepared, pair["T"])
    exact = fitness_and_rmse(prepared.source.voxels[::stride], prepared.target.voxels, pair["T"], prepared.profile.tau)
    assert (fit, rmse) == pytest.approx(exact, rel=1e-12)
    full, full_rmse = fitness_and_rmse(prepared.source.voxels, prepared.target.voxels, pair["T"], prepared.profile.tau)
    # an estimate of the full share: within a few standard errors of a 5000-sample share
    assert abs(fit - full) < 0.02 and abs(rmse - full_rmse) < 0.02 * full_rmse
    wrong = make_transform(np.eye(3), [5.0, 0.0, 0.0]) @ pair["T"]
    assert score(prepared, wrong)[0] < fit - 0.2


def test_prefetched_target_index_is_the_one_the_solver_uses(real_pairs):
    from concurrent.futures import ThreadPoolExecutor

    from model.geometry.registration import prefetch_target_index, refine, target_index

    pair, prepared = _kitti_pair(real_pairs)
    with ThreadPoolExecutor(1) as pool:
        cache: dict = {}
        prefetch_target_index(prepared, cache, pool.submit)
        future = cache["target_future"]
        prefetch_target_index(prepared, cache, pool.submit)  # a second call starts nothing
        assert cache["target_future"] is future
        index = target_index(prepared, cache)
        assert index is future.result() and "target_future" not in cache and cache["tree"] is index.tree
        T_pre, _ = refine(prepared, pair["T"], cache)
    T_plain, _ = refine(prepared, pair["T"], {})
    np.testing.assert_allclose(T_pre, T_plain, atol=1e-12)


def test_a_cancelled_prefetch_is_built_inline(real_pairs):
    from concurrent.futures import Future

    from model.geometry.registration import target_index

    _, prepared = _kitti_pair(real_pairs)
    cancelled: Future = Future()
    cancelled.cancel()
    index = target_index(prepared, {"target_future": cancelled})
    assert len(index.points) == len(prepared.target.voxels)


def test_prefetch_with_a_shut_down_executor_builds_inline(real_pairs):
    from concurrent.futures import ThreadPoolExecutor

    from model.geometry.registration import prefetch_target_index, target_index

    _, prepared = _kitti_pair(real_pairs)
    pool = ThreadPoolExecutor(1)
    pool.shutdown()
    cache: dict = {}
    prefetch_target_index(prepared, cache, pool.submit)  # no error: nothing was started
    assert "target_future" not in cache
    assert len(target_index(prepared, cache).points) == len(prepared.target.voxels)


def test_fpfh_pose_with_a_pool_equals_the_serial_one(real_pairs):
    """Describing the clouds and matching both directions at once changes nothing."""
    from model.geometry.correspondence import mutual_matches
    from model.geometry.preprocess import prepare_pair
    from model.geometry.registration import fpfh_pose, geometry_pool

    pair = next(p for p in real_pairs if p["profile"] == "indoor")
    prepared = prepare_pair(read_points(pair["source_path"]), read_points(pair["target_path"]), "indoor")
    submit = geometry_pool().submit
    T_par, info_par = fpfh_pose(prepared, {"submit": submit})
    T_ser, info_ser = fpfh_pose(prepared, {})
    np.testing.assert_array_equal(T_par, T_ser)
    assert info_par == info_ser
    assert rotation_error_deg(T_par, pair["T"]) < PROFILES["indoor"].max_re_deg
    rng = np.random.default_rng(3)
    fa, fb = rng.normal(size=(700, 33)), rng.normal(size=(900, 33))
    for got, want in zip(mutual_matches(fa, fb, submit=submit), mutual_matches(fa, fb)):
        np.testing.assert_array_equal(got, want)


def _hybrid_with(monkeypatch, candidates: dict[str, tuple[np.ndarray, float]]):
    """``hybrid`` on a real pair with its two candidate solvers, ICP and score replaced:
    ``candidates[name] = (refined pose, fitness)``; returns (T, info, solvers run)."""
    import model.geometry.registration as reg
    from model.geometry.preprocess import prepare_pair

    ran: list[str] = []
    poses = {id(T): (name, fit) for name, (T, fit) in candidates.items()}

    def fake(name):
        def solver(*a, **k):
            ran.append(name)
            return candidates[name][0], {}
        return solver

    monkeypatch.setattr(reg, "correspondence_pose", fake("correspondence"))
    monkeypatch.setattr(reg, "fpfh_pose", fake("fpfh"))
    monkeypatch.setattr(reg, "refine", lambda pair, T, cache=None: (T, None))
    monkeypatch.setattr(reg, "score", lambda pair, T, cache=None: (poses[id(T)][1], 0.01))
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(3000, 3)).astype(np.float32)
    pair = prepare_pair(pts, pts, "indoor")
    out = EngineOutput(np.array([[1.0, 0, 0, 0]]), np.zeros((1, 3)), np.ones((1, 1024, 4), np.float32),
                       np.ones((1, 1024, 4), np.float32))
    T, info = reg.solve(pair, out, 0, "hybrid", {})
    return T, info, ran


def test_hybrid_refuses_two_distant_poses_that_fit_alike(monkeypatch):
    far = make_transform(random_rotation(np.random.default_rng(1)), np.array([2.0, 0, 0]))
    T, info, ran = _hybrid_with(monkeypatch, {"correspondence": (np.eye(4), 0.45), "fpfh": (far, 0.50)})
    assert ran == ["correspondence", "fpfh"]  # 0.45 is under the acceptance threshold: confirmed
    assert np.isnan(T).all() and np.isnan(info["T_refined"]).all()
    a = info["ambiguous"]
    assert a["solvers"] == ["fpfh", "correspondence"] and a["fitness"] == [0.50, 0.45]
    assert a["translation_apart_m"] > 1.9


def test_hybrid_keeps_the_clearly_fitter_or_the_agreeing_candidate(monkeypatch):
    import model.geometry.registration as reg

    far = make_transform(np.eye(3), np.array([2.0, 0, 0]))
    T, info, _ = _hybrid_with(monkeypatch, {"correspondence": (np.eye(4), 0.30), "fpfh": (far, 0.40)})
    assert "ambiguous" not in info and info["chosen"] == "fpfh" and T is not None and np.allclose(T, far)
    near = make_transform(np.eye(3), np.array([0.05, 0, 0]))  # within the indoor 0.3 m threshold
    T, info, _ = _hybrid_with(monkeypatch, {"correspondence": (np.eye(4), 0.45), "fpfh": (near, 0.48)})
    assert "ambiguous" not in info and info["chosen"] == "fpfh"
    T, info, ran = _hybrid_with(monkeypatch, {"correspondence": (np.eye(4), reg.HYBRID_ACCEPT_FITNESS),
                                              "fpfh": (far, 0.99)})
    assert ran == ["correspondence"] and info["chosen"] == "correspondence"


def _shipped_indoor_engine():
    from pathlib import Path

    from model.engine.onnx_engine import OnnxEngine

    return OnnxEngine(Path(__file__).resolve().parents[2] / "service" / "models" / "indoor.onnx",
                      providers=["CPUExecutionProvider"])


def test_a_partial_indoor_scan_with_two_fitting_places_gets_no_pose(real_pairs):
    """Fragment 4 cut to its half with x above the median, against fragment 1: the
    network's and the FPFH candidate's refined poses are both wrong and score alike
    (0.37 and 0.35; ``benchmarks/cropped_pairs.py``); ``register`` refuses instead of
    returning one."""
    from model.geometry.registration import AmbiguousPoseError

    pair = next(p for p in real_pairs if p["id"] == "indoor-4-1")
    src, tgt = read_points(pair["source_path"]), read_points(pair["target_path"])
    src = src[src[:, 0] > np.median(src[:, 0])]
    engine = _shipped_indoor_engine()
    with pytest.raises(AmbiguousPoseError, match="ambiguous: two poses") as exc:
        register(src, tgt, engine, "indoor")
    assert abs(exc.value.details["fitness"][0] - exc.value.details["fitness"][1]) < 0.1


def test_poses_apart_is_measured_where_the_scan_is():
    """Far from the caller's origin, two poses that move the scan by millimetres have
    translations a metre apart; ``poses_apart`` measures at the scan."""
    from model.geometry.registration import poses_apart
    from model.geometry.transforms import quaternion_to_matrix

    c = np.array([1000.0, 0.0, 0.0])  # the scan's centroid, 1 km out
    R = quaternion_to_matrix(np.array([np.cos(np.radians(0.03)), 0, 0, np.sin(np.radians(0.03))]))  # 0.06 deg
    Ta = np.eye(4)
    Tb = make_transform(R, c - R @ c + np.array([0.004, 0, 0]))  # about the centroid, then 4 mm
    re, te = poses_apart(Ta, Tb, c)
    assert np.linalg.norm(Ta[:3, 3] - Tb[:3, 3]) > 0.9  # what a translation difference would say
    assert re == pytest.approx(0.06, abs=1e-6) and te == pytest.approx(0.004, abs=1e-9)
    R20 = quaternion_to_matrix(np.array([np.cos(np.radians(10)), np.sin(np.radians(10)), 0, 0]))  # 20 deg
    re, te = poses_apart(Ta, make_transform(R20, c - R20 @ c), c)
    assert re == pytest.approx(20.0, abs=1e-6) and te < 1e-9  # apart by rotation only


def test_hybrid_refuses_a_rotation_only_disagreement(monkeypatch):
    from model.geometry.preprocess import prepare_pair

    rng = np.random.default_rng(0)
    c = prepare_pair(rng.normal(size=(3000, 3)).astype(np.float32), rng.normal(size=(3000, 3)).astype(np.float32),
                     "indoor").source.centroid  # the pair _hybrid_with builds
    R = random_rotation(np.random.default_rng(3))
    turned = make_transform(R, c - R @ c)  # about the source's centroid: no displacement there
    T, info, _ = _hybrid_with(monkeypatch, {"correspondence": (np.eye(4), 0.45), "fpfh": (turned, 0.48)})
    assert "ambiguous" in info and info["ambiguous"]["translation_apart_m"] < 1e-6
    assert info["ambiguous"]["rotation_apart_deg"] > 15.0


def test_a_pair_far_from_the_origin_is_not_called_ambiguous(real_pairs):
    """indoor-4-1 moved about 1 km away (both clouds): its two candidates agree at the
    scan, though their translations differ by metres out there; comparing translations
    called this pair ambiguous. A right pose comes back."""
    from model.geometry.registration import poses_apart

    pair = next(p for p in real_pairs if p["id"] == "indoor-4-1")
    off = np.array([1000.0, 600.0, 0.0])
    src = read_points(pair["source_path"]).astype(np.float64) + off
    tgt = read_points(pair["target_path"]).astype(np.float64) + off
    T_gt = make_transform(np.eye(3), off) @ pair["T"] @ make_transform(np.eye(3), -off)
    engine = _shipped_indoor_engine()
    r = register(src.astype(np.float32), tgt.astype(np.float32), engine, "indoor")
    prof = PROFILES["indoor"]
    # errors at the scan: a translation difference 1 km out would grow with the offset
    re, te = poses_apart(r.T_target_source, T_gt, src.mean(axis=0))
    assert re < prof.max_re_deg and te < prof.max_te_m
