"""Import speed: 1,000 generated OBJ files of ~6.7k vertices through ``facefactor data import``.

Generates a FaceWarehouse-layout folder (``Tester_<k>/Blendshape/shape_<j>.obj``, 20 testers x 50
shapes of an 82 x 82 vertex grid = 6,724 vertices, 13,122 triangles, with per-file noise) written
by ``facefactor.io.write_mesh`` outside the repository (default ``/tmp/facefactor-bench-import``;
reused when it is already there), plus a manifest CSV listing the same files, then times the CLI
import (a fresh process each run, so start-up is included) for each layout and worker count.

    .venv/bin/python bench/bench_import.py [--count 1000] [--workers 1 2] [--layouts facewarehouse manifest]

Prints a table and writes bench/results/import.json.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from facefactor.bench_results import format_table, write_result
from facefactor.io import write_mesh

RESULTS = Path(__file__).resolve().parent / "results"  # where write_result puts this script's JSON

GRID = 82  # 82 * 82 = 6724 vertices


def grid(n: int = GRID) -> tuple[np.ndarray, np.ndarray]:
    """A curved n x n grid ~160 mm wide: (n*n, 3) float64 vertices, (2 (n-1)^2, 3) int64 faces."""
    u, v = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n), indexing="ij")
    verts = np.stack([80 * u.ravel(), 100 * v.ravel(), 40 * np.exp(-(u ** 2 + v ** 2)).ravel()], 1)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    faces = np.concatenate([np.stack([a, a + 1, a + n], 1), np.stack([a + 1, a + n + 1, a + n], 1)])
    return verts, faces.astype(np.int64)


def generate(root: Path, count: int, per_tester: int = 50) -> None:
    stamp = root / "bench-params.json"
    params = {"count": count, "grid": GRID, "per_tester": per_tester}
    if stamp.exists() and json.loads(stamp.read_text()) == params:
        return
    if root.exists():
        shutil.rmtree(root)
    verts, faces = grid()
    rng = np.random.default_rng(0)
    rows = ["path,identity,expression"]
    t0 = time.perf_counter()
    for k in range(count):
        tester, shape = k // per_tester + 1, k % per_tester
        rel = f"Tester_{tester}/Blendshape/shape_{shape}.obj"
        noisy = verts + rng.normal(scale=0.5, size=verts.shape)
        write_mesh(root / rel, noisy, faces)
        rows.append(f"{rel},Tester_{tester},shape_{shape}")
    (root / "manifest.csv").write_text("\n".join(rows) + "\n")
    stamp.write_text(json.dumps(params))
    print(f"generated {count} OBJ files ({verts.shape[0]} vertices each) in {root} in "
          f"{time.perf_counter() - t0:.1f} s", file=sys.stderr)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=1000)
    parser.add_argument("--dir", type=Path, default=Path(tempfile.gettempdir()) / "facefactor-bench-import")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--layouts", nargs="+", default=["facewarehouse"], choices=["facewarehouse", "manifest"])
    parser.add_argument("--no-write", action="store_true", help="do not write bench/results/import.json")
    args = parser.parse_args()
    start = time.perf_counter()
    generate(args.dir, args.count)
    src_bytes = sum(p.stat().st_size for p in args.dir.rglob("*.obj"))
    rows = []
    with tempfile.TemporaryDirectory(prefix="facefactor-bench-store-") as tmp:
        for layout in args.layouts:
            src = args.dir / "manifest.csv" if layout == "manifest" else args.dir
            for workers in args.workers:
                out = Path(tmp) / f"{layout}-{workers}"
                cmd = [sys.executable, "-m", "facefactor", "data", "import", layout, str(src), str(out),
                       "--workers", str(workers)]
                t0 = time.perf_counter()
                subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
                wall = time.perf_counter() - t0
                store_mb = (out / "vertices.npy").stat().st_size / 2 ** 20
                rows.append({"layout": layout, "workers": workers, "meshes": args.count, "wall_s": wall,
                             "meshes_per_s": args.count / wall, "source_MB": src_bytes / 2 ** 20,
                             "store_MB": store_mb})
                print(f"{layout} workers={workers}: {wall:.1f} s", file=sys.stderr)
                shutil.rmtree(out)
    print(format_table(rows))
    if not args.no_write:
        path = write_result("import", rows, params={"count": args.count, "vertices": GRID * GRID,
                                                    "faces": 2 * (GRID - 1) ** 2, "workers": args.workers,
                                                    "layouts": args.layouts},
                            wall_time_s=time.perf_counter() - start,
                            notes="CLI import in a fresh process per run (start-up included); OBJ written by "
                                  "facefactor.io.write_mesh (%.17g coordinates).", out_dir=RESULTS)
        print(f"wrote {path}", file=sys.stderr)


if __name__ == "__main__":
    main()
