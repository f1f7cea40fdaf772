"""The HTTP contract through the ASGI app (httpx.ASGITransport): every response field,
its shape and type, the /v1 aliases, multipart uploads of every file format, the
probes, metrics and /v1/models, request ids."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from model.geometry import pointio
from model.geometry.transforms import is_rigid, matrix_to_quaternion
from model.registration import SOLVER_NAMES as SOLVERS
from service.codecs import encode_point_array

from .fakes import GateEngine, apply, box_scene, make_settings, oracle_engines, random_motion, running_app

pytestmark = pytest.mark.anyio

FIELDS = {
    "T_target_source",
    "rotation_wxyz",
    "translation",
    "fitness",
    "inlier_rmse",
    "solver",
    "refined",
    "model",
    "timings_ms",
    "request_id",
    "confidence",
    "winner",
    "information",
    "covariance",
    "guess",
    "profile",
}
STAGES = {"decode", "preprocess", "inference", "solve", "refine", "total"}


def check_result(res: dict, solver: str | None = None, refined: bool | None = None) -> np.ndarray:
    assert set(res) == FIELDS, set(res) ^ FIELDS
    T = np.asarray(res["T_target_source"], dtype=np.float64)
    assert T.shape == (4, 4) and is_rigid(T, atol=1e-9)
    q = np.asarray(res["rotation_wxyz"])
    assert q.shape == (4,) and abs(np.linalg.norm(q) - 1) < 1e-9 and q[0] >= 0
    np.testing.assert_allclose(q, matrix_to_quaternion(T[:3, :3]), atol=1e-9)
    assert len(res["translation"]) == 3 and np.allclose(res["translation"], T[:3, 3])
    assert isinstance(res["fitness"], float) and 0.0 <= res["fitness"] <= 1.0
    assert res["inlier_rmse"] is None or (isinstance(res["inlier_rmse"], float) and res["inlier_rmse"] >= 0)
    assert res["solver"] in SOLVERS and isinstance(res["refined"], bool)
    info = np.asarray(res["information"])  # GTSAM Pose3 tangent, docs/information.md
    assert info.shape == (6, 6) and np.allclose(info, info.T, rtol=1e-9, atol=1e-9 * np.abs(info).max())
    assert res["covariance"] is None or np.asarray(res["covariance"]).shape == (6, 6)
    assert res["guess"] is None  # no initial_guess sent (tests/service/test_initial_guess.py)
    assert isinstance(res["confidence"], float) and 0.0 <= res["confidence"] <= 1.0
    assert res["winner"] in ("network", "classical")
    if solver is not None:
        assert res["solver"] == solver
    if refined is not None:
        assert res["refined"] is refined
    assert set(res["model"]) == {"name", "version", "execution_provider"}
    assert all(isinstance(v, str) and v for v in res["model"].values())
    assert set(res["timings_ms"]) == STAGES
    assert all(isinstance(v, float) and v >= 0 for v in res["timings_ms"].values())
    t = res["timings_ms"]
    assert t["total"] >= t["preprocess"] + t["inference"] + t["solve"] + t["refine"] - 1e-3
    assert isinstance(res["request_id"], str) and res["request_id"]
    return T


def make_pair(seed: int, n: int = 4000):
    rng = np.random.default_rng(seed)
    tgt = box_scene(rng, n)
    M = random_motion(rng, 1.0)  # source = M^-1 target, so T_target_source = M
    src = apply(np.linalg.inv(M), tgt)
    return src, tgt, M


async def test_json_register_every_field_and_exact_oracle_pose() -> None:
    engines = oracle_engines()
    src, tgt, T_gt = make_pair(0)
    engines["indoor"].expect(src, tgt, T_gt)
    async with running_app(make_settings(), engines) as (client, app):
        body = {
            "source": encode_point_array(src, compression="zstd"),
            "target": encode_point_array(tgt, compression="lz4"),
            "profile": "indoor",
            "refine": False,
            "solver": "regression",
        }
        r = await client.post("/register", json=body, headers={"X-Request-ID": "abc-123"})
        assert r.status_code == 200, r.text
        assert r.headers["x-request-id"] == "abc-123" and r.headers["content-type"] == "application/json"
        res = r.json()
        T = check_result(res, "regression", False)
        assert res["request_id"] == "abc-123"
        np.testing.assert_allclose(T, T_gt, atol=1e-4)
        assert res["fitness"] > 0.9 and res["inlier_rmse"] < 0.05
        assert res["model"] == {"name": "oracle", "version": "0", "execution_provider": "OracleProvider"}

        # the /v1 alias is the same route; the default solver and refinement apply
        r2 = await client.post("/v1/register", json={k: v for k, v in body.items() if k not in ("solver", "refine")})
        assert r2.status_code == 200, r2.text
        res2 = r2.json()
        check_result(res2, "hybrid", True)  # the indoor default
        assert res2["request_id"] != "abc-123" and len(res2["request_id"]) == 32  # generated
        np.testing.assert_allclose(res2["T_target_source"], T_gt, atol=0.05)


async def test_float16_and_origin() -> None:
    engines = oracle_engines()
    src, tgt, T_gt = make_pair(1)
    s16, t16 = src.astype(np.float16).astype(np.float32), tgt.astype(np.float16).astype(np.float32)
    engines["indoor"].expect(s16, t16, T_gt, source_origin=[1, 1, 1], target_origin=[0, 2, 0])
    async with running_app(make_settings(), engines) as (client, _):
        body = {
            "source": encode_point_array(src, dtype="float16", origin=[1, 1, 1]),
            "target": encode_point_array(tgt, dtype="float16", compression="zstd", origin=[0, 2, 0]),
            "solver": "regression",
            "refine": False,
        }
        r = await client.post("/register", json=body)
        assert r.status_code == 200, r.text
        np.testing.assert_allclose(check_result(r.json()), T_gt, atol=1e-4)


WRITERS = {
    "ply": lambda p, x: pointio.write_ply(p, x),
    "ply_ascii": lambda p, x: pointio.write_ply(p, x, binary=False),
    "pcd": lambda p, x: pointio.write_pcd(p, x),
    "pcd_compressed": lambda p, x: pointio.write_pcd(p, x, encoding="binary_compressed"),
    "npy": lambda p, x: pointio.write_npy(p, x),
    "bin": lambda p, x: pointio.write_bin(p, x),
}


@pytest.mark.parametrize("kind", sorted(WRITERS))
async def test_multipart_every_format(tmp_path: Path, kind: str) -> None:
    engines = oracle_engines()
    src, tgt, T_gt = make_pair(2)
    engines["indoor"].expect(src, tgt, T_gt)
    ext = kind.split("_")[0]
    files = {}
    for name, pts in (("source", src), ("target", tgt)):
        path = tmp_path / f"{name}.{ext}"
        WRITERS[kind](path, pts)
        files[name] = (path.name, path.read_bytes(), "application/octet-stream")
    async with running_app(make_settings(), engines) as (client, _):
        r = await client.post("/register", files=files, data={"solver": "regression", "refine": "false"})
        assert r.status_code == 200, r.text
        np.testing.assert_allclose(check_result(r.json(), "regression", False), T_gt, atol=1e-4)
        if ext != "bin":  # no extension: the format is sniffed from the content (not for KITTI .bin)
            files = {k: ("upload", v[1], v[2]) for k, v in files.items()}
            r = await client.post("/v1/register", files=files, data={"solver": "regression", "refine": "0"})
            assert r.status_code == 200, r.text


async def test_multipart_defaults_like_curl(tmp_path: Path) -> None:
    """`curl -F source=@a.ply -F target=@b.ply http://host/register`: no other field."""
    src, tgt, _ = make_pair(3)
    pointio.write_ply(tmp_path / "a.ply", src)
    pointio.write_ply(tmp_path / "b.ply", tgt)
    async with running_app() as (client, _):
        r = await client.post(
            "/register", files={"source": open(tmp_path / "a.ply", "rb"), "target": open(tmp_path / "b.ply", "rb")}
        )
        assert r.status_code == 200, r.text
        check_result(r.json(), "hybrid", True)  # the indoor default


async def test_batch_results_in_order_with_per_item_errors() -> None:
    engines = oracle_engines()
    pairs = [make_pair(10 + i, 3000) for i in range(3)]
    for s, t, T in pairs:
        engines["indoor"].expect(s, t, T)
    async with running_app(make_settings(), engines) as (client, _):
        items = [
            {"source": encode_point_array(s), "target": encode_point_array(t), "solver": "regression", "refine": False}
            for s, t, _ in pairs
        ]
        bad = dict(items[1], source=dict(items[1]["source"], data="@@@"))
        body = {"pairs": [items[0], bad, items[2], {"source": items[0]["source"]}]}
        for path in ("/register/batch", "/v1/register/batch"):
            r = await client.post(path, json=body, headers={"X-Request-ID": "batch-1"})
            assert r.status_code == 200, r.text
            results = r.json()["results"]
            assert len(results) == 4
            for i in (0, 2):
                assert results[i]["status"] == 200 and results[i]["error"] is None
                res = results[i]["result"]
                np.testing.assert_allclose(check_result(res), pairs[i][2], atol=1e-4)
                assert res["request_id"] == f"batch-1:{i}"
            assert results[1] == {
                "status": 400,
                "result": None,
                "error": {
                    "code": "invalid_base64",
                    "field": "pairs[1].source.data",
                    "message": results[1]["error"]["message"],
                },
            }
            assert results[3]["status"] == 422 and results[3]["error"]["field"] == "pairs[3].target"
        r = await client.post("/register/batch", json={"pairs": []})
        assert r.status_code == 200 and r.json() == {"results": []}


async def test_probes_metrics_models() -> None:
    engines = {"indoor": GateEngine("indoor", block_warmup=True)}
    async with running_app(make_settings(), engines, wait_ready=False) as (client, app):
        # warm-up held: alive but not ready, and work is refused with Retry-After
        assert (await client.get("/healthz")).json() == {"status": "ok"}
        r = await client.get("/readyz")
        assert r.status_code == 503 and r.headers["retry-after"] == "1"
        assert r.json()["error"]["code"] == "not_ready"
        src, tgt, _ = make_pair(4, 2000)
        body = {"source": encode_point_array(src), "target": encode_point_array(tgt)}
        r = await client.post("/register", json=body)
        assert r.status_code == 503 and r.json()["error"]["code"] == "not_ready" and "retry-after" in r.headers
        assert "equigspr_ready 0.0" in (await client.get("/metrics")).text
        engines["indoor"].release()
        await app.state.registrar.wait_ready(10)
        r = await client.get("/readyz")
        assert r.status_code == 200 and r.json() == {"status": "ready", "models": {"indoor": "OracleProvider"}}

        r = await client.post("/register", json=body)
        assert r.status_code == 200, r.text
        r = await client.post("/register", json={**body, "profile": "outdoor"})  # not served by this app
        assert r.status_code == 422 and r.json()["error"]["field"] == "profile"

        m = (await client.get("/metrics")).text
        for needle in (
            'equigspr_http_requests_total{method="POST",route="/register",status="200"} 1.0',
            'equigspr_http_errors_total{code="not_ready",route="/register",status="503"} 1.0',
            'equigspr_http_errors_total{code="profile_unavailable",route="/register",status="422"} 1.0',
            'equigspr_stage_duration_seconds_count{profile="indoor",stage="inference"} 1.0',
            'equigspr_microbatch_size_count{profile="indoor"} 1.0',
            "equigspr_http_requests_in_flight",
            "equigspr_http_request_duration_seconds_bucket",
            "equigspr_ready 1.0",
            'equigspr_model_info{execution_provider="OracleProvider"',
            "process_resident_memory_bytes",
        ):
            assert needle in m, needle
        r = await client.get("/v1/models")
        assert r.status_code == 200
        model = r.json()["models"]["indoor"]
        assert model["name"] == "oracle" and model["execution_provider"] == "OracleProvider"
        assert {"version", "voxel_size", "n_points", "k", "providers", "requested_providers", "metadata"} <= set(model)


async def test_access_log_is_one_json_line_per_request(capsys: pytest.CaptureFixture) -> None:
    async with running_app(make_settings(log_level="INFO")) as (client, _):
        capsys.readouterr()
        src, tgt, _ = make_pair(5, 2000)
        r = await client.post(
            "/register",
            json={"source": encode_point_array(src), "target": encode_point_array(tgt)},
            headers={"X-Request-ID": "log-me"},
        )
        assert r.status_code == 200
        await client.post("/register", json={"nope": 1}, headers={"X-Request-ID": "bad one!"})  # unsafe id: replaced
    lines = [json.loads(x) for x in capsys.readouterr().err.splitlines() if x.startswith("{")]
    access = [x for x in lines if x["logger"] == "equigspr.access"]
    ok = [x for x in access if x["request_id"] == "log-me"]
    assert len(ok) == 1
    assert ok[0]["route"] == "/register" and ok[0]["status"] == 200 and set(ok[0]["timings_ms"]) == STAGES
    bad = [x for x in access if x["status"] == 422]
    assert len(bad) == 1 and bad[0]["request_id"] != "bad one!" and bad[0]["error_code"] == "missing_field"


async def test_openapi_describes_both_body_types() -> None:
    """One content type per operation (generated clients get one body type each):
    /register is JSON, /register/upload multipart, both also under /v1."""
    async with running_app() as (client, _):
        doc = (await client.get("/openapi.json")).json()
        for prefix in ("", "/v1"):
            assert set(doc["paths"][f"{prefix}/register"]["post"]["requestBody"]["content"]) == {"application/json"}
            upload = doc["paths"][f"{prefix}/register/upload"]["post"]["requestBody"]["content"]
            assert set(upload) == {"multipart/form-data"}
        schemas = doc["components"]["schemas"]
        assert {"RegisterRequest", "PointArray", "RegisterUpload", "BatchRequest", "RegisterResponse"} <= set(schemas)
        assert set(schemas["PointArray"]["properties"]) == {"data", "dtype", "count", "compression", "origin"}
        assert set(schemas["RegisterResponse"]["properties"]) == FIELDS
