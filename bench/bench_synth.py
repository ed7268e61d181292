"""Synthetic data (issue 4): generation time and how nonlinear the data is.

    .venv/bin/python bench/bench_synth.py [--skip-scape] [--workers 2]

Prints, for the ``fw`` preset (ICT, narrow face, 150 identities x 47 expressions):
(a) the mean over identities, non-neutral expressions and vertices of the distance between that
    identity's expression offset (expressive minus its own neutral) and the mean offset of that
    expression over all identities: the part no additive identity + expression model represents;
(b) the test E_avd of the linear identity + expression model with 50 + 25 components fitted by
    least squares on the 140 training identities (facefactor.models.linear);
for ``--id-modes 40`` (default) and 100, and the wall time of generating ``fw`` and ``scape``.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from common import cached_store

from facefactor.bench_results import format_table, write_result
from facefactor.data import Store
from facefactor.metrics import average_vertex_distance
from facefactor.models.linear import LinearConfig, LinearModel

RESULTS = Path(__file__).resolve().parent / "results"  # where write_result puts this script's JSON


def nonlinearity(store: Store) -> float:
    """(a): mean |offset_ie - mean_i offset_ie| over identities i, expressions e != neutral."""
    ids = store.identities()
    exprs = [e for e in store.expressions() if e != "neutral"]
    total, count = 0.0, 0
    V = store.num_vertices
    offsets = {e: np.zeros((len(ids), V, 3)) for e in exprs}
    for k, i in enumerate(ids):
        neutral = np.asarray(store.vertices[store.neutral_index(i)], np.float64)
        for e in exprs:
            j = store.indices(identity=i, expression=e)[0]
            offsets[e][k] = np.asarray(store.vertices[j], np.float64) - neutral
    for e in exprs:
        o = offsets[e]
        d = np.linalg.norm(o - o.mean(axis=0), axis=2)  # (I, V)
        total += d.sum()
        count += d.size
    return total / count


def linear_error(store: Store) -> tuple[float, float, int]:
    """(b): test E_avd (mean, median) of the 50 + 25 linear model; and its identity size."""
    split = store.split("default")
    s = store.samples
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = LinearModel.fit(store.vertices, store.faces, s.identity, s.is_neutral,
                                LinearConfig(latent_id=50, latent_exp=25), indices=split.train)
    gt = np.asarray(store.vertices[split.test], np.float64)
    with torch.no_grad():
        pred = model.reconstruct(torch.as_tensor(gt, dtype=torch.float32)).double().numpy()
    e = average_vertex_distance(pred, gt)
    return float(e.mean()), float(np.median(e)), model.latent_id


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--skip-scape", action="store_true")
    ap.add_argument("--rebuild", action="store_true", help="regenerate cached stores (timing)")
    args = ap.parse_args()
    t_start = time.perf_counter()
    rows = []
    for modes in (40, 100):
        path, secs = cached_store("fw", tag=f"fw-narrow-m{modes}", id_modes=modes, workers=args.workers,
                                  rebuild=args.rebuild or modes == 40)
        store = Store.open(path)
        t = time.perf_counter()
        a = nonlinearity(store)
        b_mean, b_median, lid = linear_error(store)
        rows.append({"store": f"fw, --id-modes {modes}", "meshes": len(store), "vertices": store.num_vertices,
                     "generate_s": secs, "nonlinear_part_mm": a, "linear_50_25_test_e_avd_mm": b_mean,
                     "linear_test_e_avd_median_mm": b_median, "linear_identity_dims": lid,
                     "analysis_s": time.perf_counter() - t})
        print(f"fw id-modes {modes}: done", file=sys.stderr)
    if not args.skip_scape:
        path, secs = cached_store("scape", tag="scape-narrow", workers=args.workers, rebuild=True)
        store = Store.open(path)
        rows.append({"store": "scape", "meshes": len(store), "vertices": store.num_vertices, "generate_s": secs})
    cols = ["store", "meshes", "vertices", "generate_s", "nonlinear_part_mm", "linear_50_25_test_e_avd_mm",
            "linear_test_e_avd_median_mm", "linear_identity_dims"]
    print(format_table(rows, cols))
    wall = time.perf_counter() - t_start
    print(f"wall time {wall:.0f} s")
    write_result("synth", rows, params=vars(args), wall_time_s=wall, columns=cols,
                 notes="targets: fw generation <= 180 s, scape <= 1200 s on 2 CPU cores; "
                       "nonlinear part >= 0.3 mm", out_dir=RESULTS)


if __name__ == "__main__":
    main()
