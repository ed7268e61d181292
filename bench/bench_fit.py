"""Fitting models to raw scans and non-rigid ICP registration (Tewari et al. 2021 supplement §3.4,
Tables 6-7 analogues) on raw scans made from held-out ICT faces.

Each raw scan (facefactor.data.scans.make_raw_scan): uniform surface points (30k before the cuts),
front-facing half only, holes, Gaussian noise, a random similarity (rotation up to 20 degrees,
translation up to 50 mm); 68 landmarks from the true face with 1 mm noise. The error is the mean
per-vertex distance (mm) to the true registered face after the scan's transform is undone.

    python bench/bench_fit.py --store STORE --runs RUNS_DIR [--scans 6] [--nicp-scans 2]

RUNS_DIR holds trained runs named linear, bilinear, linear_k5, linear_k10, linear_k20, linear_k40
(missing ones are skipped). Writes bench/results/fit_table6.json and fit_table7.json.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from facefactor.apps.fit import fit  # noqa: E402
from facefactor.apps.register import register_scan  # noqa: E402
from facefactor.bench_results import write_result  # noqa: E402
from facefactor.data import Store  # noqa: E402
from facefactor.data.scans import make_raw_scan  # noqa: E402
from facefactor.models import load_model  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"  # where write_result puts this script's JSON


def _scans(store: Store, n: int, seed: int) -> list[tuple[int, np.ndarray, object]]:
    test = store.split("default").test
    rng = np.random.default_rng(seed)
    pick = np.sort(rng.choice(test, size=min(n, len(test)), replace=False))
    out = []
    for i in pick:
        truth = np.asarray(store.vertices[i], dtype=np.float64)
        sc = make_raw_scan(truth, store.faces, n_points=30000, front_only=True, holes=2, hole_radius=10.0,
                           noise=0.5, max_rotation=20.0, max_translation=50.0, landmarks=store.landmarks,
                           seed=int(i))
        lm = sc.landmarks + rng.normal(scale=1.0, size=sc.landmarks.shape)
        out.append((int(i), truth, sc, lm))
    return out


def _err(sc, verts: np.ndarray, truth: np.ndarray) -> float:
    return float(np.linalg.norm(sc.from_scan(verts) - truth, axis=1).mean())


def _row(name: str, errs: list[float], times: list[float], extra: dict | None = None) -> dict:
    return {"method": name, "mean_mm": float(np.mean(errs)), "std_mm": float(np.std(errs)),
            "seconds_per_scan": float(np.mean(times)), "scans": len(errs), **(extra or {})}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--store", type=Path, required=True)
    ap.add_argument("--runs", type=Path, required=True)
    ap.add_argument("--scans", type=int, default=6)
    ap.add_argument("--nicp-scans", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    t_all = time.perf_counter()
    store = Store.open(args.store)
    scans = _scans(store, args.scans, args.seed)
    print(f"{len(scans)} raw scans, {np.mean([len(s[2].points) for s in scans]):.0f} points each on average")
    template = store.mean_face(store.split("default").train)
    rows6 = [_row("mean face (no fit, true pose)", [_err(sc, sc.to_scan(template), t) for _, t, sc, _ in scans],
                  [0.0])]
    models = {}
    for name in ("linear", "bilinear"):
        if (args.runs / name).exists():
            models[name] = load_model(args.runs / name).eval()
    for name, model in models.items():
        errs, times, resid = [], [], []
        for _, truth, sc, lm in scans:
            r = fit(model, sc, landmarks=lm, landmark_indices=store.landmarks)
            errs.append(_err(sc, r.vertices, truth))
            times.append(r.seconds)
            resid.append(float(np.median(r.residuals)))
        rows6.append(_row(f"fit {name}", errs, times, {"median_residual_mm": float(np.mean(resid))}))
        print(rows6[-1])
    nicp = scans[:args.nicp_scans]
    for label, model in (("non-rigid ICP from the mean face", None), ("non-rigid ICP, linear-fit init", models.get("linear"))):
        if not nicp or (label.endswith("init") and model is None):
            continue
        errs, times, matched = [], [], []
        for _, truth, sc, lm in nicp:
            r = register_scan(sc, template, store.faces, model=model, landmarks=lm, landmark_indices=store.landmarks)
            e = np.linalg.norm(sc.from_scan(r.vertices) - truth, axis=1)
            errs.append(float(e.mean()))
            times.append(r.seconds)
            matched.append(float(r.matched.mean()))
        rows6.append(_row(label, errs, times, {"matched_fraction": float(np.mean(matched))}))
        print(rows6[-1])
    rows7 = []
    for k in (5, 10, 20, 40, "all"):
        run = args.runs / ("linear" if k == "all" else f"linear_k{k}")
        if not run.exists():
            continue
        model = load_model(run).eval()
        errs, times = [], []
        for _, truth, sc, lm in scans:
            r = fit(model, sc, landmarks=lm, landmark_indices=store.landmarks)
            errs.append(_err(sc, r.vertices, truth))
            times.append(r.seconds)
        rows7.append(_row(f"linear {model.latent_id}+{model.latent_exp}", errs, times, {"components": k}))
        print(rows7[-1])
    wall = time.perf_counter() - t_all
    params = {"store": str(args.store), "scans": len(scans), "nicp_scans": len(nicp), "points": 30000,
              "noise_mm": 0.5, "holes": 2, "hole_radius_mm": 10.0, "front_only": True,
              "max_rotation_deg": 20.0, "max_translation_mm": 50.0, "landmark_noise_mm": 1.0}
    write_result("fit_table6", rows6, params=params, wall_time_s=wall,
                 notes="per-vertex error to the true registered face, mm (mean and std over scans)", out_dir=RESULTS)
    write_result("fit_table7", rows7, params=params, wall_time_s=wall,
                 notes="compactness: linear models with k identity and k expression components", out_dir=RESULTS)
    for title, rows in (("Table 6 analogue", rows6), ("Table 7 analogue", rows7)):
        print(f"\n{title}\n{'method':40s} {'mean mm':>8s} {'std':>6s} {'s/scan':>7s}")
        for r in rows:
            print(f"{r['method']:40s} {r['mean_mm']:8.3f} {r['std_mm']:6.3f} {r['seconds_per_scan']:7.2f}")
    print(f"wall {wall:.0f} s")


if __name__ == "__main__":
    main()
