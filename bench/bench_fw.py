"""The fw protocol (issue 5, issue 6): every baseline trained and evaluated the same way.

    .venv/bin/python bench/bench_fw.py --profile cpu      # decimated face (~2,000 vertices)
    .venv/bin/python bench/bench_fw.py --profile paper    # the full narrow ICT face (6,706)

The ``fw`` preset (ICT, 150 identities x 47 expressions; 140 training / 10 test identities, as
Jiang et al. §4.3). Rows: PCA (75), linear identity + expression (50 + 25, FLAME-style), bilinear
(50 + 25), the CoMA autoencoder (latent 75) where available, and the floor: the linear and bilinear
models fitted to the test identities themselves (an optimistic bound). The paper reports on
FaceWarehouse: bilinear E_avd 0.993 mm, FLAME 0.882, MeshAE (CoMA) 0.825.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

from common import cached_run, cached_store

from facefactor.bench_results import format_table, write_result
from facefactor.data import Store
from facefactor.metrics.protocol import evaluate
from facefactor.models import available_models, load_model

RESULTS = Path(__file__).resolve().parent / "results"  # where write_result puts this script's JSON

# CoMA on 2 CPU cores: the paper's 300 SGD epochs do not fit; Adam (lr 1e-3, cosine) converges
# much faster in few epochs. A deviation from CoMA's schedule, stated in docs/benchmarks.md.
_COMA_FAST = ["optimizer.name=adam", "optimizer.lr=1e-3", "optimizer.weight_decay=0",
              "optimizer.schedule=cosine", "optimizer.min_lr=1e-5"]
PROFILES = {
    "cpu": {"decimate": 2000, "coma": ["epochs=10"] + _COMA_FAST},
    "paper": {"decimate": None, "coma": ["epochs=1"] + _COMA_FAST},
}
PAPER = {"bilinear": 0.993, "linear": 0.882, "coma": 0.825}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", choices=sorted(PROFILES), default="cpu")
    ap.add_argument("--ids", type=int, default=None, help="identities (default 150)")
    ap.add_argument("--methods", default="pca,linear,bilinear,coma")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--runs", type=Path, default=None,
                    help="keep runs here and reuse those whose settings match (default: a temp dir)")
    ap.add_argument("--retrain", action="store_true", help="train again even when a matching run exists")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(max(1, args.threads))
    prof = PROFILES[args.profile]
    t_start = time.perf_counter()
    options = {"id_modes": 40}
    if prof["decimate"]:
        options["decimate"] = prof["decimate"]
    if args.ids:
        options["ids"] = args.ids
    # the paper profile shares the store of bench_synth.py (same options)
    tag = ("fw-narrow-m40" if args.profile == "paper" else f"fw-{args.profile}") + (
        f"-ids{args.ids}" if args.ids else "")
    store_path, _ = cached_store("fw", tag=tag, workers=args.workers, **options)
    store = Store.open(store_path)
    runs = args.runs or Path(tempfile.mkdtemp(prefix="ff-bench-fw-"))
    plan = {
        "pca": ("pca", ["latent=75"], "train"),
        "linear": ("linear", ["latent_id=50", "latent_exp=25"], "train"),
        "bilinear": ("bilinear", ["latent_id=50", "latent_exp=25"], "train"),
        "coma": ("coma", ["latent=75"] + prof["coma"], "train"),
        "linear (floor: fit on test)": ("linear", ["latent_id=9", "latent_exp=25"], "test"),
        "bilinear (floor: fit on test)": ("bilinear", ["latent_id=10", "latent_exp=25"], "test"),
    }
    wanted = set(args.methods.split(","))
    rows, docs = [], {}
    for name, (method, overrides, part) in plan.items():
        if method not in wanted or method not in available_models():
            continue
        run = runs / name.split()[0] / part
        print(f"[{args.profile}] training {name} ...", file=sys.stderr, flush=True)
        cached_run(method, store_path, run, overrides=overrides, part=part, retrain=args.retrain)
        summary = json.loads((run / "train_summary.json").read_text())
        doc = evaluate(load_model(run), store, n_pairs=2000, n_specificity=200)
        docs[name] = doc
        rec, dec = doc["reconstruction"], doc.get("decomposition", {})
        rows.append({
            "model": name, "E_avd": rec["e_avd"]["mean"], "E_avd_med": rec["e_avd"]["median"],
            "E_sed": rec["e_sed"]["mean"], "E_sed_med": rec["e_sed"]["median"],
            "E_id": dec.get("e_id", {}).get("mean"), "E_id_med": dec.get("e_id", {}).get("median"),
            "E_exp": dec.get("e_exp", {}).get("mean"), "E_exp_med": dec.get("e_exp", {}).get("median"),
            "rank1": doc.get("recognition", {}).get("rank1"),
            "train_s": summary.get("train_time_s") or summary.get("seconds"),
            "enc/s": doc["timing"]["encode_meshes_per_s"], "dec/s": doc["timing"]["decode_meshes_per_s"],
            "paper_E_avd": PAPER.get(name),
        })
    bil = next((r["E_avd"] for r in rows if r["model"] == "bilinear"), None)
    for r in rows:
        r["E_avd/bilinear"] = r["E_avd"] / bil if bil else None
    cols = ["model", "E_avd", "E_avd_med", "E_sed", "E_sed_med", "E_id", "E_id_med", "E_exp", "E_exp_med",
            "rank1", "train_s", "enc/s", "dec/s", "E_avd/bilinear", "paper_E_avd"]
    print(f"\nfw protocol, profile {args.profile}: {len(store)} meshes, {store.num_vertices} vertices, "
          f"test identities {len(set(store.samples.identity[store.split('default').test]))}")
    print(format_table(rows, cols))
    wall = time.perf_counter() - t_start
    print(f"wall time {wall:.0f} s")
    write_result(f"fw_baselines_{args.profile}", rows, params={**vars(args), "runs": str(runs),
                                                               "store": str(store_path), **options},
                 wall_time_s=wall, columns=cols,
                 notes="E_* in mm (E_sed unitless); rank1 share; paper_E_avd: Jiang et al. 2019 Table 1 "
                       "on FaceWarehouse (bilinear, FLAME as 'linear', MeshAE as 'coma')", out_dir=RESULTS)
    if args.runs is None:
        shutil.rmtree(runs, ignore_errors=True)


if __name__ == "__main__":
    main()
