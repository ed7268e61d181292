"""Part swapping (Gu 2024, section 4.1.4): the seam with and without Laplacian blending.

    .venv/bin/python bench/bench_swap.py [--store STORE] [--pairs 50] [--figures docs/figures]

On a 6,706-vertex ICT face store (default: ``fw`` with 20 identities, cached), for random pairs
(a, b) of neutral faces of different identities, makes the composite {nose_a, eyes_a, mouth_a,
rest_b} with ``blend=affine`` (the least-squares affine fit of each part's ring, no blending)
and ``blend=laplacian``, and measures the seam of each part's border (facefactor.data.seam_metrics,
against the store's mean neutral face): the mean |dihedral angle change| over the edges of the
triangles straddling the border and the mean |edge length ratio - 1| over the edges crossing it.
The same numbers on the unswapped faces b are the natural level. Also the time per composite and,
with --figures, renders of composites (front and side).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from common import cached_store  # noqa: E402

from facefactor.bench_results import format_table, write_result  # noqa: E402
from facefactor.data import PartSwapper, Store, seam_metrics  # noqa: E402
from facefactor.data.swap import random_pairs  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"  # where write_result puts this script's JSON


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--store", type=Path, default=None)
    ap.add_argument("--pairs", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--figures", type=Path, default=None, help="write swap PNGs here")
    args = ap.parse_args()
    t_start = time.perf_counter()
    load0 = os.getloadavg()[0]
    path = args.store or cached_store("fw", ids=20)[0]
    store = Store.open(path)
    neutral = np.flatnonzero(np.asarray(store.samples.is_neutral))
    template = store.mean_face(neutral)
    pairs = random_pairs(store, args.pairs, seed=args.seed)
    swappers = {b: PartSwapper(store.faces, store.regions, store.region_names, blend=b)
                for b in ("affine", "laplacian")}
    parts = list(swappers["affine"].masks)
    sums = {k: {p: np.zeros(2) for p in parts} for k in ("unswapped", "affine", "laplacian")}
    times = {"affine": [], "laplacian": []}
    keep = []
    for n, (ia, ib) in enumerate(pairs):
        a = np.asarray(store.vertices[ia], dtype=np.float64)
        b = np.asarray(store.vertices[ib], dtype=np.float64)
        out = {}
        for blend, sw in swappers.items():
            t0 = time.perf_counter()
            out[blend] = sw.swap(a, b)
            if n:  # the first pair includes the factorisations
                times[blend].append(time.perf_counter() - t0)
        for p in parts:
            mask = swappers["affine"].masks[p]
            for key, x in (("unswapped", b), ("affine", out["affine"]), ("laplacian", out["laplacian"])):
                m = seam_metrics(x, store.faces, mask, template)
                sums[key][p] += (m.dihedral_deg, m.edge_distortion)
        if n < 3:
            keep.append((a, b, out["affine"], out["laplacian"]))
    rows = []
    for p in parts:
        row = {"part": p}
        for key in ("unswapped", "affine", "laplacian"):
            d, e = sums[key][p] / len(pairs)
            row[f"{key}_dihedral_deg"] = round(float(d), 3)
            row[f"{key}_edge_dist"] = round(float(e), 4)
        rows.append(row)
    cols = list(rows[0])
    print(f"store {path}: {len(store)} meshes, {store.num_vertices} vertices; {len(pairs)} pairs")
    print(format_table(rows, cols))
    ms = {b: 1e3 * float(np.mean(t)) for b, t in times.items() if t}
    print("time per composite (3 parts): " + ", ".join(f"{b} {v:.1f} ms" for b, v in ms.items()))
    if args.figures is not None:
        from facefactor.viz.render import part_colors, render_grid, save_png

        sw = swappers["laplacian"]
        a, b = keep[0][0], keep[0][1]
        seq = sw.sequential_targets(a, b, template)
        meshes = [a, b, keep[0][2], keep[0][3]]
        titles = ["a (parts)", "b (rest)", "affine only", "laplacian"]
        args.figures.mkdir(parents=True, exist_ok=True)
        img = render_grid(meshes, store.faces, views=("front", "side"), titles=titles,
                          cell=(160, 160), ncols=2)
        save_png(args.figures / "swap_composite.png", img)
        colors = [part_colors(store.regions)] * 4
        img = render_grid(list(seq), store.faces, views=("front", "side"), colors=colors,
                          titles=["parts of a, rest of b", "+ template nose", "+ template eyes",
                                  "+ template mouth"], cell=(140, 140), ncols=2)
        save_png(args.figures / "swap_sequential.png", img)
        print(f"wrote {args.figures}/swap_composite.png, swap_sequential.png")
    wall = time.perf_counter() - t_start
    load1 = os.getloadavg()[0]
    notes = (f"project CPU machine, 2 cores shared with other jobs (load average {load0:.1f} at "
             f"start, {load1:.1f} at end); seams against the mean neutral face")
    path_json = write_result("swap_seam", rows, params={"store": str(path), "pairs": len(pairs),
                             "seed": args.seed, "ms_per_composite": ms}, wall_time_s=round(wall, 1),
                             notes=notes, columns=cols, out_dir=RESULTS)
    print(f"wall {wall:.1f} s; {notes}; wrote {path_json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
