"""cli._command: a command's parser from the function that runs it, and the shared options."""

from __future__ import annotations

import argparse

from facefactor.cli._command import add_command, add_overwrite, add_quiet, add_seed


def _documented(args: argparse.Namespace) -> int:
    """Does   one
    thing to OUT."""
    return 0


def _bare(args: argparse.Namespace) -> int:
    return 0


def test_add_command_wires_run_help_and_docstring_description():
    parser = argparse.ArgumentParser(prog="ff")
    sub = parser.add_subparsers(dest="cmd")
    p = add_command(sub, "one", _documented, "the one-line help", epilog="example: ff one x")
    add_overwrite(p, "OUT if it exists")
    add_seed(p, "seed of the draws (default 0)", metavar="S")
    add_quiet(p)
    add_command(sub, "bare", _bare, "no description")
    add_command(sub, "given", _documented, "explicit", description="Given text.")
    args = parser.parse_args(["one", "--overwrite", "--seed", "7", "--quiet"])
    assert args.func is _documented and args.overwrite and args.seed == 7 and args.quiet
    args = parser.parse_args(["one"])
    assert not args.overwrite and args.seed == 0 and not args.quiet
    assert parser.parse_args(["bare"]).func is _bare
    choices = sub.choices
    assert choices["one"].description == "Does   one\nthing to OUT." and choices["one"].epilog == "example: ff one x"
    assert "Does one thing to OUT." in choices["one"].format_help()  # argparse refills the docstring
    assert choices["bare"].description is None and choices["given"].description == "Given text."
    text = choices["one"].format_help()
    assert "replace OUT if it exists" in text and "--seed S" in text and "no progress lines on stderr" in text
    assert [a.help for a in sub._choices_actions] == ["the one-line help", "no description", "explicit"]
