"""``safear ... --help``: every option of every sub-command has a help text and shows its default (issue 15).

The parser is walked, not listed: a new sub-command or option is checked the day it is added.
"""

from __future__ import annotations

import argparse

import pytest

from server.cli import build_parser

def _walk(parser: argparse.ArgumentParser, path: str = "") -> list[tuple[str, argparse.ArgumentParser]]:
    found = [(path, parser)] if path else []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                found += _walk(sub, f"{path} {name}".strip())
    return found


PARSERS = _walk(build_parser())


def _options(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    return [a for a in parser._actions
            if not isinstance(a, (argparse._HelpAction, argparse._SubParsersAction, argparse._VersionAction))]


def help_problems(parser: argparse.ArgumentParser) -> list[str]:
    """Options of ``parser`` without a help text, or (non-flag, optional ones) whose help shows no default."""
    formatter = parser._get_formatter()
    problems = []
    for action in _options(parser):
        name = "/".join(action.option_strings) or action.dest
        text = formatter._expand_help(action) if action.help else ""
        if not text.strip():
            problems.append(f"{name}: no help")
        elif action.option_strings and not action.required and action.nargs != 0 and "default" not in text:
            problems.append(f"{name}: help shows no default")
    return problems


def test_the_walk_finds_every_subcommand():
    names = {p for p, _ in PARSERS}
    assert {"serve", "run", "bench", "sim export"} <= names


@pytest.mark.parametrize("path,parser", PARSERS, ids=[p for p, _ in PARSERS])
def test_every_option_has_help_showing_its_default(path, parser):
    problems = help_problems(parser)
    assert not problems, f"safear {path}: " + "; ".join(problems)


def test_checker_catches_a_bare_option():
    p = argparse.ArgumentParser()
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--out", help="folder", required=True)
    assert help_problems(p) == ["--frames: no help"]
    q = argparse.ArgumentParser()
    q.add_argument("--frames", type=int, default=300, help="frames")
    assert help_problems(q) == ["--frames: help shows no default"]
