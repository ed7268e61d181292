"""``facefactor eval RUN [STORE]``: the shared evaluation protocol (facefactor.metrics.protocol).

Without STORE (or ``--split``) the run's own, from ``RUN/config.json``, are used, and the command
says so."""

from __future__ import annotations

import argparse
from pathlib import Path

from facefactor.cli._command import add_command, add_seed
from facefactor.cli._runs import add_split_option, run_store_and_split
from facefactor.cli._types import nonneg_int as _nonneg
from facefactor.cli._types import positive_int as _positive

__all__ = ["register"]


def _run(args: argparse.Namespace) -> int:
    """Reconstruction (E_avd, E_sed, per region), decomposition (E_id, E_exp, E_dis, AVD_neu),
    rank-1 identification, generation (DIV, SP) and timings of a trained model on the test samples
    of a split."""
    from facefactor._jsonfile import write_json
    from facefactor.data import Store
    from facefactor.metrics.protocol import evaluate, format_eval_table
    from facefactor.models import load_model
    model = load_model(args.run)
    store_path, split = run_store_and_split(args.run, args.store, args.split)
    store = Store.open(store_path)
    doc = evaluate(model, store, split=split, part=args.part, batch_size=args.batch_size,
                   generation=not args.no_generation, n_pairs=args.n_pairs,
                   n_specificity=args.n_specificity, seed=args.seed, refine=args.refine)
    doc["run"] = str(args.run)
    print(format_eval_table([doc], [f"{doc['method']} ({Path(args.run).name})"]))
    if "reconstruction_refined" in doc:
        r, plain = doc["reconstruction_refined"], doc["reconstruction"]
        print(f"  refined ({r['steps']} steps, {1000 * r['seconds_per_mesh']:.1f} ms per face): E_avd mean "
              f"{r['e_avd']['mean']:.4f} (plain {plain['e_avd']['mean']:.4f}), median {r['e_avd']['median']:.4f}, "
              f"E_sed mean {r['e_sed']['mean']:.4f}")
    for key, why in doc["unsupported"].items():
        print(f"  {key}: not measured ({why})")
    if "generation" in doc:
        g = doc["generation"]
        print("  generation: " + ", ".join(f"{k}={g[k]:.4g}" for k in ("div", "div_id", "div_exp", "sp")
                                           if g.get(k) is not None))
    if args.json:
        write_json(args.json, doc)
        print(f"wrote {args.json}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "eval", _run, "evaluate a trained run on a store with the shared protocol")
    p.add_argument("run", type=Path, help="run directory (facefactor train --out RUN)")
    p.add_argument("store", type=Path, nargs="?", default=None,
                   help="dataset store (default: the one the run was trained on)")
    add_split_option(p, "the run's")
    p.add_argument("--part", default="test", choices=("train", "test", "val", "all"),
                   help="which samples of the split to evaluate (default test)")
    p.add_argument("--json", type=Path, default=None, help="write the result document here")
    p.add_argument("--batch-size", type=_positive, default=64, help="meshes encoded at once (default 64)")
    p.add_argument("--no-generation", action="store_true", help="skip DIV/SP")
    p.add_argument("--n-pairs", type=_positive, default=10000,
                   help="sample pairs per diversity (DIV) statistic (default 10000, as the paper)")
    p.add_argument("--n-specificity", type=_positive, default=1000,
                   help="samples for specificity (SP) (default 1000, as the paper)")
    add_seed(p, "seed of the samples and pair draws (default 0)")
    p.add_argument("--refine", type=_nonneg, default=0, metavar="K",
                   help="also report the reconstruction from codes refined for K steps with the decoder "
                        "frozen, starting from the encoder's (default 0: plain only)")
