"""The shipped ONNX models through the API, on the real pairs of ../shared/data.

No oracle here: the service as deployed (its default models, default solvers, ICP),
each real pair moved by a known random rigid motion and sent as zstd float32 JSON.
"""

from __future__ import annotations

import numpy as np
import pytest

from model.data.cases import random_motion
from model.geometry import pointio
from model.geometry.metrics import rotation_error_deg, translation_error_m
from model.geometry.profiles import PROFILES
from model.geometry.transforms import compose, invert_transform, transform_points
from model.registration import default_solver
from service.codecs import encode_point_array

from .fakes import make_settings, running_app

pytestmark = pytest.mark.anyio


async def test_real_pairs_with_the_shipped_models(real_pairs) -> None:
    failures = []
    async with running_app(make_settings(providers=["cpu"]), engines=None) as (client, _app):
        for idx, pair in enumerate(real_pairs):
            prof = PROFILES[pair["profile"]]
            src = pointio.read_points(pair["source_path"])
            tgt = pointio.read_points(pair["target_path"])
            M = random_motion(np.random.default_rng(1000 + idx), prof.name, 2.0)
            T_gt = compose(pair["T"], invert_transform(M))
            body = {
                "source": encode_point_array(transform_points(M, src).astype(np.float32), compression="zstd"),
                "target": encode_point_array(tgt, compression="zstd"),
                "profile": prof.name,
            }
            r = await client.post("/register", json=body)
            assert r.status_code == 200, r.text
            res = r.json()
            assert res["solver"] == default_solver(prof.name) and res["refined"] is True
            T = np.asarray(res["T_target_source"])
            re_deg, te_m = rotation_error_deg(T, T_gt), translation_error_m(T, T_gt)
            if not (re_deg < prof.max_re_deg and te_m < prof.max_te_m):
                failures.append((pair["id"], round(re_deg, 2), round(te_m, 3), res["fitness"]))
    assert not failures, failures


async def test_a_scanned_hall_named_indoor_runs_at_the_outdoor_scale() -> None:
    """A terrestrial scan pair of a hall (both clouds over 5 m across): the service runs it
    with the outdoor model and voxels (``profile_inference.run_profile``), says so in
    ``profile``, and the pose is right by the indoor thresholds."""
    from model.data.synthetic import make_pair

    p = make_pair("indoor", 1_000_123, scene="hall")
    indoor = PROFILES["indoor"]
    body = {
        "source": encode_point_array(p.source.astype(np.float32), compression="zstd"),
        "target": encode_point_array(p.target.astype(np.float32), compression="zstd"),
        "profile": "indoor",
    }
    async with running_app(make_settings(providers=["cpu"]), engines=None) as (client, _app):
        r = await client.post("/register", json=body)
    assert r.status_code == 200, r.text
    res = r.json()
    assert res["profile"] == "outdoor"
    T = np.asarray(res["T_target_source"])
    assert rotation_error_deg(T, p.T_target_source) < indoor.max_re_deg
    assert translation_error_m(T, p.T_target_source) < indoor.max_te_m
