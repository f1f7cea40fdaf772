"""``initial_guess`` over HTTP (JSON and multipart): the fast ICP-only path, the gate and
its refusal, ``global_search``, validation naming the field; and the information matrix
and covariance every answer carries."""

from __future__ import annotations

import json

import numpy as np
import pytest

from model.registration.information import se3_exp
from service.codecs import encode_point_array

from .fakes import apply, box_scene, make_settings, oracle_engines, random_motion, running_app
from .reporting import REPORTING

pytestmark = pytest.mark.anyio


def _settings():
    """Settings whose verification reports its confidence without refusing: these tests are
    about the guess and the uncertainty (the verification's refusals have their own tests)."""
    return make_settings(registration=REPORTING)


def _pair(seed: int):
    rng = np.random.default_rng(seed)
    tgt = box_scene(rng, 6000)
    M = random_motion(rng, 0.5)
    return apply(np.linalg.inv(M), tgt), tgt, M


def _body(src, tgt, **options):
    return {"source": encode_point_array(src), "target": encode_point_array(tgt), "profile": "indoor", **options}


def _check_uncertainty(res: dict) -> None:
    info, cov = np.asarray(res["information"]), np.asarray(res["covariance"])
    assert info.shape == cov.shape == (6, 6)
    np.testing.assert_allclose(info, info.T, rtol=1e-9, atol=1e-9 * np.abs(info).max())
    assert np.linalg.eigvalsh(info).min() > 0
    np.testing.assert_allclose(info @ cov, np.eye(6), atol=1e-6)
    # a few mm and well under a degree: a clean synthetic scene at 5 cm voxels
    std = np.sqrt(np.diag(cov))
    assert np.all(std[:3] < np.radians(1.0)) and np.all(std[3:] < 0.05), std


async def test_a_guess_that_verifies_skips_the_network_and_says_so() -> None:
    engines = oracle_engines()
    src, tgt, T_gt = _pair(0)
    engines["indoor"].expect(src, tgt, T_gt)
    guess = T_gt @ se3_exp(np.array([0.01, -0.01, 0.02, 0.03, -0.02, 0.02]))  # ~1.4 deg, 4 cm off
    async with running_app(_settings(), engines) as (client, _):
        calls = len(engines["indoor"].calls)
        r = await client.post("/register", json=_body(src, tgt, initial_guess=guess.tolist()))
        assert r.status_code == 200, r.text
        res = r.json()
        assert len(engines["indoor"].calls) == calls  # no inference
        assert res["guess"]["verified"] is True and res.get("winner", "initial_guess") == "initial_guess"
        assert res["timings_ms"]["inference"] == 0.0
        np.testing.assert_allclose(res["T_target_source"], T_gt, atol=0.02)
        assert 0.5 < res["guess"]["rotation_deviation_deg"] < 3 and res["guess"]["translation_deviation_m"] < 0.2
        _check_uncertainty(res)

        # without a guess the answer has no guess report, and still its uncertainty
        r = await client.post("/register", json=_body(src, tgt))
        assert r.status_code == 200, r.text
        assert r.json()["guess"] is None
        _check_uncertainty(r.json())


async def test_a_result_far_from_the_guess_is_refused_unless_a_global_search_is_asked() -> None:
    engines = oracle_engines()
    src, tgt, T_gt = _pair(1)
    engines["indoor"].expect(src, tgt, T_gt)
    wrong = T_gt @ se3_exp(np.array([0.0, 0.0, 1.2, 1.5, 0.0, 0.0]))  # 69 deg and metres off: a wrong loop closure
    async with running_app(_settings(), engines) as (client, _):
        r = await client.post("/register", json=_body(src, tgt, initial_guess=wrong.tolist()))
        assert r.status_code == 422, r.text
        err = r.json()["error"]
        assert err["code"] == "guess_mismatch" and err["field"] == "initial_guess"
        assert "global_search" in err["message"]

        # a wider gate admits it
        r = await client.post(
            "/register", json=_body(src, tgt, initial_guess=wrong.tolist(), max_deviation_deg=90, max_deviation_m=50)
        )
        assert r.status_code == 200, r.text
        assert r.json()["guess"]["verified"] is False

        r = await client.post("/register", json=_body(src, tgt, initial_guess=wrong.tolist(), global_search=True))
        assert r.status_code == 200, r.text
        res = r.json()
        assert res["guess"]["verified"] is False and res["guess"]["rotation_deviation_deg"] > 60
        np.testing.assert_allclose(res["T_target_source"], T_gt, atol=0.05)


@pytest.mark.parametrize(
    ("guess", "words"),
    [
        (np.diag([2.0, 2.0, 2.0, 1.0]).tolist(), "not a rotation"),  # scaled
        (np.diag([1.0, 1.0, -1.0, 1.0]).tolist(), "not a rotation"),  # a reflection
        ([[1, 0.3, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "not a rotation"),  # sheared
        ([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]], "last row"),
    ],
)
async def test_a_non_rigid_guess_is_422_naming_the_field(guess, words) -> None:
    src, tgt, _ = _pair(2)
    async with running_app(_settings()) as (client, _):
        r = await client.post("/register", json=_body(src, tgt, initial_guess=guess))
        assert r.status_code == 422, r.text
        err = r.json()["error"]
        assert err["code"] == "invalid_initial_guess" and err["field"] == "initial_guess" and words in err["message"]


@pytest.mark.parametrize(
    "body",
    [
        {"initial_guess": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]},  # 3x4
        {"initial_guess": [[1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0]]},  # 4x3
        {"initial_guess": "identity"},
        {"initial_guess": np.eye(4).tolist(), "max_deviation_deg": 0},
        {"initial_guess": np.eye(4).tolist(), "max_deviation_m": -1.0},
    ],
)
async def test_a_malformed_guess_or_gate_is_422_naming_the_field(body) -> None:
    src, tgt, _ = _pair(3)
    async with running_app(_settings()) as (client, _):
        r = await client.post("/register", json=_body(src, tgt, **body))
        assert r.status_code == 422, r.text
        field = r.json()["error"]["field"] or ""
        assert field.split(".")[0].split("[")[0] in body, r.json()


async def test_the_multipart_form_takes_the_guess_as_its_json_field() -> None:
    engines = oracle_engines()
    src, tgt, T_gt = _pair(4)
    async with running_app(_settings(), engines) as (client, _):
        files = {
            "source": ("s.npy", _npy(src), "application/octet-stream"),
            "target": ("t.npy", _npy(tgt), "application/octet-stream"),
        }
        data = {
            "profile": "indoor",
            "initial_guess": json.dumps(T_gt.tolist()),
            "max_deviation_deg": "5",
            "max_deviation_m": "0.5",
            "global_search": "false",
        }
        r = await client.post("/register", files=files, data=data)
        assert r.status_code == 200, r.text
        assert r.json()["guess"]["verified"] is True
        np.testing.assert_allclose(r.json()["T_target_source"], T_gt, atol=0.02)

        data["initial_guess"] = json.dumps(np.diag([1.0, 1.0, 1.0, 2.0]).tolist())
        r = await client.post("/register", files=files, data=data)
        assert r.status_code == 422 and r.json()["error"]["field"] == "initial_guess", r.text


def _npy(points: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, np.asarray(points, np.float32))
    return buf.getvalue()


def test_the_client_moves_the_guess_with_a_far_pair_and_carries_the_uncertainty_back() -> None:
    """The HTTP client shifts a pair far from its origin by ``-offset`` before sending it:
    the guess must move with it, and the answer's matrices come back in the caller's frame
    as if computed there."""
    from model.geometry.icp import TargetIndex
    from model.registration.information import pose_information
    from service.client_points import uncentre
    from service.client_response import RegistrationResponse
    from service.client_wire import centre, moved_back

    rng = np.random.default_rng(5)
    tgt = box_scene(rng, 6000).astype(np.float64)
    T = se3_exp(np.array([0.05, -0.1, 0.3, 0.4, 0.2, -0.1]))
    src = (box_scene(rng, 6000).astype(np.float64) - T[:3, 3]) @ T[:3, :3]
    offset = np.array([5.0e5, -3.0e5, 20.0])
    shift = np.eye(4)
    shift[:3, 3] = offset
    T_far = shift @ T @ np.linalg.inv(shift)  # the same pose between the clouds moved by +offset

    np.testing.assert_allclose(centre(T_far.tolist(), offset), T, atol=1e-6)
    np.testing.assert_allclose(uncentre(np.asarray(centre(T_far.tolist(), offset)), offset), T_far, atol=1e-6)

    near = pose_information(src, TargetIndex(tgt), T, 0.075)  # what the service computes, shifted
    far = pose_information(src + offset, TargetIndex(tgt + offset), T_far, 0.075)  # in the caller's frame
    res = RegistrationResponse(
        T_target_source=T.copy(),
        rotation_wxyz=np.zeros(4),
        translation=T[:3, 3].copy(),
        fitness=1.0,
        inlier_rmse=0.0,
        solver="hybrid",
        refined=True,
        information=near.information,
        covariance=near.covariance,
    )
    back = moved_back(res, offset)
    np.testing.assert_allclose(back.T_target_source, T_far, atol=1e-6)
    np.testing.assert_allclose(back.covariance, far.covariance, rtol=1e-3, atol=1e-12)


async def test_a_batch_item_takes_its_own_guess_and_fails_alone() -> None:
    engines = oracle_engines()
    src, tgt, T_gt = _pair(6)
    async with running_app(_settings(), engines) as (client, _):
        pairs = [
            _body(src, tgt, initial_guess=T_gt.tolist()),
            _body(src, tgt, initial_guess=np.diag([1, 1, 1, 3.0]).tolist()),
        ]
        r = await client.post("/register/batch", json={"pairs": pairs})
        assert r.status_code == 200, r.text
        ok, bad = r.json()["results"]
        assert ok["status"] == 200 and ok["result"]["guess"]["verified"] is True
        assert bad["status"] == 422 and bad["error"]["code"] == "invalid_initial_guess"
        assert bad["error"]["field"] == "pairs[1].initial_guess"
