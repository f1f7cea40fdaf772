"""docs/client.md's example outputs are docs/client_examples.py's real runs, and still true."""

from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path

import numpy as np
import pytest

from service import client_cli
from service.local import LocalRegistrar

REPO = Path(__file__).resolve().parents[2]
DOC = REPO / "docs" / "client.md"
DATA = REPO.parent / "shared" / "data"
KITTI = DATA / "kitti-00"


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
    assert re.search(r"<!-- examples-load: \d+\.\d -->", text), "the load the times were measured under"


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
        re.findall(r"model\s+\S+ ([\w.-]+) on ", DOC.read_text())
    )
    assert shown == {version}, (
        f"docs/client.md shows {shown}, the shipped indoor model is {version}: "
        "rerun .venv/bin/python docs/client_examples.py"
    )


_NUMBER = re.compile(r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?")
#: what changes from run to run (stage times, request ids) or names this run's files
_VOLATILE = (
    re.compile(r"^\s*(?:#\s*)?(?:timings_ms|request_id|plot)\b.*$", re.M),
    re.compile(r"total=[\d.]+ ms|request_id=\w+"),
)


def _words_and_numbers(text: str) -> tuple[list[list[str]], np.ndarray]:
    """An output's lines as their words (each number the word ``#``, its sign included) and
    all its numbers. Stage times, request ids and plot paths are left out: they differ on
    every run."""
    for pattern in _VOLATILE:
        text = pattern.sub("", text)
    lines = [line for line in text.splitlines() if line.strip()]
    return [_NUMBER.sub(" # ", line).split() for line in lines], np.array(
        [float(x) for line in lines for x in _NUMBER.findall(line)]
    )


def _assert_same_output(shown: str, fresh: str, what: str) -> None:
    """Same lines, same words, the same numbers to the printed precision (1e-3)."""
    (w_shown, n_shown), (w_fresh, n_fresh) = _words_and_numbers(shown), _words_and_numbers(fresh)
    hint = f"{what}: docs/client.md differs from a fresh run: rerun .venv/bin/python docs/client_examples.py"
    assert w_shown == w_fresh, f"{hint}\nshown:\n{shown}\nfresh:\n{fresh}"
    np.testing.assert_allclose(n_shown, n_fresh, rtol=1e-3, atol=1e-3, err_msg=hint)


def test_the_register_and_python_examples_match_a_fresh_run() -> None:
    """Every line of the two examples on one dev pair (the command's output, the Python
    client's repr) but times and ids is what the shipped models and today's code print."""
    mod = _script()
    register = next(e for e in mod.examples() if e.name == "register")
    src, tgt = (DATA / a.removeprefix("data/") for a in register.argv[2:4])
    with LocalRegistrar() as reg:  # what `equigspr register` runs without --url
        res = reg.register(src, tgt, profile="indoor")
    blocks = mod.blocks(DOC.read_text())
    shown_cli = blocks["register"].split("\n", 2)[2].rsplit("\n```", 1)[0]
    _assert_same_output(shown_cli, client_cli.format_result(res), "register")
    shown_repr = blocks["python"].rsplit("\n```", 1)[0].split("print(r)\n", 1)[1]
    _assert_same_output(shown_repr.removeprefix("# "), repr(res), "python")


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
