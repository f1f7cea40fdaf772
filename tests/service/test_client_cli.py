"""The command-line tools (service/client_cli.py): register, batch, odometry.

They run as functions (``client_cli.main([...])``) against the stub service of
test_client.py, served by a real uvicorn on 127.0.0.1; the stub answers the exact
centroid-alignment translation, so every transform can be checked exactly.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from model.geometry.pointio import read_points, write_bin, write_npy, write_ply
from model.geometry.preprocess import clean_points
from model.geometry.transforms import make_transform, yaw_rotation
from service import client_cli
from service.client_batch import read_done, read_manifest
from service.client_trajectory import chain_poses, trajectory_drift, write_kitti_poses
from tests.service.test_client import LoopbackServer, StubState, centroid_transform, make_stub_app


@pytest.fixture(scope="module")
def stub_server():
    state = StubState()
    server = LoopbackServer(make_stub_app(state)).start()
    yield server, state
    server.stop()


@pytest.fixture
def stub(stub_server):
    server, state = stub_server
    state.reset()
    yield server, state
    state.reset()


def lines(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines()]


def synthetic_pairs(folder: Path, n: int) -> list[tuple[str, str, np.ndarray, np.ndarray]]:
    """n pairs of .npy clouds with distinct sizes (the stub's record tells them apart)."""
    out = []
    rng = np.random.default_rng(7)
    for k in range(n):
        src = rng.normal(size=(100 + k, 3)).astype(np.float32)
        tgt = (rng.normal(size=(200 + k, 3)) + k).astype(np.float32)
        write_npy(folder / f"s{k}.npy", src)
        write_npy(folder / f"t{k}.npy", tgt)
        out.append((f"s{k}.npy", f"t{k}.npy", src, tgt))
    return out


# ----------------------------------------------------------------------------------
# Manifests and the results file
# ----------------------------------------------------------------------------------


def test_read_manifest_csv_and_jsonl(tmp_path: Path) -> None:
    (tmp_path / "m.csv").write_text("target,source,id,profile\nb.ply,a.ply,,\nd.bin,/abs/c.bin,p2,outdoor\n\n")
    pairs = read_manifest(tmp_path / "m.csv", default_profile="indoor")
    assert [p.id for p in pairs] == ["a.ply|b.ply", "p2"]
    assert [p.profile for p in pairs] == ["indoor", "outdoor"]
    assert pairs[0].source_path == tmp_path / "a.ply" and pairs[1].source_path == Path("/abs/c.bin")
    (tmp_path / "m.jsonl").write_text(
        '{"source": "x/a.ply", "target": "b.ply"}\n\n{"source": "c", "target": "d", "id": 7, "profile": "outdoor"}\n'
    )
    pairs = read_manifest(tmp_path / "m.jsonl", default_profile="outdoor")
    assert [p.id for p in pairs] == ["x/a.ply|b.ply", "7"] and pairs[0].profile == "outdoor"
    assert pairs[0].source_path == tmp_path / "x" / "a.ply"
    (tmp_path / "dup.csv").write_text("source,target\na,b\na,b\n")
    with pytest.raises(ValueError, match="duplicate id"):
        read_manifest(tmp_path / "dup.csv")
    (tmp_path / "bad.csv").write_text("src,tgt\na,b\n")
    with pytest.raises(ValueError, match="source"):
        read_manifest(tmp_path / "bad.csv")
    (tmp_path / "prof.csv").write_text("source,target,profile\na,b,underwater\n")
    with pytest.raises(ValueError, match="profile"):
        read_manifest(tmp_path / "prof.csv")


def test_read_done_repairs_an_incomplete_last_line(tmp_path: Path) -> None:
    out = tmp_path / "r.jsonl"
    out.write_text('{"id": "a", "ok": true}\n{"id": "b", "ok": false}\n{"id": "c", "ok": tr')
    done = read_done(out)
    assert set(done) == {"a", "b"}
    assert out.read_text() == '{"id": "a", "ok": true}\n{"id": "b", "ok": false}\n'
    assert read_done(tmp_path / "missing.jsonl") == {}


# ----------------------------------------------------------------------------------
# batch
# ----------------------------------------------------------------------------------


def test_batch_over_the_real_pairs_through_uvicorn(stub, real_pairs, tmp_path: Path, capsys) -> None:
    server, state = stub
    manifest = tmp_path / "pairs.csv"
    # relative paths, resolved against the manifest's folder
    rows = [
        f"{os.path.relpath(p['source_path'], tmp_path)},{os.path.relpath(p['target_path'], tmp_path)},"
        f"{p['profile']},{p['id']}"
        for p in real_pairs
    ]
    manifest.write_text("source,target,profile,id\n" + "\n".join(rows) + "\n")
    out = tmp_path / "results.jsonl"
    rc = client_cli.main(
        ["batch", str(manifest), "--url", server.url, "--concurrency", "3", "--out", str(out), "--no-progress"]
    )
    assert rc == 0
    recs = {r["id"]: r for r in lines(out)}
    assert set(recs) == {p["id"] for p in real_pairs} and len(lines(out)) == len(real_pairs)
    for p in real_pairs:
        r = recs[p["id"]]
        assert r["ok"] and r["profile"] == p["profile"] and r["latency_ms"] > 0
        src = clean_points(read_points(p["source_path"]))
        tgt = clean_points(read_points(p["target_path"]))
        assert r["result"]["T_target_source"] == centroid_transform(src, tgt).tolist()  # exact
    assert sorted(q["source_count"] for q in state.registered) == sorted(
        len(clean_points(read_points(p["source_path"]))) for p in real_pairs
    )
    text = capsys.readouterr().out
    assert f"succeeded {len(real_pairs)}" in text and "failed 0" in text
    assert "p50" in text and "p95" in text and "pairs/s" in text


def test_batch_resumes_after_an_interrupted_run(stub, tmp_path: Path, capsys) -> None:
    server, state = stub
    pairs = synthetic_pairs(tmp_path, 6)
    manifest = tmp_path / "m.jsonl"
    manifest.write_text("".join(json.dumps({"source": s, "target": t}) + "\n" for s, t, _, _ in pairs))
    out = tmp_path / "out" / "results.jsonl"
    args = ["batch", str(manifest), "--url", server.url, "--concurrency", "2", "--out", str(out), "--no-progress"]
    # the first run stops after 3 pairs (as a killed run would, minus the pairs in flight)
    assert client_cli.main(args + ["--limit", "3"]) == 0
    first = lines(out)
    assert len(first) == 3
    sent_first = {q["source_count"] for q in state.registered}
    assert len(sent_first) == 3
    # an interrupted write: half a record at the end of the file
    with open(out, "a") as fh:
        fh.write('{"id": "s5.npy|t5.npy", "ok": tr')
    state.requests.clear()
    assert client_cli.main(args) == 0
    sent_second = [q["source_count"] for q in state.registered]
    # only the missing pairs were sent, each once
    assert sorted(sent_second) == sorted({100 + k for k in range(6)} - sent_first)
    recs = lines(out)
    ids = [r["id"] for r in recs]
    assert sorted(ids) == sorted(f"{s}|{t}" for s, t, _, _ in pairs)  # every pair exactly once
    for s, t, src, tgt in pairs:
        r = next(r for r in recs if r["id"] == f"{s}|{t}")
        assert r["ok"] and r["result"]["T_target_source"] == centroid_transform(src, tgt).tolist()
    assert "3 already done" in capsys.readouterr().out
    # a third run has nothing left to do
    state.requests.clear()
    assert client_cli.main(args) == 0 and state.requests == []


def test_batch_killed_midway_keeps_what_it_wrote(stub, tmp_path: Path) -> None:
    """Ctrl-C (a real SIGINT to this process) while the third pair is in flight: the
    finished pairs are on disk, the summary says interrupted, and a rerun sends only
    the pairs that are not in the output."""
    import signal

    import httpx

    from service.client_batch import run_batch
    from tests.service.test_client import ok_body

    server, state = stub
    pairs = synthetic_pairs(tmp_path, 5)
    manifest = tmp_path / "m.csv"
    manifest.write_text("source,target\n" + "".join(f"{s},{t}\n" for s, t, _, _ in pairs))
    out = tmp_path / "r.jsonl"
    served = {"n": 0}

    def handler(request: httpx.Request) -> httpx.Response:
        served["n"] += 1
        if served["n"] == 3:
            signal.raise_signal(signal.SIGINT)  # asyncio.run turns it into a cancellation
        return httpx.Response(200, json=ok_body())

    # Python's own Ctrl-C handling, even where SIGINT is ignored (a background job)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        summary = run_batch(
            manifest, "http://mock", out, concurrency=1, progress=False, transport=httpx.MockTransport(handler)
        )
    finally:
        signal.signal(signal.SIGINT, previous)
    assert summary.interrupted and served["n"] == 3
    first = lines(out)
    assert 2 <= len(first) <= 3 and all(r["ok"] for r in first) and summary.succeeded == len(first)
    done = {r["source"] for r in first}
    assert client_cli.main(["batch", str(manifest), "--url", server.url, "--out", str(out), "--no-progress"]) == 0
    assert sorted(q["source_count"] for q in state.registered) == sorted(
        100 + k for k in range(5) if f"s{k}.npy" not in done
    )
    assert sorted(r["id"] for r in lines(out)) == sorted(f"{s}|{t}" for s, t, _, _ in pairs)


def test_batch_retries_a_server_that_first_answers_503(stub, tmp_path: Path) -> None:
    server, state = stub
    pairs = synthetic_pairs(tmp_path, 3)
    (tmp_path / "m.csv").write_text("source,target\n" + "".join(f"{s},{t}\n" for s, t, _, _ in pairs))
    state.overload_first = 2
    out = tmp_path / "r.jsonl"
    rc = client_cli.main(
        [
            "batch",
            str(tmp_path / "m.csv"),
            "--url",
            server.url,
            "--concurrency",
            "1",
            "--out",
            str(out),
            "--no-progress",
            "--retries",
            "4",
        ]
    )
    assert rc == 0
    recs = lines(out)
    assert len(recs) == 3 and all(r["ok"] for r in recs)
    assert sum(r["attempts"] for r in recs) == 5  # 3 pairs + 2 retries
    assert [q["answered"] for q in state.requests].count(503) == 2


def test_batch_records_failures_and_goes_on(stub, tmp_path: Path, capsys) -> None:
    server, state = stub
    pairs = synthetic_pairs(tmp_path, 2)
    write_npy(tmp_path / "tiny.npy", np.ones((2, 3), np.float32))
    rows = [f"{s},{t}" for s, t, _, _ in pairs] + ["tiny.npy,t0.npy", "nope.ply,t0.npy"]
    (tmp_path / "m.csv").write_text("source,target\n" + "\n".join(rows) + "\n")
    out = tmp_path / "r.jsonl"
    args = ["batch", str(tmp_path / "m.csv"), "--url", server.url, "--out", str(out), "--no-progress"]
    assert client_cli.main(args) == 1  # some pairs failed
    recs = {r["id"]: r for r in lines(out)}
    assert len(recs) == 4
    assert recs["s0.npy|t0.npy"]["ok"] and recs["s1.npy|t1.npy"]["ok"]
    tiny = recs["tiny.npy|t0.npy"]
    assert not tiny["ok"] and tiny["error"]["status"] == 422 and tiny["error"]["code"] == "too_few_points"
    assert tiny["error"]["field"] == "source" and "fewer than 3" in tiny["error"]["message"]
    missing = recs["nope.ply|t0.npy"]
    assert not missing["ok"] and missing["error"]["code"] == "invalid_file"
    text = capsys.readouterr().out
    assert "succeeded 2" in text and "failed 2" in text and "422 too_few_points" in text and "invalid_file" in text
    # a plain rerun sends nothing, but does not hide the failures still in the output:
    # it exits 1, says how many remain and how to retry them
    state.requests.clear()
    assert client_cli.main(args) == 1 and state.requests == []
    text = capsys.readouterr().out
    assert "4 already done, 0 run now" in text
    assert "2 pair(s) skipped as done had failed in an earlier run" in text and "tiny.npy|t0.npy: 422" in text
    assert "2 pair(s) of the manifest have no result, only a failure" in text and "--retry-failed" in text
    write_npy(tmp_path / "tiny.npy", np.ones((50, 3), np.float32) * np.arange(50, dtype=np.float32)[:, None])
    assert client_cli.main(args + ["--retry-failed"]) == 1  # nope.ply still missing
    recs = lines(out)
    assert sorted(r["id"] for r in recs) == sorted(
        ["s0.npy|t0.npy", "s1.npy|t1.npy", "tiny.npy|t0.npy", "nope.ply|t0.npy"]
    )
    assert next(r for r in recs if r["id"] == "tiny.npy|t0.npy")["ok"]
    assert "1 pair(s) of the manifest have no result" in capsys.readouterr().out
    # once the last failure is retried with success, nothing is left: exit 0, and 0 again
    write_ply(tmp_path / "nope.ply", np.ones((50, 3), np.float32) * np.arange(50, dtype=np.float32)[:, None])
    assert client_cli.main(args + ["--retry-failed"]) == 0
    assert all(r["ok"] for r in lines(out)) and len(lines(out)) == 4
    assert client_cli.main(args) == 0


def test_batch_needs_a_url() -> None:
    with pytest.raises(SystemExit):
        client_cli.main(["batch", "m.csv"])


# ----------------------------------------------------------------------------------
# register
# ----------------------------------------------------------------------------------


def test_register_through_the_service_prints_the_result(stub, tmp_path: Path, capsys) -> None:
    server, state = stub
    ((s, t, src, tgt),) = synthetic_pairs(tmp_path, 1)
    rc = client_cli.main(
        [
            "register",
            str(tmp_path / s),
            str(tmp_path / t),
            "--url",
            server.url,
            "--json",
            "--profile",
            "outdoor",
            "--no-refine",
            "--solver",
            "regression",
            "--plot",
            str(tmp_path / "overlay.png"),
        ]
    )
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert res["T_target_source"] == centroid_transform(src, tgt).tolist()
    assert res["refined"] is False and res["solver"] == "regression"
    assert state.registered[0]["profile"] == "outdoor"
    png = (tmp_path / "overlay.png").read_bytes()
    assert png.startswith(b"\x89PNG") and len(png) > 5000
    assert client_cli.main(["register", str(tmp_path / s), str(tmp_path / t), "--url", server.url]) == 0
    text = capsys.readouterr().out
    assert "T_target_source =" in text and "fitness" in text and "timings_ms" in text
    assert client_cli.main(["register", str(tmp_path / "nope.ply"), str(tmp_path / t), "--url", server.url]) == 1


def test_register_in_process_without_url(tmp_path: Path, capsys) -> None:
    from tests.service.test_client import _small_pair

    src, tgt = _small_pair()
    write_npy(tmp_path / "s.npy", src)
    write_npy(tmp_path / "t.npy", tgt)
    rc = client_cli.main(
        [
            "register",
            str(tmp_path / "s.npy"),
            str(tmp_path / "t.npy"),
            "--json",
            "--threads",
            "1",
            "--plot",
            str(tmp_path / "o.png"),
        ]
    )
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    T = np.asarray(res["T_target_source"])
    assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])
    assert res["model"]["execution_provider"].endswith("ExecutionProvider") and "n_correspondences" in res
    assert (tmp_path / "o.png").read_bytes().startswith(b"\x89PNG")


# ----------------------------------------------------------------------------------
# odometry
# ----------------------------------------------------------------------------------


def test_chain_poses_and_drift() -> None:
    steps = [make_transform(yaw_rotation(0.05 * k), [1.0, 0.1 * k, 0.0]) for k in range(4)]
    poses = chain_poses(steps)
    assert poses.shape == (5, 4, 4) and np.array_equal(poses[0], np.eye(4))
    np.testing.assert_allclose(poses[2], steps[0] @ steps[1])
    d = trajectory_drift(poses, poses)
    assert d["final_translation_m"] < 1e-12 and d["final_rotation_deg"] < 1e-6 and d["ate_rmse_m"] < 1e-12
    off = poses.copy()
    off[1:, 0, 3] += 0.5  # one step half a metre too long
    d = trajectory_drift(off, poses)
    assert abs(d["final_translation_m"] - 0.5) < 1e-9 and abs(d["step_translation_max_m"] - 0.5) < 1e-9


def test_odometry_through_the_service(stub, tmp_path: Path, capsys) -> None:
    server, state = stub
    rng = np.random.default_rng(11)
    world = rng.uniform(-20, 20, size=(3000, 3)).astype(np.float32)
    t = np.array([[1.3 * k, 0.1 * k * k, 0.02 * k] for k in range(5)])
    scans = tmp_path / "velodyne"
    scans.mkdir()
    for k in range(5):  # scan k sees the world from position t_k (pure translation)
        write_bin(scans / f"{k:06d}.bin", world - t[k].astype(np.float32))
    (scans / "notes.txt").write_text("ignored by --glob")
    gt = np.stack([make_transform(np.eye(3), tk) for tk in t])
    write_kitti_poses(tmp_path / "gt.txt", gt)
    out = tmp_path / "poses.txt"
    rc = client_cli.main(
        [
            "odometry",
            str(scans),
            "--url",
            server.url,
            "--out",
            str(out),
            "--gt",
            str(tmp_path / "gt.txt"),
            "--plot",
            str(tmp_path / "traj.png"),
            "--no-progress",
        ]
    )
    assert rc == 0
    vals = np.loadtxt(out)
    assert vals.shape == (5, 12)
    np.testing.assert_array_equal(vals[0], np.eye(4)[:3].reshape(-1))
    np.testing.assert_allclose(vals[:, [3, 7, 11]], t - t[0], atol=1e-4)
    # each request had scan k+1 as the source and scan k as the target
    assert all(q["profile"] == "outdoor" for q in state.registered) and len(state.registered) == 4
    text = capsys.readouterr().out
    assert "drift vs gt.txt" in text and "ATE RMSE 0.000 m" in text
    assert (tmp_path / "traj.png").read_bytes().startswith(b"\x89PNG")


def test_odometry_in_process_runs_the_shipped_model(tmp_path: Path, capsys) -> None:
    rng = np.random.default_rng(12)
    ground = np.c_[rng.uniform(-15, 15, 4000), rng.uniform(-15, 15, 4000), np.zeros(4000)]
    wall = np.c_[rng.uniform(-15, 15, 1500), np.full(1500, 8.0), rng.uniform(0, 3, 1500)]
    world = np.concatenate([ground, wall]).astype(np.float32)
    for k in range(2):
        write_npy(tmp_path / f"{k}.npy", world - np.float32([0.5 * k, 0, 0]))
    out = tmp_path / "p.txt"
    rc = client_cli.main(
        [
            "odometry",
            str(tmp_path),
            "--glob",
            "*.npy",
            "--out",
            str(out),
            "--no-progress",
            "--threads",
            "1",
            "--no-refine",
        ]
    )
    assert rc == 0
    assert np.loadtxt(out).shape == (2, 12) and "in-process" in capsys.readouterr().out
