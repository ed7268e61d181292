"""What ``facefactor eval`` and ``facefactor report`` share: the store and split of a run,
defaulting to the ones it was trained on (and saying so)."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["add_split_option", "run_store_and_split"]


def add_split_option(p: argparse.ArgumentParser, whose: str) -> None:
    """``--split NAME``, defaulting to ``whose`` run's split (then "default", then the first)."""
    p.add_argument("--split", default=None,
                   help=f"split name (default: {whose} split, else \"default\", else the store's first)")


def run_store_and_split(run: Path, store: Path | None, split: str | None) -> tuple[Path, str | None]:
    """The store and split to use for ``run``; prints what was taken from the run's record."""
    from facefactor.workflow import run_store_split

    store_path, split, notes = run_store_split(run, store, split)
    for note in notes:
        print(f"using the run's {note}")
    return store_path, split
