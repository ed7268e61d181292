"""``facefactor train METHOD STORE --out RUN [--config YAML] [--split NAME] [key=value ...]``.

Trains any registered method (facefactor.models) on a dataset store into a run directory; the
work is :func:`facefactor.workflow.train_run`. Config values come from the method's ``Config``
dataclass defaults, then ``--config YAML``, then the ``key=value`` pairs (nested keys with dots).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from facefactor.cli._command import add_command, add_overwrite, add_seed

__all__ = ["register", "run"]


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``facefactor train`` to the CLI."""
    p = add_command(
        subparsers, "train", run, "train a model (pca, linear, bilinear, ...) on a dataset store", intermixed=True,
        description="Train a registered method on a store's split into a run directory RUN: "
                    "RUN/config.json, RUN/model.safetensors + model.json, RUN/train_summary.json. "
                    f"Methods: {', '.join(_methods())}. A method's config keys and defaults: "
                    "facefactor train METHOD --show-config.",
        epilog="example: facefactor train linear stores/fw --out runs/linear latent_id=40 latent_exp=25")
    p.add_argument("method", metavar="METHOD", help=f"the method: {', '.join(_methods())}")
    p.add_argument("store", metavar="STORE", nargs="?", default=None, help="the dataset store directory")
    p.add_argument("--out", default=None, metavar="RUN", help="the run directory to create (required)")
    p.add_argument("--show-config", action="store_true",
                   help="print the method's config keys with their defaults (as YAML) and exit")
    p.add_argument("--config", default=None, metavar="YAML", help="config values (YAML mapping)")
    p.add_argument("--split", default=None, metavar="NAME",
                   help='split to train on (default: "default", else the store\'s first split)')
    p.add_argument("--part", default="train", choices=("train", "test", "val", "all"),
                   help="part of the split to train on (default train; all: every sample of the store)")
    add_seed(p, "random seed (sets the config's seed; default: the config's, else 0)", default=None, metavar="S")
    add_overwrite(p, "an existing run that holds a model")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides, e.g. latent=50")


def _methods() -> list[str]:
    from facefactor.models import available_models

    return sorted(m for m in available_models() if not m.startswith("_"))


def show_config(method: str) -> str:
    """The method's config defaults as YAML (every key ``key=value`` can set)."""
    import yaml

    from facefactor.config import config_to_dict
    from facefactor.models import get_model_class

    cls = get_model_class(method)
    if cls.Config is None:
        return f"# {method} takes no config\n"
    return f"# {method}: config keys and defaults (set with --config YAML or key=value)\n" + \
        yaml.safe_dump(config_to_dict(cls.Config()), sort_keys=False)


def run(args: argparse.Namespace) -> int:
    from facefactor.workflow import train_run

    if args.show_config:
        print(show_config(args.method), end="")
        return 0
    if args.store is None or args.out is None:
        raise ValueError("facefactor train needs STORE and --out RUN (e.g. facefactor train "
                         f"{args.method} stores/fw --out runs/{args.method})")

    for item in args.overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r} is not of the form key=value")
    out = train_run(args.method, args.store, args.out, config_yaml=args.config, overrides=args.overrides,
                    split=args.split, part=args.part, seed=args.seed, overwrite=args.overwrite)
    summary = json.loads((Path(out) / "train_summary.json").read_text())
    where = "all samples" if summary["part"] == "all" else f"split {summary['split']!r} {summary['part']}"
    print(f"trained {args.method} on {summary['n_train_samples']} samples ({where}) in "
          f"{summary['train_time_s']:.2f} s -> {out}")
    boards = sorted(Path(out).glob("**/tensorboard"))
    if boards:
        print(f"TensorBoard event files: {', '.join(str(b) for b in boards)} (tensorboard --logdir {out})")
    elif list(Path(out).glob("**/log.csv")):
        print(f"training log: {', '.join(str(p) for p in sorted(Path(out).glob('**/log.csv')))} "
              "(for TensorBoard event files: pip install facefactor[tensorboard])")
    return 0
