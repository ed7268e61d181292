"""``facefactor eval RUN [STORE]``: the shared evaluation protocol (facefactor.metrics.protocol).

Without STORE (or ``--split``) the run's own, from ``RUN/config.json``, are used, and the command
says so."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from facefactor.cli._types import positive_int as _positive

__all__ = ["register"]


def _run(args: argparse.Namespace) -> int:
    from facefactor._atomic import atomic_path
    from facefactor.data import Store
    from facefactor.metrics.protocol import evaluate, format_eval_table
    from facefactor.models import load_model
    from facefactor.workflow import run_store_split

    model = load_model(args.run)
    store_path, split, notes = run_store_split(args.run, args.store, args.split)
    for note in notes:
        print(f"using the run's {note}")
    store = Store.open(store_path)
    doc = evaluate(model, store, split=split, part=args.part, batch_size=args.batch_size,
                   generation=not args.no_generation, n_pairs=args.n_pairs,
                   n_specificity=args.n_specificity, seed=args.seed)
    doc["run"] = str(args.run)
    print(format_eval_table([doc], [f"{doc['method']} ({Path(args.run).name})"]))
    for key, why in doc["unsupported"].items():
        print(f"  {key}: not measured ({why})")
    if "generation" in doc:
        g = doc["generation"]
        print("  generation: " + ", ".join(f"{k}={g[k]:.4g}" for k in ("div", "div_id", "div_exp", "sp")
                                           if g.get(k) is not None))
    if args.json:
        with atomic_path(args.json) as tmp:
            tmp.write_text(json.dumps(doc, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="evaluate a trained run on a store with the shared protocol",
                       description="Reconstruction (E_avd, E_sed, per region), decomposition (E_id, E_exp, "
                                   "E_dis, AVD_neu), rank-1 identification, generation (DIV, SP) and "
                                   "timings of a trained model on the test samples of a split.")
    p.add_argument("run", type=Path, help="run directory (facefactor train --out RUN)")
    p.add_argument("store", type=Path, nargs="?", default=None,
                   help="dataset store (default: the one the run was trained on)")
    p.add_argument("--split", default=None,
                   help="split name (default: the run's, else \"default\", else the store's first)")
    p.add_argument("--part", default="test", choices=("train", "test", "val", "all"))
    p.add_argument("--json", type=Path, default=None, help="write the result document here")
    p.add_argument("--batch-size", type=_positive, default=64)
    p.add_argument("--no-generation", action="store_true", help="skip DIV/SP")
    p.add_argument("--n-pairs", type=_positive, default=10000)
    p.add_argument("--n-specificity", type=_positive, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_run)
