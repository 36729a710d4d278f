"""`voxlung --help` and every command's `--help` are readable by a newcomer.

Every sub-command and every option (except -h) carries a help string, and neither the help
strings nor the descriptions show raw reST markup (double back-quotes, :mod:/:func:/...
roles, **bold**): the module docstrings are the Sphinx pages, argparse gets plain text.
"""

from __future__ import annotations

import argparse
import re

import pytest

from voxlung.cli import build_parser

#: reST that must not reach a terminal
MARKUP = re.compile(r"``|:(mod|func|class|data|meth|attr|obj|ref):|\*\*")

#: commands whose modules other helpers of issue 24 own: their help strings land with them
#: (remove the mark once they do)
_PENDING: set[str] = set()


def _subparsers(parser: argparse.ArgumentParser):
    return [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]


def _walk(parser: argparse.ArgumentParser, prefix: str = "voxlung"):
    """(name, parser) of ``parser`` and every sub-parser below it."""
    yield prefix, parser
    for sub in _subparsers(parser):
        for name, p in sub.choices.items():
            yield from _walk(p, f"{prefix} {name}")


def _problems(name: str, parser: argparse.ArgumentParser) -> list[str]:
    bad = []
    if parser.description and MARKUP.search(parser.description):
        bad.append(f"{name}: the description shows reST markup")
    for a in parser._actions:
        if isinstance(a, argparse._HelpAction):
            continue
        label = f"{name} {'/'.join(a.option_strings) or a.dest}"
        if not (a.help or "").strip() or a.help == argparse.SUPPRESS:
            bad.append(f"{label}: no help")
        elif MARKUP.search(a.help):
            bad.append(f"{label}: help shows reST markup: {a.help!r}")
        if isinstance(a, argparse._SubParsersAction):
            for c in a._choices_actions:
                if not (c.help or "").strip():
                    bad.append(f"{name} {c.dest}: the command has no help")
                elif MARKUP.search(c.help):
                    bad.append(f"{name} {c.dest}: command help shows reST markup")
    return bad


def _commands():
    sub = _subparsers(build_parser())[0]
    return [pytest.param(c, marks=pytest.mark.xfail(
                reason="owned by another helper of issue 24; its help strings land with it",
                strict=False)) if c in _PENDING else c for c in sub.choices]


def test_the_top_level_has_help_for_every_option_and_command():
    assert _problems("voxlung", build_parser()) == []


@pytest.mark.parametrize("command", _commands())
def test_every_option_of_every_command_has_plain_help(command):
    parser = _subparsers(build_parser())[0].choices[command]
    bad = [p for name, sp in _walk(parser, f"voxlung {command}") for p in _problems(name, sp)]
    assert bad == [], "\n".join(bad)


def test_the_check_sees_a_missing_help_and_raw_markup():
    """The walk can fail: an option without help and a reST description are found."""
    p = argparse.ArgumentParser(description="see :mod:`voxlung.x`")
    p.add_argument("--size")
    p.add_argument("--bold", help="a **bold** claim")
    bad = _problems("x", p)
    assert len(bad) == 3, bad
