"""``facefactor metrics PRED GT``: reconstruction metrics between two stores or two mesh folders.

What is compared and how: :mod:`facefactor.metrics.files` (the work is its ``compute_metrics``).
Prints a markdown table and, with ``--json OUT``, writes the document atomically.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from facefactor.cli._command import add_command, add_seed
from facefactor.cli._types import positive_float as _positive_float
from facefactor.cli._types import positive_int as _positive_int

__all__ = ["register", "run"]


def register(subparsers: Any) -> None:
    """Add ``facefactor metrics`` to the CLI."""
    from facefactor.metrics import files
    from facefactor.metrics.surface import DEFAULT_SURFACE_SAMPLES, DEFAULT_TAUS

    p = add_command(subparsers, "metrics", run, "reconstruction metrics between two stores or mesh folders",
                    description=files.__doc__.split("\n\n")[1].replace("\n", " ").replace("``", ""))
    p.add_argument("pred", metavar="PRED", help="predicted meshes: a dataset store or a folder of meshes")
    p.add_argument("gt", metavar="GT", help="ground truth: a dataset store or a folder of meshes")
    p.add_argument("--json", metavar="OUT", type=Path, help="write summaries and per-sample values here")
    p.add_argument("--regions", action="store_true",
                   help="also per region, from GT's region labels (stores) or --region-labels")
    p.add_argument("--region-labels", metavar="NPY", type=Path,
                   help="(V,) integer region label per vertex, for mesh folders (implies --regions)")
    p.add_argument("--region-names", metavar="A,B,...",
                   help="comma-separated region names for --region-labels, label k naming the k-th")
    p.add_argument("--surface", action="store_true",
                   help="also compute SCD and F-scores from surface samples (automatic when the "
                        "topologies differ)")
    p.add_argument("--samples", type=_positive_int, default=DEFAULT_SURFACE_SAMPLES,
                   help=f"surface samples per mesh (default {DEFAULT_SURFACE_SAMPLES})")
    p.add_argument("--region-samples", type=_positive_int, default=None,
                   help="surface samples per region and mesh (default 6000)")
    p.add_argument("--tau", type=_positive_float, nargs="+", default=list(DEFAULT_TAUS),
                   help="F-score thresholds in mm (default 1 5)")
    add_seed(p, "seed of the surface samples (default 0)")


def run(args: argparse.Namespace) -> int:
    """Run ``facefactor metrics``."""
    from facefactor.metrics.files import compute_metrics, format_table

    doc = compute_metrics(args.pred, args.gt, surface=args.surface, regions=args.regions,
                          region_labels=args.region_labels, region_names=args.region_names,
                          samples=args.samples, region_samples=args.region_samples, taus=args.tau,
                          seed=args.seed)
    what = "dataset stores" if doc["kind"] == "store" else "mesh folders"
    print(f"{doc['num_samples']} samples from two {what}, "
          + ("corresponded" if doc["corresponded"] else "different topologies: surface metrics only"))
    print(format_table(doc))
    if args.json is not None:
        from facefactor._jsonfile import write_json

        write_json(args.json, doc, indent=1)
        print(f"wrote {args.json}", file=sys.stderr)
    return 0
