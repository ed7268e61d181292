"""``facefactor train METHOD STORE --out RUN [--config YAML] [--split NAME] [key=value ...]``.

Trains any registered method (facefactor.models) on a dataset store into a run directory; the
work is :func:`facefactor.workflow.train_run`. Config values come from the method's ``Config``
dataclass defaults, then ``--config YAML``, then the ``key=value`` pairs (nested keys with dots).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

__all__ = ["register", "run"]


class _IntermixedMixin:
    """Lets the ``key=value`` positionals follow the options (``... --out RUN latent=50``).

    Plain argparse assigns an empty list to a ``nargs="*"`` positional as soon as it has read
    METHOD and STORE, so overrides after ``--out RUN`` would be "unrecognized"; intermixed parsing
    reads all options first, then every positional.
    """

    _ff_inner = False

    def parse_known_args(self, args=None, namespace=None):  # type: ignore[no-untyped-def]
        if self._ff_inner:
            return super().parse_known_args(args, namespace)  # type: ignore[misc]
        self._ff_inner = True
        try:
            return self.parse_known_intermixed_args(args, namespace)  # type: ignore[attr-defined]
        finally:
            self._ff_inner = False


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``facefactor train`` to the CLI."""
    p = subparsers.add_parser(
        "train", help="train a model (pca, linear, bilinear, ...) on a dataset store",
        description="Train a registered method on a store's split into a run directory RUN: "
                    "RUN/config.json, RUN/model.safetensors + model.json, RUN/train_summary.json.")
    p.add_argument("method", metavar="METHOD", help="model name (see facefactor.models.available_models)")
    p.add_argument("store", metavar="STORE", help="the dataset store directory")
    p.add_argument("--out", required=True, metavar="RUN", help="the run directory to create")
    p.add_argument("--config", default=None, metavar="YAML", help="config values (YAML mapping)")
    p.add_argument("--split", default=None, metavar="NAME",
                   help='split to train on (default: "default", else the store\'s first split)')
    p.add_argument("--part", default="train", choices=("train", "test", "val", "all"),
                   help="part of the split to train on (default train; all: every sample of the store)")
    p.add_argument("--seed", type=int, default=None, metavar="S",
                   help="random seed (sets the config's seed; default: the config's, else 0)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run that holds a model")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides, e.g. latent=50")
    p.set_defaults(func=run)
    p.__class__ = type("TrainParser", (_IntermixedMixin, type(p)), {})


def run(args: argparse.Namespace) -> int:
    from facefactor.workflow import train_run

    for item in args.overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r} is not of the form key=value")
    out = train_run(args.method, args.store, args.out, config_yaml=args.config, overrides=args.overrides,
                    split=args.split, part=args.part, seed=args.seed, overwrite=args.overwrite)
    summary = json.loads((Path(out) / "train_summary.json").read_text())
    where = "all samples" if summary["part"] == "all" else f"split {summary['split']!r} {summary['part']}"
    print(f"trained {args.method} on {summary['n_train_samples']} samples ({where}) in "
          f"{summary['train_time_s']:.2f} s -> {out}")
    return 0
