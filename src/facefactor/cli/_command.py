"""What the subcommand modules share: a command's parser made from the function that runs it,
and the options many commands take (``--overwrite``, ``--seed``, ``--quiet``)."""

from __future__ import annotations

import argparse
import inspect
from typing import Any, Callable

__all__ = ["add_command", "add_overwrite", "add_quiet", "add_seed"]

_DOCSTRING: Any = object()


def add_command(sub: argparse._SubParsersAction, name: str, run: Callable[[argparse.Namespace], Any],
                help: str, description: str | None = _DOCSTRING, **kwargs: Any) -> argparse.ArgumentParser:
    """Add the subcommand ``name``, run by ``run(args) -> int | None``.

    Args:
        sub: the subparsers to add it to.
        name: the command's name.
        run: what it does (``func`` of the parsed arguments).
        help: the one line of the command list.
        description: the ``--help`` text; by default ``run``'s docstring (argparse refills its
            lines), none without one.
        kwargs: passed to ``add_parser`` (``epilog``, ``intermixed``).
    """
    if description is _DOCSTRING:
        description = inspect.getdoc(run)
    p = sub.add_parser(name, help=help, description=description, **kwargs)
    p.set_defaults(func=run)
    return p


def add_overwrite(p: argparse.ArgumentParser, what: str) -> None:
    """``--overwrite``: replace ``what`` (e.g. "an existing store at OUT")."""
    p.add_argument("--overwrite", action="store_true", help=f"replace {what}")


def add_seed(p: argparse.ArgumentParser, help: str, *, default: int | None = 0, metavar: str | None = None) -> None:
    """``--seed S`` (an int, default 0)."""
    p.add_argument("--seed", type=int, default=default, metavar=metavar, help=help)


def add_quiet(p: argparse.ArgumentParser, help: str = "no progress lines on stderr") -> None:
    """``--quiet``: no progress lines."""
    p.add_argument("--quiet", action="store_true", help=help)
