"""The README's commands work as written on the machine its install commands set up."""

from __future__ import annotations

import re
import shlex
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def shell_lines(text: str) -> list[str]:
    """The command lines of the README's ```bash / ```console blocks (comments dropped)."""
    lines = []
    for block in re.findall(r"```(?:bash|console|sh)\n(.*?)```", text, flags=re.S):
        for line in block.splitlines():
            line = line.strip().removeprefix("$ ")
            if line and not line.startswith("#"):
                lines.append(line.split("  #")[0].strip())
    return lines


def commands(line: str) -> list[list[str]]:
    """The simple commands of a line, split at &&, ||, ; and |."""
    return [shlex.split(part) for part in re.split(r"\s*(?:&&|\|\||;|\|)\s*", line) if part.strip()]


def test_the_console_script_is_run_from_the_venv_it_was_installed_into() -> None:
    """The install commands put `equigspr` in .venv/bin without activating the venv: a
    bare `equigspr` is not on the PATH there."""
    text = (REPO / "README.md").read_text()
    bare = [line for line in shell_lines(text) for cmd in commands(line) if cmd and cmd[0] == "equigspr"]
    assert bare == []
    inline = re.findall(r"\|\s*`(equigspr [^`]*)`", text)  # the measured-numbers table names commands too
    assert inline == []
    assert any(cmd[0] == ".venv/bin/equigspr" for line in shell_lines(text) for cmd in commands(line))


def test_no_readme_command_overwrites_a_tracked_file_under_docs() -> None:
    """The measured docs (docs/results.json, ...) change only when a maintainer means it."""
    tracked = set(
        subprocess.run(["git", "ls-files", "docs"], cwd=REPO, capture_output=True, text=True, check=True).stdout.split()
    )
    assert "docs/results.json" in tracked
    text = (REPO / "README.md").read_text()
    written = []
    for line in shell_lines(text) + re.findall(r"`(\.venv/bin/equigspr [^`]*)`", text):
        for cmd in commands(line):
            for flag, value in zip(cmd, cmd[1:]):
                if flag in ("--out", "-o", "--output", "--markdown", "--plot", "--tum"):
                    written.append(value)
    assert written, "the README names output files"
    assert [w for w in written if w in tracked] == []
