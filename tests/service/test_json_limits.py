"""JSON bodies (issue 15, findings 4 and 10): structure capped before validation, strict
types, bounded origins, clipped error fields; a full batch stays within the caps."""

from __future__ import annotations

import json
import time

import pytest

from service.schemas import RegisterRequest

from .fakes import make_settings, running_app
from .hostile_payloads import json_deep_nesting, json_unknown_keys, small_request
from .test_api_errors import check_error

#: the codes of a pair that gets no pose (the verification and the acceptance rules)
REFUSALS = ("no_overlap", "ambiguous", "registration_failed")

pytestmark = pytest.mark.anyio


async def post(client, body: bytes, path: str = "/register"):
    return await client.post(path, content=body, headers={"content-type": "application/json"})


async def test_structure_is_capped_before_validation(monkeypatch) -> None:
    async with running_app() as (client, _):
        monkeypatch.setattr(
            RegisterRequest,
            "model_validate_json",
            classmethod(lambda cls, *a, **k: pytest.fail("pydantic ran on a hostile body")),
        )
        t0 = time.perf_counter()
        err = check_error(await post(client, json_unknown_keys(50_000)), 400, "json_too_complex", None)
        assert "50" in err["message"] and "':'" in err["message"]
        assert time.perf_counter() - t0 < 2
        check_error(await post(client, json_deep_nesting(10_000)), 400, "json_too_complex", None)
        origin = {**small_request(), "source": {**small_request()["source"], "origin": [1.0] * 100_000}}
        check_error(await post(client, json.dumps(origin).encode()), 400, "json_too_complex", None)
        check_error(
            await post(client, b'{"pairs": [' + b"{}," * 5000 + b"{}]}", "/register/batch"),
            400,
            "json_too_complex",
            None,
        )


async def test_a_full_batch_is_within_the_caps() -> None:
    settings = make_settings(max_batch_pairs=16)
    pair = {**small_request(200), "profile": "indoor", "refine": False, "solver": "regression"}
    for name in ("source", "target"):
        pair[name] = {**pair[name], "origin": [0.5, -1.0, 2.0], "dtype": "float32", "compression": "none"}
    async with running_app(settings) as (client, _):
        r = await post(client, json.dumps({"pairs": [pair] * 16}).encode(), "/register/batch")
        assert r.status_code == 200, r.text
        assert len(r.json()["results"]) == 16
        assert all(x["status"] == 200 or x["error"]["code"] in REFUSALS for x in r.json()["results"])


async def test_types_are_strict_and_origins_bounded() -> None:
    base = small_request(300)
    src = base["source"]
    cases = [
        ({**base, "source": {**src, "count": True}}, 422, "source.count"),
        ({**base, "source": {**src, "count": str(src["count"])}}, 422, "source.count"),
        ({**base, "source": {**src, "count": float(src["count"])}}, 422, "source.count"),
        ({**base, "refine": "true"}, 422, "refine"),
        ({**base, "refine": 1}, 422, "refine"),
        ({**base, "source": {**src, "origin": ["1", 0, 0]}}, 422, "source.origin[0]"),
    ]
    async with running_app(make_settings(max_abs_coordinate=1e4)) as (client, _):
        for body, status, field in cases:
            check_error(await client.post("/register", json=body), status, None, field)
        far = {**base, "source": {**src, "origin": [1e300, 0.0, 0.0]}}
        check_error(await client.post("/register", json=far), 422, "coordinate_out_of_range", "source.origin")
        ok = {**base, "source": {**src, "origin": [1, 2, 3]}}  # integers are numbers
        r = await client.post("/register", json=ok)
        assert r.status_code == 200 or r.json()["error"]["code"] in REFUSALS, r.text


async def test_a_megabyte_key_is_named_briefly() -> None:
    key = "k" * 1_000_000
    body = json.dumps({**small_request(), key: 1}).encode()
    async with running_app() as (client, _):
        r = await post(client, body)
        err = check_error(r, 422, "unknown_field")
        assert len(err["field"]) <= 203 and len(err["message"]) <= 503 and len(r.content) < 2000
