"""``facefactor report RUN [RUN ...] [--store STORE] --out report.html``: one self-contained HTML page
of metrics and figures for trained runs (facefactor.viz.report).

Without ``--store`` (or ``--split``) the first run's, from its ``RUN/config.json``, are used, and
the command says so."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["register"]


def _run(args: argparse.Namespace) -> int:
    from facefactor.viz.report import write_report
    from facefactor.workflow import run_store_split

    if args.cell < 32 or args.cell > 1024:
        raise ValueError(f"--cell: expected 32 to 1024 pixels, got {args.cell}")
    store, split, notes = run_store_split(args.runs[0], args.store, args.split)
    for note in notes:
        print(f"using the run's {note}")
    out = write_report(args.runs, store, args.out, split=split, cell=(args.cell, args.cell),
                       seed=args.seed)
    print(f"wrote {out}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="an HTML report of runs: metrics, error curves and figures",
                       description="A self-contained HTML page (images embedded) with the metric tables "
                                   "of the runs side by side, cumulative error curves, best / median / "
                                   "worst reconstructions with error heatmaps and, for models that "
                                   "disentangle, decomposition, interpolation and transfer figures.")
    p.add_argument("runs", nargs="+", type=Path, metavar="RUN", help="run directories")
    p.add_argument("--store", type=Path, default=None,
                   help="dataset store, its test part is used (default: the store of the first run)")
    p.add_argument("--out", required=True, type=Path, metavar="report.html", help="the HTML file to write")
    p.add_argument("--split", default=None,
                   help="split name (default: the first run's, else \"default\", else the store's first)")
    p.add_argument("--cell", type=int, default=160, help="pixels of one rendered face (default 160)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_run)
