"""The package boundaries: the model side (``model/``, ``export/``) never imports the
service, and the service never imports torch (``tests/service/test_providers_and_cli.py``
checks the latter at run time)."""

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
