"""The console script's help says what each flag does, and what the product really does."""

from __future__ import annotations

import argparse

import pytest

from model.registration import default_solver
from service.cli import build_parser


def subparsers(ap: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    action = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


COMMANDS = ["serve", "train", "register", "batch", "odometry", "evaluate", "export"]


def test_every_command_is_there() -> None:
    assert sorted(subparsers(build_parser())) == sorted(COMMANDS)


@pytest.mark.parametrize("command", COMMANDS)
def test_every_flag_has_a_help_text(command: str) -> None:
    parser = subparsers(build_parser())[command]
    bare = [
        a.option_strings or [a.dest]
        for a in parser._actions
        if not isinstance(a, argparse._HelpAction) and not (a.help or "").strip()
    ]
    assert bare == [], f"equigspr {command}: flags without help: {bare}"


@pytest.mark.parametrize("command", ["register", "batch", "odometry"])
def test_the_solver_help_names_the_real_defaults(command: str) -> None:
    text = subparsers(build_parser())[command].format_help()
    defaults = {default_solver("indoor"), default_solver("outdoor")}
    flat = " ".join(text.split())
    assert f"else the profile's: {' / '.join(sorted(defaults))})" in flat
    assert "default: the service's default, 'correspondence'" not in flat


def test_register_help_names_las_and_laz() -> None:
    flat = " ".join(subparsers(build_parser())["register"].format_help().split())
    assert ".las, .laz" in flat


def test_odometry_help_names_bags_and_tum() -> None:
    flat = " ".join(subparsers(build_parser())["odometry"].format_help().split())
    for word in ("--topic", "--start", "--end", "--stride", "TUM", "rosbag2", "mcap"):
        assert word in flat
