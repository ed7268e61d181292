"""``facefactor report RUN [RUN ...] [--store STORE] --out report.html``: one self-contained HTML page
of metrics and figures for trained runs (facefactor.viz.report).

Without ``--store`` (or ``--split``) the first run's, from its ``RUN/config.json``, are used, and
the command says so."""

from __future__ import annotations

import argparse
from pathlib import Path

from facefactor.cli._command import add_command, add_seed
from facefactor.cli._runs import add_split_option, run_store_and_split

__all__ = ["register"]


def _run(args: argparse.Namespace) -> int:
    """A self-contained HTML page (images embedded) with the metric tables of the runs side by side,
    cumulative error curves, best / median / worst reconstructions with error heatmaps and, for
    models that disentangle, decomposition, interpolation and transfer figures."""
    from facefactor.viz.report import write_report
    if args.cell < 32 or args.cell > 1024:
        raise ValueError(f"--cell: expected 32 to 1024 pixels, got {args.cell}")
    store, split = run_store_and_split(args.runs[0], args.store, args.split)
    out = write_report(args.runs, store, args.out, split=split, cell=(args.cell, args.cell),
                       seed=args.seed)
    print(f"wrote {out}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "report", _run, "an HTML report of runs: metrics, error curves and figures")
    p.add_argument("runs", nargs="+", type=Path, metavar="RUN", help="run directories")
    p.add_argument("--store", type=Path, default=None,
                   help="dataset store, its test part is used (default: the store of the first run)")
    p.add_argument("--out", required=True, type=Path, metavar="report.html", help="the HTML file to write")
    add_split_option(p, "the first run's")
    p.add_argument("--cell", type=int, default=160, help="pixels of one rendered face (default 160)")
    add_seed(p, "seed of the faces picked for the figures (default 0)")
