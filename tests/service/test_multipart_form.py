"""The multipart form of /register (service/multipart_form.py): every JSON field, by construction."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import pytest
from pydantic import Field, ValidationError

from model.geometry import pointio
from service.multipart_form import FILE_CARRIES, REGISTER_FORM, FormFieldError, MultipartForm, RegisterUpload
from service.schemas import PointArray, RegisterRequest

from .fakes import make_settings, oracle_engines, running_app
from .test_api_contract import check_result, make_pair

pytestmark = pytest.mark.anyio


def test_every_json_field_is_a_form_field() -> None:
    clouds = {"source", "target"}
    expected = {n for n in RegisterRequest.model_fields if n not in clouds}
    expected |= {f"{c}_{f}" for c in clouds for f in PointArray.model_fields if f not in FILE_CARRIES}
    assert set(REGISTER_FORM.options_model.model_fields) == expected
    assert {"source_origin", "target_origin", "profile", "refine", "solver"} <= expected
    assert set(RegisterUpload.model_fields) == expected | clouds
    for name in expected - {"source_origin", "target_origin"}:  # same description as in JSON
        assert RegisterUpload.model_fields[name].description == RegisterRequest.model_fields[name].description


def test_a_field_added_to_the_json_request_is_in_the_form() -> None:
    """What the initial guess of the trust issue will do: one field in the JSON model."""

    class WithGuess(RegisterRequest):
        initial_guess: Optional[list[list[float]]] = Field(
            None, min_length=4, max_length=4, description="4x4 T_target_source to start from"
        )

    form = MultipartForm(WithGuess, PointArray)
    assert "initial_guess" in form.field_names and "initial_guess" in form.upload_model.model_fields
    guess = np.eye(4)
    guess[:3, 3] = [1.5, -2, 0.25]
    got = form.read({"initial_guess": [str(guess.tolist())], "refine": ["False"]})
    assert got.initial_guess == guess.tolist() and got.refine is False
    with pytest.raises(ValidationError):
        form.read({"initial_guess": ["[[1, 0], [0, 1]]"]})


def test_text_parts_are_read_as_their_types() -> None:
    f = REGISTER_FORM
    got = f.read(
        {
            "profile": [" outdoor "],
            "refine": ["TRUE"],
            "solver": ["null"],
            "source_origin": ["[1, 2.5, 3]"],
            "target_origin": ["4", "5", "6"],
        }
    )  # an array as one JSON part, or one part per element
    assert (got.profile, got.refine, got.solver) == ("outdoor", True, None)
    assert got.source_origin == [1.0, 2.5, 3.0] and got.target_origin == [4.0, 5.0, 6.0]
    assert f.read({"refine": ["0"]}).refine is False
    with pytest.raises(FormFieldError, match="profile: give one value, not 2"):
        f.read({"profile": ["indoor", "outdoor"]})
    for bad in ({"refine": ["maybe"]}, {"source_origin": ["[1, 2]"]}, {"profile": ["attic"]}, {"nope": ["1"]}):
        with pytest.raises(ValidationError):
            f.read(bad)


def _files(tmp_path: Path, src: np.ndarray, tgt: np.ndarray) -> dict:
    pointio.write_ply(tmp_path / "s.ply", src)
    pointio.write_ply(tmp_path / "t.ply", tgt)
    return {
        n: (f"{n}.ply", (tmp_path / f"{k}.ply").read_bytes(), "application/octet-stream")
        for n, k in (("source", "s"), ("target", "t"))
    }


@pytest.mark.parametrize("path", ["/register", "/register/upload", "/v1/register/upload"])
async def test_sensor_origins_travel_with_file_uploads(tmp_path: Path, path: str) -> None:
    """The oracle knows the pair as preprocessed from these origins (points are ordered by
    their distance from the sensor): only a request that delivers the origins gets its pose."""
    src, tgt, T = make_pair(4)
    o_src, o_tgt = [3.0, -2.0, 1.0], [-1.0, 4.0, 0.5]
    engines = oracle_engines()
    engines["indoor"].expect(src, tgt, T, source_origin=np.array(o_src), target_origin=np.array(o_tgt))
    files = _files(tmp_path, src, tgt)
    common = {"solver": "regression", "refine": "false"}
    async with running_app(make_settings(), engines) as (client, _):
        r = await client.post(
            path, files=files, data={**common, "source_origin": str(o_src), "target_origin": [str(v) for v in o_tgt]}
        )
        assert r.status_code == 200, r.text
        np.testing.assert_allclose(check_result(r.json(), "regression", False), T, atol=1e-4)
        r = await client.post(path, files=files, data=common)  # without them: another preprocessing,
        # so the oracle does not know the pair: a wrong pose, withheld for its fitness or not
        assert r.status_code in (200, 422), r.text
        if r.status_code == 200:
            assert not np.allclose(np.asarray(r.json()["T_target_source"]), T, atol=1e-2)
        else:
            assert r.json()["error"]["code"] in ("no_overlap", "ambiguous", "registration_failed")


async def test_bad_form_fields_name_the_field(tmp_path: Path) -> None:
    src, tgt, _ = make_pair(5)
    files = _files(tmp_path, src, tgt)
    async with running_app() as (client, _):
        for data, field in (
            ({"source_origin": "[1, 2]"}, "source_origin"),
            ({"refine": "perhaps"}, "refine"),
            ({"solver": ["hybrid", "fpfh"]}, "solver"),
            ({"colour": "red"}, "colour"),
        ):
            r = await client.post("/register/upload", files=files, data=data)
            assert r.status_code == 422, (data, r.text)
            assert r.json()["error"]["field"] == field, r.json()
        r = await client.post("/register/upload", json={"source": {}, "target": {}})
        assert r.status_code == 415 and "multipart/form-data" in r.json()["error"]["message"]
