"""Training loop, augmentation, objectives and evaluation plumbing (small and fast)."""

import csv
import json

import numpy as np
import pytest
import torch

from model.data.cases import real_cases
from model.geometry.transforms import make_transform, random_rotation
from model.training.config import load_config
from model.training.data import PairPool, augment_batch, partner_labels
from model.training.evaluate import METHODS, TorchEngine, evaluate_cases, fitness_separation, markdown_table, summarise
from model.training.objectives import feature_matching_loss, radius_matching_loss
from model.training.pool import grow_pool, load_pool
from model.training.train import load_checkpoint, train

from ..conftest import SHARED_DATA


def tiny_pool(rng, P=3, N=64):
    src = rng.normal(size=(P, N, 3)).astype(np.float32)
    src -= src.mean(1, keepdims=True)
    T = np.stack([make_transform(random_rotation(rng), rng.normal(size=3)) for _ in range(P)])
    tgt = np.einsum("pij,pnj->pni", T[:, :3, :3], src) + T[:, None, :3, 3]
    # the canonical convention: target centred too
    c = tgt.mean(1, keepdims=True)
    tgt = (tgt - c).astype(np.float32)
    T[:, :3, 3] -= c[:, 0]
    labels = np.stack([partner_labels(src[p], tgt[p], T[p], 0.01) for p in range(P)])
    desc = rng.random((P, N, 8)).astype(np.float16)
    return PairPool(src, tgt, T, labels, np.full(P, 0.01, np.float32), desc, desc.copy())


@pytest.mark.parametrize("mode", ["full", "yaw"])
def test_augmentation_keeps_ground_truth(rng, mode):
    pool = tiny_pool(rng)
    assert np.all(pool.labels == np.arange(64))  # exact copies: partner i is i
    batch = augment_batch(pool, np.array([0, 1, 2, 0]), rng, mode)
    src, tgt, T = batch.source, batch.target, batch.T
    moved = np.einsum("bij,bnj->bni", T[:, :3, :3], src.astype(np.float64)) + T[:, None, :3, 3]
    np.testing.assert_allclose(moved, tgt, atol=1e-4)
    np.testing.assert_allclose(src.mean(1), 0, atol=1e-5)
    np.testing.assert_array_equal(batch.labels, pool.labels[[0, 1, 2, 0]])
    # descriptors are invariant: carried over unchanged, as float32
    np.testing.assert_array_equal(batch.source_desc, pool.source_desc[[0, 1, 2, 0]].astype(np.float32))
    np.testing.assert_array_equal(batch.radius, pool.radius[[0, 1, 2, 0]])


def test_outdoor_rotations_are_yaw_with_small_tilt(rng):
    from model.training.data import _rotations

    R = _rotations(rng, 2000, "yaw", 5.0)
    tilt = np.degrees(np.arccos(np.clip(R[:, 2, 2], -1, 1)))  # angle between z and R z
    assert tilt.max() <= 5.0 + 1e-9 and tilt.mean() > 1.0
    yaw = np.degrees(np.arctan2(R[:, 1, 0], R[:, 0, 0]))
    assert yaw.min() < -170 and yaw.max() > 170  # the full circle
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


def test_feature_matching_loss():
    g = torch.Generator().manual_seed(0)
    f = torch.randn(2, 50, 16, generator=g)
    perm = torch.randperm(50, generator=g)
    labels = torch.stack([torch.argsort(perm)] * 2)  # source i matches target position of i
    good, acc = feature_matching_loss(f, f[:, perm], labels, 0.05)
    bad, acc_bad = feature_matching_loss(f, torch.randn(2, 50, 16, generator=g), labels, 0.05)
    assert float(acc) == 1.0 and float(good) < 0.1 < float(bad)
    none, _ = feature_matching_loss(f, f, torch.full((2, 50), -1), 0.05)
    assert float(none) == 0.0


def test_radius_matching_loss_counts_every_partner_within_the_radius():
    """Features that identify each point's place give a low loss and full accuracy even
    when the target is another sample of the surface (no exact partners), and random
    features a high one; points with no partner in the radius do not count."""
    g = torch.Generator().manual_seed(0)
    src = torch.rand(2, 60, 3, generator=g)
    tgt = src + 0.002 * torch.randn(2, 60, 3, generator=g)  # other samples, within the radius
    T = torch.eye(4).expand(2, 4, 4).contiguous()
    radius = torch.full((2,), 0.01)
    f = torch.randn(2, 60, 16, generator=g)
    good, acc = radius_matching_loss(f, f + 0.01 * torch.randn(2, 60, 16, generator=g), src, tgt, T, radius, 0.05)
    bad, acc_bad = radius_matching_loss(f, torch.randn(2, 60, 16, generator=g), src, tgt, T, radius, 0.05)
    assert float(acc) == 1.0 and float(good) < 0.1 < 1.0 < float(bad) and float(acc_bad) < 0.5
    # every target point moved far away: no positives at all, zero loss with a gradient path
    f.requires_grad_(True)
    none, _ = radius_matching_loss(f, f, src, tgt + 10.0, T, radius, 0.05)
    assert float(none) == 0.0
    none.backward()
    # a target point between the radius and the safe band is ignored, not a negative
    tgt2 = src.clone()
    tgt2[:, 1] = src[:, 0] + torch.tensor([0.015, 0.0, 0.0])  # 1.5 radii from source 0
    near, _ = radius_matching_loss(f.detach(), f.detach(), src, tgt2, T, radius, 0.05, safe_factor=2.0)
    tgt2[:, 1] = src[:, 0] + torch.tensor([0.015, 0.0, 0.0])
    f2 = f.detach().clone()
    f2[:, 1] = f2[:, 0]  # a look-alike of source 0's partner in the ignored band
    same, _ = radius_matching_loss(f.detach(), f2, src, tgt2, T, radius, 0.05, safe_factor=2.0)
    counted, _ = radius_matching_loss(f.detach(), f2, src, tgt2, T, radius, 0.05, safe_factor=1.0)
    assert float(same) < float(counted)


def test_pool_grows_in_shards_and_reloads(tmp_path):
    """grow_pool writes one shard per seed block, keeps shards on rerun, and load_pool
    concatenates the current ones with descriptors and radii."""
    paths = grow_pool(tmp_path, "outdoor", 0, 2, shard=1, samples_per_pair=1, log=lambda m: None)
    assert len(paths) == 2 and all(p.exists() for p in paths)
    mtimes = [p.stat().st_mtime_ns for p in paths]
    grow_pool(tmp_path, "outdoor", 0, 2, shard=1, samples_per_pair=1, log=lambda m: None)
    assert [p.stat().st_mtime_ns for p in paths] == mtimes  # nothing regenerated
    pool = load_pool(tmp_path, "outdoor")
    from model.geometry.descriptors import DIM

    assert len(pool) == 2 and pool.source_desc.shape == (2, 1024, DIM) and pool.source_desc.dtype == np.float16
    assert np.all(pool.radius > 0) and np.all(np.isfinite(pool.T))
    assert (pool.labels >= 0).mean() > 0.1  # real partners within the radius
    assert load_pool(tmp_path, "indoor") is None


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    if not (SHARED_DATA / "pairs.json").exists():
        pytest.skip("needs ../shared/data")
    tmp = tmp_path_factory.mktemp("run")
    cfg = load_config(
        None,
        profile="indoor",
        out_dir=tmp / "run",
        data="json",
        data_root=SHARED_DATA / "pairs.json",
        cache_dir=tmp / "cache",
        steps=4,
        batch_size=2,
        val_every=2,
        checkpoint_every=2,
        log_every=1,
        samples_per_pair=1,
        val_pairs=1,
        warmup_steps=1,
        threads=1,
    )
    best = train(cfg, progress=False)
    return cfg, best


def test_training_writes_everything(tiny_run):
    cfg, best = tiny_run
    out = cfg.out_dir
    for name in ("best.pt", "last.pt", "log.csv", "curve.png", "config.json"):
        assert (out / name).exists(), name
    rows = list(csv.DictReader((out / "log.csv").open()))
    assert [int(r["step"]) for r in rows if r["kind"] == "train"] == [1, 2, 3, 4]
    assert sum(r["kind"] == "val" for r in rows) == 2
    assert all(np.isfinite(float(r["total"])) for r in rows if r["kind"] == "train")
    conf = json.loads((out / "config.json").read_text())
    assert conf["train"]["steps"] == 4 and conf["network"]["graph"] == "ball" and len(conf["digest"]) == 16
    net, ckpt = load_checkpoint(best)
    assert ckpt["profile"] == "indoor" and ckpt["step"] in (2, 4)


def test_training_resumes(tiny_run):
    cfg, _ = tiny_run
    more = cfg.model_copy(update={"steps": 6})
    train(more, progress=False)
    rows = list(csv.DictReader((cfg.out_dir / "log.csv").open()))
    steps = [int(r["step"]) for r in rows if r["kind"] == "train"]
    assert steps == [1, 2, 3, 4, 5, 6]  # appended, continued from 4
    _, ckpt = load_checkpoint(cfg.out_dir / "last.pt")
    assert ckpt["step"] == 6


def test_evaluate_plumbing(tiny_run):
    net, _ = load_checkpoint(tiny_run[1])
    cases = real_cases(SHARED_DATA / "pairs.json", motions=2, profiles=["indoor"])[:2]
    assert np.allclose(cases[0].motion, np.eye(4)) and not np.allclose(cases[1].motion, np.eye(4))
    rows = evaluate_cases(cases, {"indoor": TorchEngine(net)}, progress=False)
    assert len(rows) == 2 * len(METHODS)
    assert {r["method"] for r in rows} == {
        "regression",
        "regression+icp",
        "correspondence",
        "correspondence+icp",
        "auto",
        "auto+icp",
        "fpfh",
        "fpfh+icp",
        "hybrid",
        "hybrid+icp",
    }
    # a refusal (the verification's, or hybrid's ambiguity) is a failure without a pose: no fitness, F1 0
    assert all(r["time_ms"] > 0 and 0 <= r["f1"] <= 1 for r in rows)
    assert all(0 <= r["fitness"] <= 1 if np.isfinite(r["fitness"]) else not r["success"] and r["f1"] == 0 for r in rows)
    # the classical candidate registers these two cases whatever a 4-step network says;
    # hybrid keeps the network's pose only when it fits well enough after ICP, else the fitter of the two
    from model.registration.config import RegistrationConfig

    keep = RegistrationConfig().acceptance.hybrid_accept_fitness
    assert all(r["success"] for r in rows if r["method"] == "fpfh+icp")
    assert all(
        r["success"] or not np.isfinite(r["fitness"]) or r["fitness"] >= keep
        for r in rows
        if r["method"] == "hybrid+icp"
    )
    summary = summarise(rows, "real")
    assert all(s["net_solve_ms"] > 0 for s in summary)
    table = markdown_table(summary)
    assert table.count("\n") == 2 + len(METHODS) - 1


def test_evaluate_counts_an_ambiguous_case_as_refused(tiny_run, monkeypatch):
    """A hybrid refusal (no pose: two candidates fit alike) is a failure with F1 0 and no
    fitness, listed as refused in the fitness table; the evaluation goes on."""
    from model.registration.acceptance import Ambiguity
    from model.registration.candidate import no_pose
    from model.registration.solvers import SOLVERS, SolverSpec

    amb = Ambiguity((0.6, 0.55), ("fpfh", "correspondence"), 90.0, 2.0)
    real = SOLVERS["hybrid"]
    monkeypatch.setitem(
        SOLVERS, "hybrid", SolverSpec("hybrid", lambda *a: no_pose("hybrid", ambiguity=amb), real.uses, real.fallback)
    )
    net, _ = load_checkpoint(tiny_run[1])
    cases = real_cases(SHARED_DATA / "pairs.json", motions=1, profiles=["indoor"])[:1]
    rows = evaluate_cases(cases, {"indoor": TorchEngine(net)}, progress=False, methods=("fpfh+icp", "hybrid+icp"))
    refused = next(r for r in rows if r["method"] == "hybrid+icp")
    assert not refused["success"] and refused["f1"] == 0.0 and np.isnan(refused["fitness"])
    assert refused["n_gt_correspondences"] > 0
    sep = {f["method"]: f for f in fitness_separation(rows)}
    assert sep["hybrid+icp"]["refused"] == 1 and sep["hybrid+icp"]["failures"] == 0
    assert sep["fpfh+icp"]["refused"] == 0 and sep["fpfh+icp"]["successes"] == 1


def test_summarise_by_hand():
    rows = [
        {
            "profile": "indoor",
            "method": "m",
            "re_deg": 1.0,
            "te_m": 0.1,
            "success": True,
            "f1": 0.5,
            "time_ms": 10,
            "network_ms": 4,
            "solve_ms": 1,
        },
        {
            "profile": "indoor",
            "method": "m",
            "re_deg": 3.0,
            "te_m": 0.2,
            "success": True,
            "f1": 1.0,
            "time_ms": 30,
            "network_ms": 5,
            "solve_ms": 2,
        },
        {
            "profile": "indoor",
            "method": "m",
            "re_deg": 90.0,
            "te_m": 5.0,
            "success": False,
            "f1": 0.0,
            "time_ms": 20,
            "network_ms": 6,
            "solve_ms": 3,
        },
    ]
    s = summarise(rows, "x")[0]
    assert s["RE_deg"] == 2.0 and s["TE_cm"] == pytest.approx(15.0) and s["RR"] == pytest.approx(2 / 3)
    assert s["F1"] == 0.5 and s["time_ms"] == 20 and s["cases"] == 3 and s["net_solve_ms"] == 7
    assert s["time_p90_ms"] == pytest.approx(28.0) and s["net_solve_p90_ms"] == pytest.approx(8.6)


def test_fitness_separation_by_hand():
    rows = [
        {"profile": "indoor", "method": "m", "success": True, "fitness": 0.8},
        {"profile": "indoor", "method": "m", "success": True, "fitness": 0.6},
        {"profile": "indoor", "method": "m", "success": False, "fitness": 0.3},
        {"profile": "outdoor", "method": "m", "success": True, "fitness": 0.9},
    ]
    sep = {(f["profile"], f["method"]): f for f in fitness_separation(rows)}
    assert sep[("indoor", "m")]["min_fitness_success"] == 0.6 and sep[("indoor", "m")]["max_fitness_failure"] == 0.3
    assert sep[("indoor", "m")]["successes"] == 2 and sep[("indoor", "m")]["failures"] == 1
    assert np.isnan(sep[("outdoor", "m")]["max_fitness_failure"])
