"""The package boundaries, read from the source (lazy imports in functions included):
- the model side (``model/``, ``export/``) never imports the service;
- the torch-free side (the service, and the engine, pipeline, geometry and runtime
  modules it runs) never imports torch nor the torch side (``model.network``,
  ``model.training``, ``export``), except the training-side commands of
  ``service/cli.py`` (train, evaluate, export), which import theirs lazily.
``tests/service/test_providers_and_cli.py`` checks at run time that serving loads no torch."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def imported_modules(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every absolute import in a file, including lazy ones in functions."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.lineno, node.module))
    return out


def test_the_scan_sees_lazy_imports(tmp_path: Path) -> None:
    f = tmp_path / "m.py"
    f.write_text("import numpy\n\ndef g():\n    from service.engine import X\n    import service\n")
    assert imported_modules(f) == [(1, "numpy"), (4, "service.engine"), (5, "service")]


@pytest.mark.parametrize("package", ["model", "export"])
def test_the_model_side_never_imports_the_service(package: str) -> None:
    files = sorted((REPO / package).rglob("*.py"))
    assert files
    bad = [
        f"{f.relative_to(REPO)}:{line} imports {mod}"
        for f in files
        for line, mod in imported_modules(f)
        if mod == "service" or mod.startswith("service.")
    ]
    assert not bad, "\n".join(bad)


#: packages that the service imports and that must not need torch
TORCH_FREE = ["service", "model/engine", "model/registration", "model/geometry", "model/runtime"]
TORCH_SIDE = ("torch", "model.network", "model.training", "export")
#: the console script's training-side commands (train, evaluate, export): imported lazily
ALLOWED = {
    "service/cli.py": {"model.training.config", "model.training.train", "model.training.evaluate", "export.onnx_export"}
}


def torch_side(module: str) -> bool:
    return any(module == p or module.startswith(p + ".") for p in TORCH_SIDE)


def test_the_scan_tells_the_torch_side():
    assert torch_side("torch.nn") and torch_side("model.training.evaluate") and torch_side("export")
    assert not torch_side("torchvision_like") and not torch_side("model.engine.onnx_engine")


@pytest.mark.parametrize("package", TORCH_FREE)
def test_the_torch_free_side_never_imports_torch(package: str) -> None:
    files = sorted((REPO / package).rglob("*.py"))
    assert files
    bad = []
    for f in files:
        rel = str(f.relative_to(REPO))
        for line, mod in imported_modules(f):
            if torch_side(mod) and mod not in ALLOWED.get(rel, set()):
                bad.append(f"{rel}:{line} imports {mod}")
    assert not bad, "\n".join(bad)
