"""One pipeline, every driver: the in-process call (``model.registration.register``),
``LocalRegistrar``, ``equigspr register`` and the HTTP service give the same poses and
the same errors (status, code and field) for the same pairs, with a model that takes
per-point descriptors (tiny ONNX files of ``tests/tiny_onnx.py``) and with a points-only
one, refined and not. An error's field names the request field: the JSON body's
``target.data`` is the in-process call's ``target``."""

from __future__ import annotations

import contextlib
import io
import json
import re
from pathlib import Path

import numpy as np
import pytest

from model.engine.onnx_engine import OnnxEngine
from model.geometry.metrics import rotation_error_deg, translation_error_m
from model.geometry.pointio import read_points
from model.registration import RegistrationError, register
from service.client_cli import main as cli_main
from service.codecs import encode_point_array
from service.local import LocalRegistrar, client_error
from tests.tiny_onnx import write_model

from .fakes import make_settings, running_app

pytestmark = pytest.mark.anyio
CPU = ["CPUExecutionProvider"]


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> Path:
    """indoor.onnx takes descriptors (split files too), outdoor.onnx points only."""
    d = tmp_path_factory.mktemp("models")
    write_model(d / "indoor.onnx", "indoor", descriptors=True, split=True, seed=1)
    write_model(d / "outdoor.onnx", "outdoor", descriptors=False, split=True, seed=2)
    return d


def cases(real_pairs) -> list[tuple[str, dict]]:
    """(name, case): pairs that get a pose and pairs that are refused, by every driver."""
    by = {p["id"]: p for p in real_pairs}
    ind = [read_points(by["indoor-1-0"][k]) for k in ("source_path", "target_path")]
    out = [read_points(by["outdoor-1-0"][k]) for k in ("source_path", "target_path")]
    g = np.arange(16, dtype=np.float32)
    lattice = np.stack(np.meshgrid(g, g, g), -1).reshape(-1, 3) + np.float32(50)
    cube = np.random.default_rng(0).uniform(0, 1, (8000, 3)).astype(np.float32)
    return [
        (
            "descriptors",
            dict(source=ind[0], target=ind[1], profile="indoor", solver="correspondence", T=by["indoor-1-0"]["T"]),
        ),
        (
            "descriptors-hybrid",
            dict(source=ind[0], target=ind[1], profile="indoor", solver="hybrid", T=by["indoor-1-0"]["T"]),
        ),
        (
            "points-hybrid",
            dict(source=out[0], target=out[1], profile="outdoor", solver="hybrid", T=by["outdoor-1-0"]["T"]),
        ),
        (
            "descriptors-unrefined",
            dict(
                source=ind[0],
                target=ind[1],
                profile="indoor",
                solver="correspondence",
                refine=False,
                T=by["indoor-1-0"]["T"],
            ),
        ),
        ("too-few-points", dict(source=ind[0], target=ind[1][:10], profile="indoor", solver="hybrid")),
        ("no-overlap", dict(source=cube, target=lattice, profile="indoor", solver="correspondence")),
    ]


def in_process(models: Path, case: dict) -> tuple[str, object]:
    engine = OnnxEngine(models / f"{case['profile']}.onnx", providers=CPU)
    try:
        r = register(case["source"], case["target"], engine, case["profile"], case["solver"], case.get("refine", True))
    except RegistrationError as exc:
        e = client_error(exc)
        return "error", (e.status, e.code, e.field)
    return "pose", (r.T_target_source, r.fitness, r.solver, r.refined)


def local(models: Path, case: dict) -> tuple[str, object]:
    from service.client_errors import EquiGSPRError

    with LocalRegistrar(models) as reg:
        try:
            r = reg.register(
                case["source"],
                case["target"],
                profile=case["profile"],
                solver=case["solver"],
                refine=case.get("refine", True),
            )
        except EquiGSPRError as exc:
            return "error", (exc.status, exc.code, exc.field)
    return "pose", (r.T_target_source, r.fitness, r.solver, r.refined)


def command_line(models: Path, case: dict, tmp: Path) -> tuple[str, object]:
    paths = []
    for name in ("source", "target"):
        paths.append(tmp / f"{name}.npy")
        np.save(paths[-1], case[name])
    out, errs = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(errs):
        rc = cli_main(
            [
                "register",
                str(paths[0]),
                str(paths[1]),
                "--models-dir",
                str(models),
                "--json",
                "--profile",
                case["profile"],
                "--solver",
                case["solver"],
                *([] if case.get("refine", True) else ["--no-refine"]),
            ]
        )
    if rc != 0:
        m = re.search(r"status=(\d+), code=(\w+)(?:, field=([\w.]+))?", errs.getvalue())
        assert m, errs.getvalue()
        return "error", (int(m.group(1)), m.group(2), m.group(3))
    r = json.loads(out.getvalue())
    return "pose", (np.asarray(r["T_target_source"]), r["fitness"], r["solver"], r["refined"])


async def service(client, case: dict) -> tuple[str, object]:
    body = {
        "source": encode_point_array(case["source"]),
        "target": encode_point_array(case["target"]),
        "profile": case["profile"],
        "solver": case["solver"],
        "refine": case.get("refine", True),
    }
    r = await client.post("/register", json=body)
    if r.status_code != 200:
        e = r.json()["error"]
        # the JSON body's field holding a cloud's points is <cloud>.data
        field = e["field"][: -len(".data")] if (e["field"] or "").endswith(".data") else e["field"]
        return "error", (r.status_code, e["code"], field)
    j = r.json()
    return "pose", (np.asarray(j["T_target_source"]), j["fitness"], j["solver"], j["refined"])


async def test_every_driver_gives_the_same_pose_or_the_same_error(real_pairs, models, tmp_path):
    settings = make_settings(indoor_model=models / "indoor.onnx", outdoor_model=models / "outdoor.onnx")
    async with running_app(settings, engines=None) as (client, app):
        assert app.state.registrar.pipelines["indoor"].descriptors
        assert not app.state.registrar.pipelines["outdoor"].descriptors
        answers = {name: {"service": await service(client, case)} for name, case in cases(real_pairs)}
    for name, case in cases(real_pairs):
        answers[name].update(
            in_process=in_process(models, case),
            local=local(models, case),
            command_line=command_line(models, case, tmp_path),
        )
    expected_errors = {
        "too-few-points": (422, "too_few_points", "target"),
        "no-overlap": (422, "no_overlap", None),
    }
    for name, case in cases(real_pairs):
        got = answers[name]
        kinds = {driver: kind for driver, (kind, _) in got.items()}
        if name in expected_errors:
            assert all(v == ("error", expected_errors[name]) for v in got.values()), (name, got)
            continue
        assert set(kinds.values()) == {"pose"}, (name, got)
        T0, fit0, solver0, refined0 = got["in_process"][1]
        assert refined0 == case.get("refine", True), name
        for driver, (_, (T, fit, solver, refined)) in got.items():
            np.testing.assert_allclose(T, T0, atol=1e-6, rtol=0, err_msg=f"{name}: {driver}")
            assert abs(fit - fit0) < 1e-6 and solver == solver0 == case["solver"], (name, driver)
            assert refined == refined0, (name, driver)
        if name in (
            "descriptors",
            "descriptors-unrefined",
        ):  # the descriptors alone (the features are their map) register the pair
            assert rotation_error_deg(T0, case["T"]) < 15 and translation_error_m(T0, case["T"]) < 0.3


async def test_an_unknown_solver_or_profile_is_the_same_error_everywhere(models):
    rng = np.random.default_rng(1)
    cloud = rng.uniform(0, 3, (3000, 3)).astype(np.float32)
    case = dict(source=cloud, target=cloud, profile="indoor", solver="magic")
    unknown_profile = dict(case, solver="hybrid", profile="underwater")
    assert in_process(models, case) == ("error", (422, "invalid_choice", "solver"))
    assert local(models, case) == ("error", (422, "invalid_choice", "solver"))
    assert local(models, unknown_profile) == ("error", (422, "invalid_choice", "profile"))
    engine = OnnxEngine(models / "indoor.onnx", providers=CPU)
    with pytest.raises(RegistrationError) as err:
        register(cloud, cloud, engine, "underwater")
    e = client_error(err.value)
    assert (e.status, e.code, e.field) == (422, "invalid_choice", "profile")
    settings = make_settings(indoor_model=models / "indoor.onnx", outdoor_model=models / "outdoor.onnx")
    async with running_app(settings, engines=None) as (client, _):
        assert await service(client, case) == ("error", (422, "invalid_choice", "solver"))
        assert await service(client, unknown_profile) == ("error", (422, "invalid_choice", "profile"))
