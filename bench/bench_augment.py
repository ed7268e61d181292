"""Does carrying the training expressions onto new identities help when identities are few?

    python bench/bench_augment.py --profile cpu      # CoMA residual=linear mlp, 35 ids, ~20 min idle
    python bench/bench_augment.py --profile quick    # tiny CoMA, 5 ids of the quick store, ~1 min

The leaderboard's store of a regime (``bench/bench_leaderboard.py``, same cache), its first N
training identities (split ``ntrain-N``, the test identities fixed), and the leaderboard's CoMA
``residual=linear mlp`` recipe trained with the table's number of optimiser steps (epochs x 140 / N)
three ways: without augmentation, with ``new_ids=P new_ids_kind=linear`` (each training face
replaced with probability P by its expression carried by deformation transfer onto one of 64
samples of the linear identity model of the N training neutrals, ``facefactor.data.augment``) and
with ``new_ids_kind=interpolate`` (onto interpolations of two training neutrals). The table gives
held-out E_avd (the protocol's, mm), E_avd on a fixed sample of the N identities' training faces,
the training time and the best epoch; ``bench/results/augment_<profile>.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np

from common import CACHE, ROOT, add_common_flags, apply_threads, cached_run
from bench_leaderboard import PROFILES as LB, _error, _methods, _same_steps, _size_splits, _stat, _store

PROFILES: dict[str, dict[str, Any]] = {
    "quick": {"regimes": ["corrective"], "sizes": [5], "prob": 0.5},
    "cpu": {"regimes": ["corrective"], "sizes": [35], "prob": 0.5},
}
COLUMNS = ["regime", "n_train_ids", "augment", "E_avd", "E_avd_train", "train_s", "epochs"]


def _recipe(profile: str) -> tuple[str | None, list[str]]:
    prof = LB[profile]
    for method, variant, config, overrides in _methods(prof["epochs"], "50", prof["tiny"], prof.get("configs")):
        if (method, variant) == ("coma", "residual=linear mlp"):
            return config, overrides
    raise SystemExit("bench_augment: the leaderboard has no 'coma residual=linear mlp' row")


def main() -> None:
    from facefactor.bench_results import format_table, write_result
    from facefactor.data import Store
    from facefactor.metrics.protocol import evaluate
    from facefactor.models import load_model

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_common_flags(ap, sorted(PROFILES), experiments=("table",))
    args = ap.parse_args()
    t0 = time.perf_counter()
    apply_threads(args.threads)
    prof = PROFILES[args.profile]
    runs = args.runs or CACHE / f"augment-{args.profile}"
    config, base = _recipe(args.profile)
    rows = []
    for regime in prof["regimes"]:
        store_path = _store(regime, args.profile, args.workers)
        names = _size_splits(store_path, prof["sizes"])
        store = Store.open(store_path)
        for n, split in zip(prof["sizes"], names):
            overrides = _same_steps(base, 140 if args.profile == "cpu" else 22, n)
            pick = np.sort(np.random.default_rng(0).choice(store.split(split).train, size=min(
                LB[args.profile]["train_sample"], len(store.split(split).train)), replace=False))
            # the closed form the residual starts from, on the same N identities
            run = runs / regime / f"n{n}-pca-75"
            cached_run("pca", store_path, run, overrides=["latent=75"], split=split, retrain=args.retrain,
                       log=lambda m: print(m, flush=True))
            model = load_model(run)
            doc = evaluate(model, store, split=split, generation=False)
            rows.append({"regime": regime, "n_train_ids": n, "augment": "PCA-75 (the prior)",
                         "E_avd": _stat(doc["reconstruction"], "e_avd"), "E_avd_train": _error(model, store, pick),
                         "train_s": float(json.loads((run / "train_summary.json").read_text())["train_time_s"]),
                         "epochs": None})
            for augment, extra in (("none", []),
                                   ("new_ids linear", [f"new_ids={prof['prob']}", "new_ids_kind=linear"]),
                                   ("new_ids interpolate", [f"new_ids={prof['prob']}", "new_ids_kind=interpolate"])):
                run = runs / regime / f"n{n}-{augment.replace(' ', '_')}"
                cached_run("coma", store_path, run, config_yaml=ROOT / config if config else None,
                           overrides=overrides + extra, split=split, retrain=args.retrain,
                           log=lambda m: print(m, flush=True))
                model = load_model(run)
                doc = evaluate(model, store, split=split, generation=False)
                summary = json.loads((run / "train_summary.json").read_text())
                rows.append({"regime": regime, "n_train_ids": n, "augment": augment,
                             "E_avd": _stat(doc["reconstruction"], "e_avd"), "E_avd_train": _error(model, store, pick),
                             "train_s": float(summary["train_time_s"]),
                             "epochs": int(next(o for o in overrides if o.startswith("epochs=")).split("=")[1])})
                print(f"[{time.strftime('%H:%M:%S')}] {regime} n={n} {augment}: E_avd {rows[-1]['E_avd']:.3f} "
                      f"(train {rows[-1]['E_avd_train']:.3f})", flush=True)
    print(format_table(rows, COLUMNS))
    write_result(f"augment_{args.profile}", rows, params={"profile": args.profile, **prof, "recipe": base},
                 wall_time_s=time.perf_counter() - t0, columns=COLUMNS,
                 notes="E_avd in mm on the test identities of the fw preset's default split (the protocol); "
                       "E_avd_train on a fixed sample of the N training identities' faces",
                 out_dir=ROOT / "bench" / "results")


if __name__ == "__main__":
    main()
