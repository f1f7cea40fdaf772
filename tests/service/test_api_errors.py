"""Every bad input -> the right 4xx in the error shape with the field named; body limit
(413), API key (401), overload (503 + Retry-After), internal errors (500, logged, the
process and the other requests unharmed)."""

from __future__ import annotations

import asyncio
import base64
import json
from pathlib import Path

import numpy as np
import pytest
import zstandard

from model.geometry import pointio
from service.codecs import encode_point_array

from .fakes import (
    NO_FITNESS_FLOOR,
    GateEngine,
    PoisonEngine,
    apply,
    box_scene,
    make_settings,
    random_motion,
    running_app,
)

pytestmark = pytest.mark.anyio

RNG = np.random.default_rng(7)
TGT = box_scene(RNG, 3000)
SRC = apply(np.linalg.inv(random_motion(RNG, 0.5)), TGT)  # one scene: a registrable pair
GOOD = {"source": encode_point_array(SRC), "target": encode_point_array(TGT)}


def check_error(r, status: int, code: str | None = None, field: str | None = "?") -> dict:
    assert r.status_code == status, (r.status_code, r.text)
    body = r.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message", "field"}, body
    err = body["error"]
    assert isinstance(err["message"], str) and err["message"]
    if code is not None:
        assert err["code"] == code, err
    if field != "?":
        assert err["field"] == field, err
    assert "x-request-id" in r.headers
    return err


def with_source(**changes) -> dict:
    return {**GOOD, "source": {**GOOD["source"], **changes}}


def b64(raw: bytes) -> str:
    return base64.b64encode(raw).decode()


def nan_cloud(value: float) -> dict:
    pts = SRC.copy()
    pts[5] = value
    return encode_point_array(pts)


RAW = SRC.tobytes()

JSON_CASES = {
    "bad base64": (with_source(data="not base64 !"), 400, "invalid_base64", "source.data"),
    "corrupt zstd": (
        with_source(compression="zstd", data=b64(b"\x28\xb5\x2f\xfd" + b"junk" * 10)),
        400,
        "decompression_failed",
        "source.data",
    ),
    "claims lz4, is raw": (with_source(compression="lz4"), 400, "decompression_failed", "source.data"),
    "count too large": (with_source(count=3001), 400, "count_mismatch", "source.data"),
    "count too small": (with_source(count=2999), 400, "count_mismatch", "source.data"),
    "odd byte length": (with_source(data=b64(RAW[:-2]), count=3000), 400, "byte_length", "source.data"),
    "odd decompressed length": (
        with_source(data=b64(zstandard.ZstdCompressor().compress(RAW[:-2])), compression="zstd"),
        400,
        "byte_length",
        "source.data",
    ),
    "NaN": ({**GOOD, "target": nan_cloud(np.nan)}, 422, "non_finite", "target.data"),
    "Inf": ({**GOOD, "target": nan_cloud(np.inf)}, 422, "non_finite", "target.data"),
    "too few points": (
        {**GOOD, "target": encode_point_array(np.zeros((10, 3), np.float32) + 1)},
        422,
        "too_few_points",
        "target.data",
    ),
    "zero points": (with_source(data="", count=0), 422, "too_few_points", "source.data"),
    "too many points": (with_source(count=10**7), 422, "too_many_points", "source.count"),
    "negative count": (with_source(count=-1), 422, None, "source.count"),
    "unknown dtype": (with_source(dtype="float64"), 422, "invalid_choice", "source.dtype"),
    "unknown compression": (with_source(compression="gzip"), 422, "invalid_choice", "source.compression"),
    "unknown profile": ({**GOOD, "profile": "underwater"}, 422, "invalid_choice", "profile"),
    "unknown solver": ({**GOOD, "solver": "magic"}, 422, "invalid_choice", "solver"),
    "refine not bool": ({**GOOD, "refine": "sometimes"}, 422, None, "refine"),
    "missing target": ({"source": GOOD["source"]}, 422, "missing_field", "target"),
    "missing data": ({**GOOD, "source": {"count": 3}}, 422, "missing_field", "source.data"),
    "unknown field": ({**GOOD, "colour": "red"}, 422, "unknown_field", "colour"),
    "origin NaN": (with_source(origin=[0, float("nan"), 0]), 422, None, "source.origin[1]"),
    "origin length": (with_source(origin=[0, 0]), 422, None, "source.origin"),
    "source not object": ({**GOOD, "source": [1, 2, 3]}, 422, None, "source"),
    "body not object": ([1, 2], 422, None, None),
    "coordinate out of range": (
        {**GOOD, "target": encode_point_array(TGT + 5e6)},
        422,
        "coordinate_out_of_range",
        "target.data",
    ),
}


async def test_json_bad_inputs() -> None:
    async with running_app() as (client, _):
        for name, (body, status, code, field) in JSON_CASES.items():
            r = await client.post(
                "/register", content=json.dumps(body, allow_nan=True), headers={"content-type": "application/json"}
            )
            try:
                check_error(r, status, code, field)
            except AssertionError as exc:
                raise AssertionError(f"case {name!r}: {exc}") from None
        # the same inputs inside a batch: per-item errors, the field under pairs[i]
        bodies = [v[0] for v in JSON_CASES.values() if isinstance(v[0], dict)] + [GOOD]
        r = await client.post(
            "/register/batch",
            content=json.dumps({"pairs": bodies}, allow_nan=True),
            headers={"content-type": "application/json"},
        )
        # too many for the default limit of 16: refused as a whole
        check_error(r, 422, "too_many_pairs", "pairs")
        for start in range(0, len(bodies), 16):
            chunk = bodies[start : start + 16]
            r = await client.post(
                "/register/batch",
                content=json.dumps({"pairs": chunk}, allow_nan=True),
                headers={"content-type": "application/json"},
            )
            assert r.status_code == 200, r.text
            for j, item in enumerate(r.json()["results"]):
                i = start + j
                if i == len(bodies) - 1:
                    assert item["status"] == 200
                    continue
                name, (_, status, code, field) = [(k, v) for k, v in JSON_CASES.items() if isinstance(v[0], dict)][i]
                assert item["status"] == status and item["result"] is None, (name, item)
                assert item["error"]["field"] == (f"pairs[{j}].{field}" if field else f"pairs[{j}]"), (name, item)
                if code:
                    assert item["error"]["code"] == code, (name, item)


async def test_malformed_requests() -> None:
    async with running_app() as (client, _):
        check_error(
            await client.post("/register", content=b'{"source": ', headers={"content-type": "application/json"}),
            400,
            "invalid_json",
            None,
        )
        check_error(
            await client.post("/register", content=b"\xff\xfe", headers={"content-type": "application/json"}),
            400,
            "invalid_json",
            None,
        )
        check_error(
            await client.post("/register", content=b"source=1", headers={"content-type": "text/plain"}),
            415,
            "unsupported_media_type",
            None,
        )
        check_error(
            await client.post(
                "/register", content=b"x=1", headers={"content-type": "application/x-www-form-urlencoded"}
            ),
            415,
        )
        check_error(
            await client.post("/register/batch", files={"source": ("a.ply", b"x")}), 415, "unsupported_media_type"
        )
        check_error(await client.post("/register/batch", json={"pairs": "all"}), 422, None, "pairs")
        check_error(await client.post("/register/batch", json={"pears": []}), 422, None, "pairs")
        check_error(await client.get("/nowhere"), 404, "not_found", None)
        check_error(await client.get("/register"), 405, "method_not_allowed", None)
        check_error(await client.delete("/v1/models"), 405, "method_not_allowed", None)
        # a multipart body that ends before its closing boundary was cut short: 400, not a missing file
        err = check_error(
            await client.post(
                "/register", content=b"--x\r\nbroken", headers={"content-type": "multipart/form-data; boundary=x"}
            ),
            400,
            "invalid_multipart",
            None,
        )
        assert "closing boundary" in err["message"]
        check_error(
            await client.post("/register", content=b"--x\r\nbroken", headers={"content-type": "multipart/form-data"}),
            400,
            "invalid_multipart",
            None,
        )


def files_of(tmp_path: Path, src: np.ndarray = SRC, tgt: np.ndarray = TGT, ext: str = "ply") -> dict:
    out = {}
    for name, pts in (("source", src), ("target", tgt)):
        p = tmp_path / f"{name}.{ext}"
        {"ply": pointio.write_ply, "pcd": pointio.write_pcd, "npy": pointio.write_npy, "bin": pointio.write_bin}[ext](
            p, pts
        )
        out[name] = (p.name, p.read_bytes(), "application/octet-stream")
    return out


async def test_multipart_bad_inputs(tmp_path: Path) -> None:
    good = files_of(tmp_path)
    ply = good["source"][1]
    async with running_app() as (client, _):

        async def post(files, data=None):
            return await client.post("/register", files=files, data=data or {})

        check_error(await post({**good, "source": ("a.ply", b"", "x")}), 400, "empty_file", "source")
        check_error(await post({**good, "target": ("t.xyz", b"1 2 3\n4 5 6\n", "x")}), 415, "unknown_format", "target")
        check_error(
            await post({**good, "target": ("blob", b"\x00\x01\x02garbage", "x")}), 415, "unknown_format", "target"
        )
        check_error(await post({**good, "source": ("a.ply", ply[: len(ply) // 2], "x")}), 400, "invalid_file", "source")
        check_error(
            await post({**good, "source": ("a.pcd", b"VERSION 0.7\nFIELDS x y\n", "x")}), 400, "invalid_file", "source"
        )
        check_error(await post({**good, "source": ("a.bin", b"\0" * 15, "x")}), 400, "invalid_file", "source")
        check_error(
            await post({**good, "source": ("a.npy", b"\x93NUMPY\x01\x00garbage", "x")}), 400, "invalid_file", "source"
        )
        check_error(await post({"source": good["source"]}), 422, "missing_field", "target")
        # a part named source is the file, with or without a filename: here not a point cloud
        check_error(await post({"target": good["target"]}, {"source": "inline text"}), 415, "unknown_format", "source")
        check_error(await post(good, {"profile": "moon"}), 422, "invalid_choice", "profile")
        check_error(await post(good, {"solver": "magic"}), 422, "invalid_choice", "solver")
        check_error(await post(good, {"refine": "perhaps"}), 422, None, "refine")
        check_error(await post(good, {"colour": "red"}), 422, "unknown_field", "colour")
        few = files_of(tmp_path, SRC, np.ones((5, 3), np.float32), "npy")
        check_error(await post(few), 422, "too_few_points", "target")
        # NaN rows in files are invalid returns (PCL's convention), dropped by preprocessing
        nan_src = SRC.copy()
        nan_src[:100] = np.nan
        r = await post(files_of(tmp_path, nan_src, TGT, "pcd"))
        assert r.status_code == 200, r.text


async def test_too_many_points_and_body_limit(tmp_path: Path) -> None:
    settings = make_settings(max_points=2000, max_body_bytes=200_000)
    async with running_app(settings) as (client, _):
        check_error(await client.post("/register", json=GOOD), 422 if len(json.dumps(GOOD)) < 200_000 else 413)
        small = {"source": encode_point_array(SRC[:2500]), "target": encode_point_array(TGT[:1500])}
        check_error(await client.post("/register", json=small), 422, "too_many_points", "source.count")
        files = files_of(tmp_path, SRC[:2500], TGT[:1500], "bin")
        check_error(await client.post("/register", files=files), 422, "too_many_points", "source")

        big = json.dumps(
            {"source": encode_point_array(SRC), "target": encode_point_array(np.tile(TGT, (5, 1)))}
        ).encode()
        assert len(big) > 200_000
        # declared length over the limit: refused before reading
        check_error(
            await client.post("/register", content=big, headers={"content-type": "application/json"}),
            413,
            "body_too_large",
            None,
        )

        # no Content-Length (chunked): refused once the streamed bytes pass the limit
        sent = 0

        async def stream():
            nonlocal sent
            for i in range(0, len(big), 16384):
                sent += 16384
                yield big[i : i + 16384]

        r = await client.post("/register", content=stream(), headers={"content-type": "application/json"})
        check_error(r, 413, "body_too_large", None)
        r = await client.post("/register/batch", content=stream(), headers={"content-type": "application/json"})
        check_error(r, 413, "body_too_large", None)
        boundary = b"BOUNDARY"
        mp = (
            b'--BOUNDARY\r\nContent-Disposition: form-data; name="source"; filename="a.bin"\r\n\r\n'
            + b"\0" * 400_000
            + b"\r\n--BOUNDARY--\r\n"
        )

        async def mp_stream():
            for i in range(0, len(mp), 65536):
                yield mp[i : i + 65536]

        r = await client.post(
            "/register",
            content=mp_stream(),
            headers={"content-type": "multipart/form-data; boundary=" + boundary.decode()},
        )
        check_error(r, 413, "body_too_large", None)
        assert (await client.get("/healthz")).status_code == 200


async def test_api_key() -> None:
    async with running_app(make_settings(api_key="s3cret")) as (client, _):
        for path, method in (
            ("/register", "post"),
            ("/v1/register", "post"),
            ("/register/batch", "post"),
            ("/v1/models", "get"),
        ):
            kwargs = {"json": GOOD} if method == "post" else {}
            r = await getattr(client, method)(path, **kwargs)
            check_error(r, 401, "unauthorized", None)
            assert r.headers["www-authenticate"] == "Bearer"
            r = await getattr(client, method)(path, headers={"Authorization": "Bearer wrong"}, **kwargs)
            check_error(r, 401, "unauthorized", None)
            r = await getattr(client, method)(path, headers={"Authorization": "Basic s3cret"}, **kwargs)
            check_error(r, 401, "unauthorized", None)
        ok = {"Authorization": "Bearer s3cret"}
        assert (await client.post("/register", json=GOOD, headers=ok)).status_code == 200
        assert (await client.get("/v1/models", headers=ok)).status_code == 200
        for path in ("/healthz", "/readyz", "/metrics", "/openapi.json"):  # open for probes and scrapers
            assert (await client.get(path)).status_code == 200, path


async def test_overload_gives_503_with_retry_after() -> None:
    """One slot (max_in_flight=1): a second request queues for it, a third finds the queue
    full and gets 503 with Retry-After at once; the queued one runs when the slot frees."""
    gate = GateEngine("indoor")
    async with running_app(make_settings(max_in_flight=1, retry_after_s=3), {"indoor": gate}) as (client, app):
        held = asyncio.create_task(client.post("/register", json=GOOD))
        for _ in range(500):
            if gate.entered.is_set():
                break
            await asyncio.sleep(0.01)
        assert gate.entered.is_set()
        queued = asyncio.create_task(client.post("/register", json=GOOD))
        for _ in range(500):
            if app.state.slots.waiting:
                break
            await asyncio.sleep(0.01)
        assert app.state.slots.waiting == 1
        r = await client.post("/register", json=GOOD)
        check_error(r, 503, "overloaded", None)
        assert r.headers["retry-after"] == "3"
        check_error(await client.post("/register/batch", json={"pairs": [GOOD]}), 503, "overloaded")
        # probes are not counted against the limit
        assert (await client.get("/healthz")).status_code == 200
        assert (await client.get("/readyz")).status_code == 200
        assert 'equigspr_rejected_total{reason="overloaded"} 2.0' in (await client.get("/metrics")).text
        gate.release()
        assert (await held).status_code == 200
        assert (await queued).status_code == 200
        assert (await client.post("/register", json=GOOD)).status_code == 200  # the slot was released
        assert (app.state.slots.busy, app.state.slots.waiting, app.state.budget.used) == (0, 0, 0)


async def test_unexpected_errors_are_500_logged_and_isolated(capsys: pytest.CaptureFixture) -> None:
    """A pair that breaks the engine fails alone (even batched with others), as a 500 in
    the error shape, logged with its request id; the app keeps serving."""
    engine = PoisonEngine("indoor")
    rng = np.random.default_rng(3)
    clouds = [(box_scene(rng, 2500), box_scene(rng, 2500)) for _ in range(6)]
    engine.poison_pair(*clouds[2])
    # a long window: the six requests form one batch as soon as all six have arrived
    settings = make_settings(
        batch_max_wait_ms=1000, batch_max_size=6, log_level="INFO", registration=NO_FITNESS_FLOOR
    )  # unrelated scenes
    async with running_app(settings, {"indoor": engine}) as (client, _):
        capsys.readouterr()
        rs = await asyncio.gather(
            *(
                client.post(
                    "/register",
                    # correspondence: no second candidate, so hybrid's ambiguity rule cannot refuse
                    # these unrelated scenes; NO_FITNESS_FLOOR keeps the verification reporting only
                    json={"source": encode_point_array(s), "target": encode_point_array(t), "solver": "correspondence"},
                    headers={"X-Request-ID": f"req-{i}"},
                )
                for i, (s, t) in enumerate(clouds)
            )
        )
        assert [r.status_code for r in rs] == [200, 200, 500, 200, 200, 200]
        err = check_error(rs[2], 500, "internal_error", None)
        assert "req-2" in err["message"] and "poisoned" not in err["message"]  # no internals leak
        assert max(engine.calls) > 1  # the poisoned pair was batched with others, then isolated
        assert (await client.get("/healthz")).status_code == 200
    logs = [json.loads(x) for x in capsys.readouterr().err.splitlines() if x.startswith("{")]
    errors = [x for x in logs if x["level"] == "ERROR" and x.get("request_id") == "req-2"]
    assert errors and "poisoned pair" in errors[0]["exc"]


async def test_scans_that_do_not_overlap_get_no_pose() -> None:
    """Two unrelated scenes 50 m apart: whatever the solver finds has fitness ~0, so the
    service answers 422 no_overlap (never a silent wrong pose); with
    EQUIGSPR_REGISTRATION__ACCEPTANCE__MIN_FITNESS=0 and the verification only reporting
    (EQUIGSPR_REGISTRATION__VERIFICATION__REFUSE=false) the same request gets its
    (meaningless) pose and fitness, with a low confidence."""
    rng = np.random.default_rng(11)
    far = box_scene(rng, 3000) + np.array([50.0, 0.0, 0.0], np.float32)
    body = {
        "source": encode_point_array(box_scene(rng, 3000)),
        "target": encode_point_array(far),
        "solver": "correspondence",
    }
    async with running_app(make_settings()) as (client, _app):
        r = await client.post("/register", json=body)
        err = check_error(r, 422, "no_overlap", None)
        assert "fitness" in err["message"].lower() or "overlap" in err["message"]
        m = await client.get("/metrics")
        assert 'equigspr_pairs_total{outcome="failed",profile="indoor",solver="correspondence"}' in m.text
    async with running_app(make_settings(registration=NO_FITNESS_FLOOR)) as (client, _app):
        r = await client.post("/register", json=body)
        assert r.status_code == 200 and r.json()["fitness"] < 0.2
        assert r.json()["confidence"] < 0.2  # reported, not refused: the pose is meaningless


class NanFeatureEngine:
    """Per-point features that are NaN for every pair after the warm-up (which a model
    that always gives NaN would not pass): a model that breaks on some inputs."""

    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, src, tgt):
        from model.engine.contract import EngineOutput

        self.calls += 1
        B, N = src.shape[:2]
        f = np.full((B, N, 8), np.nan if self.calls > 1 else 0.5, np.float32)
        return EngineOutput(
            np.tile([1.0, 0, 0, 0], (B, 1)).astype(np.float32), np.zeros((B, 3), np.float32), f, f.copy()
        )


async def test_non_finite_network_features_fail_alone_or_fall_back() -> None:
    """NaN features: `correspondence` answers 422 registration_failed; `hybrid` (the
    default) still registers with its FPFH candidate; never a 500."""
    from model.geometry.transforms import make_transform, quaternion_to_matrix

    rng = np.random.default_rng(21)
    tgt = box_scene(rng, 6000)
    T = make_transform(quaternion_to_matrix(np.array([np.cos(0.2), 0, 0, np.sin(0.2)])), np.array([0.3, -0.2, 0.1]))
    src = ((tgt - T[:3, 3]) @ T[:3, :3]).astype(np.float32)  # T maps src onto tgt
    body = {"source": encode_point_array(src), "target": encode_point_array(tgt)}
    async with running_app(make_settings(), {"indoor": NanFeatureEngine()}) as (client, _app):
        r = await client.post("/register", json={**body, "solver": "correspondence"})
        check_error(r, 422, "registration_failed", None)
        r = await client.post("/register", json=body)  # hybrid
        assert r.status_code == 200, r.text
        got = np.asarray(r.json()["T_target_source"])
        assert np.abs(got[:3, 3] - T[:3, 3]).max() < 0.1, got


def _fake_hybrid(monkeypatch, refuse) -> None:
    """Replace hybrid in the solver registry: pairs for which ``refuse(pair)`` holds get an
    ambiguity refusal, the others the real solver's pose."""
    from model.registration.candidate import no_pose
    from model.registration.solvers import SOLVERS, SolverSpec

    real = SOLVERS["hybrid"]

    def solve(pair, out, cache, config):
        amb = refuse(pair)
        return no_pose("hybrid", ambiguity=amb) if amb is not None else real.solve(pair, out, cache, config)

    monkeypatch.setitem(SOLVERS, "hybrid", SolverSpec("hybrid", solve, real.uses, real.fallback))


async def test_an_ambiguous_pair_gets_no_pose(monkeypatch) -> None:
    """``hybrid`` finding two distinct poses that fit alike: 422 ambiguous
    whose message says so, counted as a failed pair; never a pose."""
    from model.registration.acceptance import Ambiguity

    _fake_hybrid(monkeypatch, lambda pair: Ambiguity((0.58, 0.53), ("fpfh", "correspondence"), 147.0, 1.7))
    rng = np.random.default_rng(5)
    scene = box_scene(rng, 3000)
    async with running_app(make_settings()) as (client, _app):
        r = await client.post(
            "/register", json={"source": encode_point_array(scene), "target": encode_point_array(scene)}
        )
        err = check_error(r, 422, "ambiguous", None)
        assert err["message"].startswith("ambiguous: two poses 147 deg and 1.70 m apart")
        assert "0.58 for fpfh" in err["message"] and "0.53 for correspondence" in err["message"]
        m = await client.get("/metrics")
        assert 'equigspr_pairs_total{outcome="failed",profile="indoor",solver="hybrid"}' in m.text


async def test_an_ambiguous_pair_in_a_batch_fails_alone(monkeypatch) -> None:
    """In /register/batch the ambiguous pair (refine on or off) gets its own 422 under
    pairs[i]; the pairs beside it are registered."""
    from model.geometry.preprocess import prepare_cloud
    from model.registration.acceptance import Ambiguity

    rng = np.random.default_rng(6)
    good, odd = box_scene(rng, 3000), box_scene(rng, 2000) * 1.5  # told apart by their voxel counts
    n_odd = len(prepare_cloud(odd, "indoor").voxels)
    assert n_odd != len(prepare_cloud(good, "indoor").voxels)
    amb = Ambiguity((0.45, 0.4), ("fpfh", "correspondence"), 30.0, 1.0)
    _fake_hybrid(monkeypatch, lambda pair: amb if len(pair.source.voxels) == n_odd else None)
    pair = lambda src, **kw: {"source": encode_point_array(src), "target": encode_point_array(src), **kw}  # noqa: E731
    async with running_app(make_settings()) as (client, _app):
        r = await client.post(
            "/register/batch", json={"pairs": [pair(good), pair(odd), pair(odd, refine=False), pair(good)]}
        )
        assert r.status_code == 200, r.text
        items = r.json()["results"]
        assert [it["status"] for it in items] == [200, 422, 422, 200]
        for i in (1, 2):
            assert items[i]["error"]["code"] == "ambiguous" and items[i]["error"]["field"] == f"pairs[{i}]"
            assert "ambiguous: two poses 30 deg and 1.00 m apart" in items[i]["error"]["message"]
