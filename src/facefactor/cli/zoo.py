"""``facefactor zoo list`` / ``facefactor zoo build NAME``: models built locally from named recipes
(facefactor.zoo)."""

from __future__ import annotations

import argparse
import sys

from facefactor.cli._command import add_command

__all__ = ["register"]


def _list(args: argparse.Namespace) -> int:
    from facefactor.zoo import RECIPES, is_built, zoo_dir

    print(f"zoo folder: {zoo_dir()}")
    for name, r in RECIPES.items():
        state = "built" if is_built(name) else "not built"
        print(f"  {name:<14} v{r.version}  {r.method:<9} {state:<9}  {r.about} (build time: {r.stated_time})")
    return 0


def _build(args: argparse.Namespace) -> int:
    from facefactor.zoo import build

    run = build(args.name, rebuild=args.rebuild)
    print(f"ready: facefactor eval {run}   |   import facefactor as ff; ff.zoo.load({args.name!r})")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("zoo", help="models built locally from named recipes: list, build",
                       description="Named, versioned recipes (store preset, method, config, seed) that build a "
                                   "ready model with its eval table into ~/.cache/facefactor/zoo/NAME "
                                   "($FACEFACTOR_ZOO), reused afterwards. Nothing is downloaded.")
    zs = p.add_subparsers(dest="zoo_command", metavar="SUBCOMMAND")

    def _usage(_: argparse.Namespace) -> int:
        p.print_help(sys.stderr)
        return 2

    p.set_defaults(func=_usage)
    add_command(zs, "list", _list, "the recipes and whether each is built",
                     epilog="example: facefactor zoo list")
    bp = add_command(zs, "build", _build, "build a zoo model (store, run, eval.json), or reuse it",
                     epilog="example: facefactor zoo build linear-fw")
    bp.add_argument("name", metavar="NAME", help="a recipe name (facefactor zoo list)")
    bp.add_argument("--rebuild", action="store_true", help="build again even if it is built")
