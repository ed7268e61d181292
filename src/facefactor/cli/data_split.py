"""``facefactor data split STORE``: a held-out split of identities for a store (e.g. one imported
from your own meshes, which has no built-in split)."""

from __future__ import annotations

import argparse

from facefactor.cli._command import add_command, add_overwrite, add_seed
from facefactor.cli._types import positive_int as _positive_int

__all__ = ["register_data"]


def _fraction(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a fraction in (0, 1), got {text!r}") from None
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"expected a fraction in (0, 1), got {text!r}")
    return value


def _names(text: str) -> list[str]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise argparse.ArgumentTypeError("expected identity names separated by commas, e.g. id0003,id0007")
    return names


def _split(args: argparse.Namespace) -> int:
    """Add a split to STORE's splits.json whose test identities are never trained on: name them, or
    draw a fraction (or number) of the identities at random with --seed."""
    from facefactor.data import Store
    from facefactor.data.splits import identity_split, save_split

    store = Store.open(args.store)
    val = {"val_fraction": args.val_fraction} if args.val_fraction is not None else {}
    split = identity_split(store.samples.identity, test_identities=args.test_identities,
                           n_test=args.test_count, test_fraction=args.test_fraction,
                           seed=args.seed, name=args.name, **val)
    save_split(args.store, split, overwrite=args.overwrite)
    ids = store.samples.identity
    test_ids = sorted(set(ids[split.test].tolist()))
    val_text = "" if split.val is None else f", val {len(split.val)}"
    print(f"split {args.name!r} of {store.path}: train {len(split.train)} samples, test {len(split.test)} "
          f"samples{val_text}; test identities ({len(test_ids)}): {', '.join(test_ids)}")
    print(f"use it with: facefactor train METHOD {args.store} --split {args.name} --out RUN")
    return 0


def register_data(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "split", _split, "add a held-out split of identities to a store (for your own data)",
                    epilog="example: facefactor data split stores/mine --test-fraction 0.1 --seed 0 --name heldout")
    p.add_argument("store", metavar="STORE", help="the dataset store directory")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--test-identities", type=_names, metavar="A,B,...",
                       help="the test identities by name, separated by commas")
    which.add_argument("--test-fraction", type=_fraction, metavar="F",
                       help="draw this fraction of the identities (rounded, at least one) for test")
    which.add_argument("--test-count", type=_positive_int, metavar="N", help="draw N identities for test")
    p.add_argument("--val-fraction", type=_fraction, default=None, metavar="F",
                   help="also draw this fraction of the identities for a val part (default none)")
    add_seed(p, "seed of the random draw (default 0)", metavar="S")
    p.add_argument("--name", default="heldout", metavar="N", help="the split's name (default heldout)")
    add_overwrite(p, "a split of the same name")
