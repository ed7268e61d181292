"""Test-time code refinement: error against wall time for each optimiser, on trained runs.

    python bench/bench_refine.py --store STORE --runs RUN [RUN ...] --faces 32

For each run, a fixed seeded sample of ``--faces`` test faces of the store's default split is
encoded, then refined (``facefactor.models.refine_codes``, decoder frozen) with every optimiser
for each of its step counts (``--steps method:K,K,...``); one row per (run, method, K) with E_avd
and the mean squared error before and after, and the wall and CPU seconds per face (the CPU time
of the process, the fairer comparison on a loaded machine with one thread). Writes
``bench/results/refine<tag>.json``. Each refinement starts again from the encoder's codes, so the
rows of one method are not cumulative timings.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_STEPS = "gauss-newton:1,3,10;adam:20,100,300;lbfgs:20,100"


def main() -> None:
    import torch

    from facefactor.bench_results import format_table, write_result
    from facefactor.data import Store
    from facefactor.models import load_model, refine_codes

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=Path, required=True, help="the store the runs were trained on")
    ap.add_argument("--runs", type=Path, nargs="+", required=True, help="trained run directories")
    ap.add_argument("--faces", type=int, default=32, help="test faces refined (a seeded sample)")
    ap.add_argument("--steps", default=DEFAULT_STEPS, help=f"method:K,K;... (default {DEFAULT_STEPS})")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--tag", default="", help="suffix of the result file name")
    args = ap.parse_args()
    torch.set_num_threads(max(1, args.threads))
    t_all = time.perf_counter()
    plan = [(m, [int(k) for k in ks.split(",")]) for m, ks in (item.split(":") for item in args.steps.split(";"))]
    store = Store.open(args.store)
    test = np.asarray(store.split("default").test)
    pick = np.sort(np.random.default_rng(0).choice(test, min(args.faces, len(test)), replace=False))
    verts = torch.as_tensor(np.asarray(store.vertices[pick]), dtype=torch.float32)
    rows = []
    for run in args.runs:
        model = load_model(run)
        with torch.no_grad():
            start = model.encode(verts)
        for method, ks in plan:
            for k in ks:
                cpu0 = time.process_time()
                res = refine_codes(model, verts, start, steps=k, method=method)
                cpu = time.process_time() - cpu0
                rows.append({"run": run.name, "method": method, "steps": k,
                             "E_avd_start": float(res.start_e_avd.mean()), "E_avd": float(res.e_avd.mean()),
                             "mse_start": float(res.start_mse.mean()), "mse": float(res.mse.mean()),
                             "s_per_face": res.seconds / len(pick), "cpu_s_per_face": cpu / len(pick)})
                print(format_table(rows[-1:]), flush=True)
    print(format_table(rows))
    write_result(f"refine{args.tag}", rows, params={"store": str(args.store), "faces": len(pick),
                                                     "threads": args.threads},
                 wall_time_s=time.perf_counter() - t_all,
                 notes="E_avd (mm) and mse (mm^2) means over the faces, before and after refinement; "
                       "s_per_face: wall time of the refinement per face; cpu_s_per_face: this process's CPU time per "
                       "face (1 thread: the fairer comparison on a machine shared with other jobs)",
                 out_dir=ROOT / "bench" / "results")


if __name__ == "__main__":
    main()
