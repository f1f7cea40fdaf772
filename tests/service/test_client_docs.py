"""docs/client.md's example outputs are docs/client_examples.py's real runs, and still true."""

from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path

import pytest

from service import client_cli
from service.local import LocalRegistrar

REPO = Path(__file__).resolve().parents[2]
DOC = REPO / "docs" / "client.md"
KITTI = REPO.parent / "shared" / "data" / "kitti-00"


def _script():
    spec = importlib.util.spec_from_file_location("client_examples", REPO / "docs" / "client_examples.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("client_examples", mod)  # dataclasses look their module up there
    spec.loader.exec_module(sys.modules["client_examples"])  # type: ignore[union-attr]
    return sys.modules["client_examples"]


def test_the_examples_are_the_scripts() -> None:
    mod = _script()
    text = DOC.read_text()
    have = mod.blocks(text)
    assert list(have) == [e.name for e in mod.examples()]
    for e in mod.examples():
        assert mod.shown_command(have[e.name]) == e.shown, e.name
        assert len(have[e.name].splitlines()) > 3, f"{e.name}: no output recorded"
    assert re.search(r"<!-- examples-made-at: [0-9a-f]{7,} -->", text), "made by the script at a commit"


def test_no_output_outside_the_generated_examples() -> None:
    """A console block that shows output is a generated example; hand-written blocks show
    commands only."""
    text = _script()._BLOCK.sub("", DOC.read_text())
    for block in re.findall(r"```console\n(.*?)```", text, flags=re.S):
        assert all(line.startswith("$ ") for line in block.splitlines() if line.strip()), block
    assert "# RegistrationResponse(" not in text


def test_the_model_in_the_examples_is_the_shipped_one() -> None:
    with LocalRegistrar(threads=1) as reg:
        version = reg.engine("indoor").info.version
    shown = set(re.findall(r"model=([\w.-]+),", DOC.read_text())) | set(
        re.findall(r"model\s+\S+ ([\w.-]+) on ", DOC.read_text()))
    assert shown == {version}, f"docs/client.md shows {shown}, the shipped indoor model is {version}: " \
                               "rerun .venv/bin/python docs/client_examples.py"


def test_the_odometry_example_matches_a_fresh_run(tmp_path: Path, capsys) -> None:
    """The issue's stale example said 1.80 m for a 3.57 m path: the number must be today's."""
    if not KITTI.is_dir():
        pytest.fail(f"{KITTI} is missing (the dev data beside the repository)")
    rc = client_cli.main(["odometry", str(KITTI), "--out", str(tmp_path / "p.txt"), "--no-progress", "--threads", "2"])
    assert rc == 0
    fresh = re.search(r"path length\s+([\d.]+) m; final position (\[[^\]]*\])", capsys.readouterr().out)
    body = _script().blocks(DOC.read_text())["odometry"]
    shown = re.search(r"path length\s+([\d.]+) m; final position (\[[^\]]*\])", body)
    assert fresh and shown
    assert shown.groups() == fresh.groups(), "rerun .venv/bin/python docs/client_examples.py"
