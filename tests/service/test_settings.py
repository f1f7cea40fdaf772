"""Settings from the EQUIGSPR_* environment, and docs/settings.md generated from them."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from pydantic import ValidationError

from service.settings import Settings, settings_table

REPO = Path(__file__).resolve().parents[2]


def test_defaults() -> None:
    s = Settings(_env_file=None)
    assert s.providers == ["CUDAExecutionProvider", "CPUExecutionProvider"]
    assert s.default_solver is None and s.refine_default is True  # None: each profile's default
    assert s.indoor_model.name == "indoor.onnx" and s.indoor_model.exists()
    assert s.outdoor_model.name == "outdoor.onnx" and s.outdoor_model.exists()
    assert s.api_key is None and s.require_cuda is False


def test_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    env = {
        "EQUIGSPR_INDOOR_MODEL": str(tmp_path / "a.onnx"),
        "EQUIGSPR_PROVIDERS": "cuda, cpu",
        "EQUIGSPR_REQUIRE_CUDA": "yes",
        "EQUIGSPR_INTRA_OP_THREADS": "3",
        "EQUIGSPR_BATCH_MAX_SIZE": "4",
        "EQUIGSPR_BATCH_MAX_WAIT_MS": "2.5",
        "EQUIGSPR_MAX_BODY_BYTES": "2048",
        "EQUIGSPR_MAX_POINTS": "99",
        "EQUIGSPR_MAX_BATCH_PAIRS": "3",
        "EQUIGSPR_MAX_IN_FLIGHT": "7",
        "EQUIGSPR_API_KEY": "s3cret",
        "EQUIGSPR_LOG_FORMAT": "TEXT",
        "EQUIGSPR_LOG_LEVEL": "debug",
        "EQUIGSPR_DEFAULT_SOLVER": "regression",
        "EQUIGSPR_REFINE_DEFAULT": "0",
    }
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    s = Settings()
    assert s.indoor_model == tmp_path / "a.onnx"
    assert s.providers == ["CUDAExecutionProvider", "CPUExecutionProvider"]
    assert s.require_cuda and s.intra_op_threads == 3 and s.batch_max_size == 4 and s.batch_max_wait_ms == 2.5
    assert (s.max_body_bytes, s.max_points, s.max_batch_pairs, s.max_in_flight) == (2048, 99, 3, 7)
    assert s.api_key is not None and s.api_key.get_secret_value() == "s3cret" and "s3cret" not in repr(s)
    assert s.log_format == "text" and s.log_level == "DEBUG"
    assert s.default_solver == "regression" and s.refine_default is False


def test_provider_lists(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("EQUIGSPR_PROVIDERS", '["TensorrtExecutionProvider", "cpu"]')
    assert Settings().providers == ["TensorrtExecutionProvider", "CPUExecutionProvider"]
    monkeypatch.setenv("EQUIGSPR_PROVIDERS", "cpu")
    monkeypatch.setenv("EQUIGSPR_REQUIRE_CUDA", "true")
    assert Settings().providers[0] == "CUDAExecutionProvider"  # strict mode puts CUDA first
    monkeypatch.setenv("EQUIGSPR_API_KEY", "")
    assert Settings().api_key is None


@pytest.mark.parametrize(
    "name,value",
    [
        ("EQUIGSPR_DEFAULT_SOLVER", "magic"),
        ("EQUIGSPR_LOG_FORMAT", "xml"),
        ("EQUIGSPR_BATCH_MAX_SIZE", "0"),
        ("EQUIGSPR_PORT", "70000"),
    ],
)
def test_invalid_values_refused(monkeypatch: pytest.MonkeyPatch, name: str, value: str) -> None:
    monkeypatch.setenv(name, value)
    with pytest.raises(ValidationError):
        Settings()


def test_every_field_documented() -> None:
    for name, field in Settings.model_fields.items():
        assert field.description and len(field.description) > 20, name


def test_every_registration_tunable_has_one_line_and_a_variable(monkeypatch: pytest.MonkeyPatch) -> None:
    """``RegistrationConfig``: each section and field says what it is in one line, with
    no measurement (those are docs/decisions.md's), and is set by its variable."""
    from pydantic import BaseModel

    from model.registration.config import RegistrationConfig

    sections = RegistrationConfig.model_fields
    assert {"fpfh", "icp", "acceptance"} <= set(sections)
    for section, info in sections.items():
        assert info.description, section
        kind = info.annotation
        assert isinstance(kind, type) and issubclass(kind, BaseModel), section
        for name, field in kind.model_fields.items():
            desc = field.description or ""
            assert 20 < len(desc) <= 200 and "\n" not in desc, f"{section}.{name}: one line of description"
            assert not re.search(r"\d ?(ms|%)|\bvs\b|\d ?-> ?\d", desc), f"{section}.{name}: a measurement"
    for var, value in (("FPFH__MAX_POINTS", "5000"), ("ICP__END_VOXELS", "2.0"), ("ACCEPTANCE__MIN_FITNESS", "0.3")):
        monkeypatch.setenv(f"EQUIGSPR_REGISTRATION__{var}", value)
    reg = Settings().registration
    assert (reg.fpfh.max_points, reg.icp.end_voxels, reg.acceptance.min_fitness) == (5000, 2.0, 0.3)
    assert reg.icp.start_spacings == RegistrationConfig().icp.start_spacings  # the others keep their defaults


def test_docs_table_matches_fields() -> None:
    doc = (REPO / "docs" / "settings.md").read_text()
    assert settings_table() in doc, "docs/settings.md is stale: regenerate with `python -m service.settings`"
    for name in Settings.model_fields:
        assert f"`EQUIGSPR_{name.upper()}" in doc  # a section: its fields, EQUIGSPR_<NAME>__...
