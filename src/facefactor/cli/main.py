"""Entry point of the ``facefactor`` command.

Every subcommand lives in a module of this package that defines ``register(subparsers)``;
each registered parser sets ``func`` to a callable taking the parsed arguments and returning
an exit code (or None for 0). Errors reach the user as one line on stderr and a non-zero exit,
never a traceback, unless ``--debug`` is given.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import warnings

import facefactor

__all__ = ["main", "entry", "build_parser"]

# Subcommand modules, in the order they appear in --help. A module that is not importable
# (not installed in this copy) is skipped.
_COMMAND_MODULES = (
    "facefactor.cli.data",
    "facefactor.cli.metrics",
    "facefactor.cli.train",
    "facefactor.cli.eval",
    "facefactor.cli.decode",
    "facefactor.cli.parts",
    "facefactor.cli.apps",
    "facefactor.cli.fit",
    "facefactor.cli.demo",
    "facefactor.cli.report",
    "facefactor.cli.serve",
    "facefactor.cli.zoo",
)

# Exceptions that mean bad input or environment, reported as one line.
_USER_ERRORS = (ValueError, TypeError, KeyError, OSError, ImportError, RuntimeError)


class _Parser(argparse.ArgumentParser):
    """ArgumentParser whose usage errors are one line and exit code 2.

    ``intermixed=True`` (a subcommand's ``add_parser(..., intermixed=True)``) lets positionals
    follow the options (``facefactor train METHOD STORE --out RUN latent=50``): plain argparse
    assigns an empty list to a ``nargs="*"`` positional as soon as it has read the ones before,
    so values after an option would be "unrecognized"; intermixed parsing reads all options
    first, then every positional.
    """

    def __init__(self, *args, intermixed: bool = False, **kwargs):  # type: ignore[no-untyped-def]
        super().__init__(*args, **kwargs)
        self._intermixed = intermixed
        self._inner = False

    def parse_known_args(self, args=None, namespace=None):  # type: ignore[no-untyped-def]
        if not self._intermixed or self._inner:
            return super().parse_known_args(args, namespace)
        self._inner = True
        try:
            return self.parse_known_intermixed_args(args, namespace)
        finally:
            self._inner = False

    def error(self, message: str) -> None:  # noqa: D401 - argparse API
        # ``self.prog`` already starts with "facefactor" (e.g. "facefactor train"): one prefix.
        self.exit(2, f"{self.prog}: error: {message}\n")


# One example per command, shown at the end of its --help (README's commands, names as there).
_EXAMPLES = {
    "data import": "facefactor data import facewarehouse /data/FaceWarehouse stores/fwh --units mm --align",
    "data info": "facefactor data info stores/fw --json",
    "data export": "facefactor data export stores/fw meshes/ --split default:test --format ply",
    "data synth": "facefactor data synth fw stores/fw-proc --source procedural --ids 30",
    "data render": "facefactor data render stores/fw --out grid.png --select 0-5 --color parts",
    "data fetch-ict": "facefactor data fetch-ict ~/ICT-FaceKit",
    "metrics": "facefactor metrics pred/ gt/ --regions --json metrics.json",
    "eval": "facefactor eval runs/coma --refine 20 --json runs/coma/eval.json",
    "transfer": "facefactor transfer runs/linear --identity stores/fw#id0003/neutral "
                "--expression stores/fw#id0007/smile --out smile.obj",
    "neutralize": "facefactor neutralize runs/linear face.obj --out neutral.obj",
    "interpolate": "facefactor interpolate runs/linear stores/fw#id0003/smile stores/fw#id0003/anger "
                   "--factor expression --steps 5 --out interp/",
    "sample": "facefactor sample runs/linear -n 8 --out samples/",
    "recognize": "facefactor recognize runs/linear --gallery stores/fw --probe stores/fw",
    "edit": "facefactor edit runs/linear stores/fw#id0003/neutral --factor identity --direction pc1 "
            "--amount 2 --out edited.obj",
    "demo": "facefactor demo --out ~/.cache/facefactor/demo",
    "report": "facefactor report runs/linear runs/bilinear --store stores/fw --out report.html",
    "serve": "facefactor serve runs/linear --store stores/fw",
    "fit": "facefactor fit runs/linear scan.ply --landmarks scan.lmk.txt --out fits/scan",
    "register": "facefactor register scan.ply --template stores/fw --model runs/linear --out scan_registered.obj",
    "data register": "facefactor data register scans/ stores/mine --template stores/fw --model runs/linear",
    "data swap": "facefactor data swap stores/fw swapped.obj --a 0 --b 47 --parts nose,mouth",
    "data sdf": "facefactor data sdf stores/scape stores/scape.sdf --workers 2",
    "decode": "facefactor decode runs/parts-sdf runs/parts-sdf/train_codes.safetensors --name id0001/e00 "
              "--resolution 128 --out face.obj",
    "edit-part": "facefactor edit-part runs/parts-sdf runs/parts-sdf/train_codes.safetensors --name id0001/1_neutral "
                 "--store stores/scape --part nose --axis x --scale 1.2 --out edits/wider-nose",
}


def _add_examples(parser: argparse.ArgumentParser, path: str = "") -> None:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                key = f"{path} {name}".strip()
                if not sub.epilog and key in _EXAMPLES:
                    sub.epilog = f"example: {_EXAMPLES[key]}"
                _add_examples(sub, key)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="facefactor", description=facefactor.__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"facefactor {facefactor.__version__}")
    parser.add_argument("--debug", action="store_true", help="show full tracebacks on errors")
    parser.add_argument("-q", "--quiet", action="store_true", dest="global_quiet",
                        help="no progress bars or progress lines (errors and results still print)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in _COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as err:
            if err.name == name:
                continue
            raise
        module.register(sub)
    _add_examples(parser)
    return parser


def _message(err: BaseException) -> str:
    if isinstance(err, KeyError) and err.args:
        return str(err.args[0])
    text = str(err) or type(err).__name__
    return " ".join(text.split("\n"))


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:  # noqa: ANN001
    """``warnings.showwarning`` for the CLI: "facefactor: warning: ..." on one line, no source."""
    text = " ".join(str(message).split())
    print(f"facefactor: warning: {text}", file=sys.stderr if file is None else file)


def main(argv: list[str] | None = None) -> int:
    """Run the CLI on ``argv`` and return the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    from facefactor import progress

    shown, was_quiet = warnings.showwarning, progress._QUIET
    if not args.debug:
        warnings.showwarning = _one_line_warning
    if args.global_quiet or getattr(args, "quiet", False):  # a subcommand's own --quiet too
        progress.set_quiet(True)
    try:
        return _dispatch(parser, args)
    finally:
        # main() called in-process (tests, scripts) leaves both settings as they were
        progress._QUIET, warnings.showwarning = was_quiet, shown


def _dispatch(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    if getattr(args, "func", None) is None:
        parser.print_help(sys.stderr)
        return 2
    try:
        code = args.func(args)
    except BrokenPipeError:
        # The reader went away (``facefactor data info --json | head``): not an error of ours.
        # Point stdout at devnull so the interpreter's final flush does not fail again.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:
        print("facefactor: interrupted", file=sys.stderr)
        return 130
    except _USER_ERRORS as err:
        if args.debug:
            raise
        print(f"facefactor: error: {_message(err)}", file=sys.stderr)
        return 1
    return int(code or 0)


def entry() -> None:
    """Console-script entry point."""
    sys.exit(main())
