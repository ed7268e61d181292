"""SDF samples (Gu 2024, sections 4.2.1 and 4.2.3): speed, signs, and the zero level set.

    .venv/bin/python bench/bench_sdf.py [--store STORE] [--faces 200] [--workers 2] [--mc-step 1.5]

On a 6,706-vertex ICT face store (default: ``fw`` with 20 identities, cached):
(a) ``write_sdf_store`` with the default counts (50,000 surface, 10,000 near, 5,000 uniform per
    face) on the first ``--faces`` faces with ``--workers`` processes: wall time, faces/s, and the
    extrapolation to 1,000 faces; plus the CPU seconds per face of one single-threaded process
    (what 2 idle cores would give);
(b) sign agreement of the two sign methods (fast winding number, pseudo-normal) on the uniform
    and near samples of a few faces;
(c) the zero level set: the signed distance of one face on a grid of ``--mc-step`` mm, marching
    cubes (scikit-image), and the distance of its vertices to the closed face (mean, 99th
    percentile), also over the vertices whose closest point is on the face rather than a lid.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import sys
import time
from pathlib import Path

os.environ.setdefault("IGL_NUM_THREADS", "1")  # before libigl's first call: one thread

import numpy as np  # noqa: E402

from common import CACHE, cached_store  # noqa: E402

from facefactor.bench_results import format_table, write_result  # noqa: E402
from facefactor.data import SDFConfig, SDFStore, Store, write_sdf_store  # noqa: E402
from facefactor.geometry import closest_points_on_mesh  # noqa: E402
from facefactor.geometry.sdf import close_holes, sample_sdf, signed_distance  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"  # where write_result puts this script's JSON


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--store", type=Path, default=None)
    ap.add_argument("--faces", type=int, default=200)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--mc-step", type=float, default=1.5)
    ap.add_argument("--skip-checks", action="store_true", help="only (a), the speed")
    ap.add_argument("--out", type=Path, default=CACHE / "bench_sdf.sdf")
    args = ap.parse_args()
    t_start = time.perf_counter()
    path = args.store or cached_store("fw", ids=20)[0]
    store = Store.open(path)
    cfg = SDFConfig()
    n = min(args.faces, len(store))
    rows = []

    # (a) speed
    load0 = os.getloadavg()[0]
    kids0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    c_main = _cpu()
    t0 = time.perf_counter()
    write_sdf_store(store, args.out, cfg, indices=range(n), workers=args.workers, overwrite=True)
    wall = time.perf_counter() - t0
    kids1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu_store = (kids1.ru_utime + kids1.ru_stime - kids0.ru_utime - kids0.ru_stime
                 + _cpu() - c_main) / n  # the workers' and the writer's CPU per face
    load1 = os.getloadavg()[0]
    d = SDFStore.open(args.out)
    per_face = sum(np.dtype(np.float32).itemsize * a.size
                   for a in (d.surface_points, d.surface_normals, d.near_points, d.near_sdf,
                             d.uniform_points, d.uniform_sdf)) / n
    shutil.rmtree(args.out, ignore_errors=True)
    center, radius = np.asarray(d.meta["ball"]["center"]), d.meta["ball"]["radius"]
    c0 = _cpu()
    k = 10
    for i in range(k):
        sample_sdf(np.asarray(store.vertices[i], dtype=np.float64), store.faces, surface=cfg.surface,
                   near=cfg.near, uniform=cfg.uniform, center=center, radius=radius, seed=i)
    cpu_face = (_cpu() - c0) / k
    rate = n / wall
    signed = cfg.near + cfg.uniform
    rows.append({"measure": f"faces/s, {args.workers} workers, {n} faces", "value": round(rate, 3)})
    rows.append({"measure": "signed samples/s (near + uniform)", "value": round(rate * signed)})
    rows.append({"measure": "all samples/s (surface + near + uniform)",
                 "value": round(rate * (signed + cfg.surface))})
    rows.append({"measure": "1,000 faces, minutes (measured rate)", "value": round(1000 / rate / 60, 2)})
    rows.append({"measure": "CPU s per face in the store writer (workers + writer)",
                 "value": round(cpu_store, 3)})
    rows.append({"measure": "1,000 faces on 2 idle cores, minutes (from the writer's CPU s)",
                 "value": round(1000 * cpu_store / 2 / 60, 2)})
    rows.append({"measure": "CPU s per face, sample_sdf alone, one thread", "value": round(cpu_face, 3)})
    rows.append({"measure": "1,000 faces on 2 idle cores, minutes (from CPU s)",
                 "value": round(1000 * cpu_face / 2 / 60, 2)})
    rows.append({"measure": "MB per face on disk", "value": round(per_face / 1e6, 2)})

    if args.skip_checks:
        return _finish(rows, path, store, n, args, cfg, None, t_start, load0, load1)

    # (b) signs
    agree = total = 0
    for i in range(0, min(len(store), 5 * 47), 47):
        v = np.asarray(store.vertices[i], dtype=np.float64)
        s = sample_sdf(v, store.faces, surface=0, near=cfg.near, uniform=cfg.uniform,
                       center=center, radius=radius, seed=i)
        cv, cf = close_holes(v, store.faces)
        p = np.concatenate([s.near_points, s.uniform_points])
        w = np.concatenate([s.near_sdf, s.uniform_sdf])
        pn = signed_distance(p, cv, cf, sign="pseudonormal")
        agree += int(np.sum((w < 0) == (pn < 0)))
        total += p.shape[0]
    rows.append({"measure": "sign agreement winding vs pseudonormal", "value": round(agree / total, 6)})

    # (c) zero level set
    from skimage import measure

    v = np.asarray(store.vertices[0], dtype=np.float64)
    cv, cf = close_holes(v, store.faces)
    h = args.mc_step
    lo, hi = cv.min(axis=0) - 2 * h, cv.max(axis=0) + 2 * h
    axes = [np.arange(lo[j], hi[j] + h, h) for j in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    t1 = time.perf_counter()
    sdf = signed_distance(grid.reshape(-1, 3), cv, cf).reshape(grid.shape[:3])
    grid_s = time.perf_counter() - t1
    mv = measure.marching_cubes(sdf, level=0.0, spacing=(h, h, h))[0] + lo
    proj = closest_points_on_mesh(mv, cv, cf)
    on_face = proj.face_index < store.num_faces
    rows.append({"measure": f"MC vertices ({h} mm grid, {grid.shape[0] * grid.shape[1] * grid.shape[2]} points)",
                 "value": int(mv.shape[0])})
    rows.append({"measure": "MC to closed face, mean mm", "value": round(float(proj.distance.mean()), 4)})
    rows.append({"measure": "MC to closed face, 99th pct mm",
                 "value": round(float(np.percentile(proj.distance, 99)), 4)})
    rows.append({"measure": "MC on the face part, mean mm",
                 "value": round(float(proj.distance[on_face].mean()), 4)})
    return _finish(rows, path, store, n, args, cfg, grid_s, t_start, load0, load1)


def _finish(rows, path, store, n, args, cfg, grid_s, t_start, load0, load1) -> int:
    total_wall = time.perf_counter() - t_start
    notes = (f"project CPU machine, 2 cores shared with other jobs (load average {load0:.1f} before "
             f"(a), {load1:.1f} after)" + ("" if grid_s is None else f"; grid SDF {grid_s:.0f} s"))
    h = args.mc_step
    print(f"store {path}: {len(store)} meshes, {store.num_vertices} vertices")
    print(format_table(rows, ["measure", "value"]))
    name = "sdf_samples_speed" if grid_s is None else "sdf_samples"
    out = write_result(name, rows, params={"store": str(path), "faces": n,
                       "workers": args.workers, "counts": {"surface": cfg.surface, "near": cfg.near,
                                                            "uniform": cfg.uniform},
                       "near_sigma": list(cfg.near_sigma), "mc_step_mm": h},
                       wall_time_s=round(total_wall, 1), notes=notes, columns=["measure", "value"], out_dir=RESULTS)
    print(f"wall {total_wall:.1f} s; {notes}; wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
