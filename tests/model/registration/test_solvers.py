"""The solver registry and hybrid's choice between its two candidates."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

import model.registration.solvers as solvers
from model.engine.contract import EngineOutput
from model.geometry.transforms import make_transform, random_rotation
from model.registration import AcceptanceConfig, RegistrationConfig
from model.registration.candidate import Candidate
from model.registration.pair_cache import PairCache
from model.registration.pipeline import Pipeline
from model.registration.solvers import SOLVER_NAMES, SOLVERS, SolverSpec, get_solver


def test_the_registry_is_the_one_list_of_names():
    assert SOLVER_NAMES == tuple(SOLVERS) == ("regression", "correspondence", "auto", "fpfh", "hybrid")
    assert get_solver("hybrid").fallback == "fpfh" and get_solver("fpfh").uses == "none"
    import typing

    from service.schemas import SolverName
    from service.settings import Settings

    assert typing.get_args(SolverName) == SOLVER_NAMES
    assert set(typing.get_args(typing.get_args(Settings.model_fields["default_solver"].annotation)[0])) == set(
        SOLVER_NAMES
    )


def test_the_api_and_settings_name_the_registrys_defaults():
    """The request's and the settings' descriptions spell each profile's default from
    ``DEFAULT_SOLVERS``, so a changed default cannot leave a stale name in /docs."""
    from service.schemas import RegisterOptions
    from service.settings import Settings

    for desc in (
        RegisterOptions.model_fields["solver"].description,
        Settings.model_fields["default_solver"].description,
    ):
        for profile, name in solvers.DEFAULT_SOLVERS.items():
            assert f"`{name}` for {profile}" in desc


def hybrid_with(monkeypatch, candidates: dict[str, tuple[np.ndarray, float]], config: RegistrationConfig | None = None):
    """``hybrid`` with its two candidate solvers, ICP and score replaced:
    ``candidates[name] = (refined pose, fitness)``; returns (candidate, solvers run)."""
    ran: list[str] = []
    fits = {id(T): fit for T, fit in candidates.values()}

    def fake(name):
        def solve(pair, out, cache, config):
            ran.append(name)
            return Candidate(candidates[name][0], name)

        return SolverSpec(name, solve, "features")

    for name in ("correspondence", "fpfh"):
        monkeypatch.setitem(SOLVERS, name, fake(name))
    monkeypatch.setattr(solvers, "refine", lambda pair, T, cache, config: SimpleNamespace(T=T))
    monkeypatch.setattr(solvers, "score", lambda pair, T, cache, config: (fits[id(T)], 0.01))
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(3000, 3)).astype(np.float32)
    prepared = Pipeline("indoor").prepare(pts, pts)
    out = EngineOutput(
        np.array([[1.0, 0, 0, 0]]),
        np.zeros((1, 3)),
        np.ones((1, 1024, 4), np.float32),
        np.ones((1, 1024, 4), np.float32),
    )
    c = solvers.hybrid(prepared.pair, out, PairCache(prepared.pair), config or RegistrationConfig())
    return c, ran, prepared.pair


def test_hybrid_refuses_two_distant_poses_that_fit_alike(monkeypatch):
    far = make_transform(random_rotation(np.random.default_rng(1)), np.array([2.0, 0, 0]))
    c, ran, _ = hybrid_with(monkeypatch, {"correspondence": (np.eye(4), 0.45), "fpfh": (far, 0.50)})
    assert ran == ["correspondence", "fpfh"]  # 0.45 is under the acceptance threshold: confirmed
    assert not c.has_pose and np.isnan(c.T_refined).all()
    assert c.ambiguity.solvers == ("fpfh", "correspondence") and c.ambiguity.fitness == (0.50, 0.45)
    assert c.ambiguity.translation_apart_m > 1.9
    assert c.ambiguity.message().startswith("ambiguous: two poses")


def test_hybrid_keeps_the_clearly_fitter_or_the_agreeing_candidate(monkeypatch):
    far = make_transform(np.eye(3), np.array([2.0, 0, 0]))
    c, _, _ = hybrid_with(monkeypatch, {"correspondence": (np.eye(4), 0.30), "fpfh": (far, 0.40)})
    assert c.ambiguity is None and c.chosen == "fpfh" and np.allclose(c.T, far)
    near = make_transform(np.eye(3), np.array([0.05, 0, 0]))  # within the indoor 0.3 m threshold
    c, _, _ = hybrid_with(monkeypatch, {"correspondence": (np.eye(4), 0.45), "fpfh": (near, 0.48)})
    assert c.ambiguity is None and c.chosen == "fpfh"
    accept = AcceptanceConfig().hybrid_accept_fitness
    c, ran, _ = hybrid_with(monkeypatch, {"correspondence": (np.eye(4), accept), "fpfh": (far, 0.99)})
    assert ran == ["correspondence"] and c.chosen == "correspondence"


def test_hybrid_thresholds_come_from_the_config(monkeypatch):
    far = make_transform(np.eye(3), np.array([2.0, 0, 0]))
    strict = RegistrationConfig(acceptance=AcceptanceConfig(hybrid_accept_fitness=0.9, ambiguity_margin=0.3))
    c, ran, _ = hybrid_with(monkeypatch, {"correspondence": (np.eye(4), 0.8), "fpfh": (far, 0.6)}, strict)
    assert ran == ["correspondence", "fpfh"] and c.ambiguity is not None  # 0.8 vs 0.6 is within 0.3
    c, ran, _ = hybrid_with(monkeypatch, {"correspondence": (np.eye(4), 0.8), "fpfh": (far, 0.6)})
    assert ran == ["correspondence"] and c.ambiguity is None


def test_hybrid_refuses_a_rotation_only_disagreement(monkeypatch):
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(3000, 3)).astype(np.float32)
    c0 = Pipeline("indoor").prepare(pts, pts).pair.source.local_centroid  # solvers' poses are local
    R = random_rotation(np.random.default_rng(3))
    turned = make_transform(R, c0 - R @ c0)  # about the source's centroid: no displacement there
    c, _, pair = hybrid_with(monkeypatch, {"correspondence": (np.eye(4), 0.45), "fpfh": (turned, 0.48)})
    np.testing.assert_allclose(pair.source.local_centroid, c0)
    assert c.ambiguity is not None and c.ambiguity.translation_apart_m < 1e-6
    assert c.ambiguity.rotation_apart_deg > 15.0


def test_an_unknown_solver_names_its_field():
    with pytest.raises(ValueError, match="unknown solver 'magic'; expected one of") as exc:
        get_solver("magic")
    assert exc.value.field == "solver"
