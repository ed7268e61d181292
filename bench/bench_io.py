"""Mesh reading speed: facefactor.io against trimesh (process=False), OBJ, PLY and OFF.

Generates a grid mesh of about ``--vertices`` vertices (positions with random decimals) in a
temporary directory, writes it as OBJ (``%.17g`` as facefactor writes it; ``%.6f`` as typical
exporters do; ``%.6f`` with ``v/vt/vn`` face tokens as textured scans have), as PLY (binary
little-endian, ASCII) and as OFF, then times ``facefactor.io.read_mesh`` and ``trimesh.load(path,
process=False)`` on each file and prints meshes per second and their ratio. Each timing is the
median of repeated reads lasting at least ``--seconds``.

Run: ``.venv/bin/python bench/bench_io.py [--vertices 10000] [--seconds 1.0] [--no-save]``
Results go to ``bench/results/io_read.json`` (facefactor.bench_results schema).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from facefactor.io import read_mesh, write_obj, write_ply

RESULTS = Path(__file__).resolve().parent / "results"  # where write_result puts this script's JSON


def grid_mesh(n_vertices: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A jittered square grid of about ``n_vertices`` vertices, two triangles per cell.

    Returns:
        vertices (V, 3) float64 in millimetres and faces (F, 3) int64.
    """
    side = max(2, int(round(np.sqrt(n_vertices))))
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.linspace(-80, 80, side), np.linspace(-100, 100, side))
    z = 30 * np.exp(-(x**2 + y**2) / 4000)
    vertices = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    vertices += rng.normal(scale=0.05, size=vertices.shape)
    i, j = np.meshgrid(np.arange(side - 1), np.arange(side - 1))
    a = (j * side + i).ravel()
    faces = np.concatenate([np.stack([a, a + 1, a + side + 1], 1),
                            np.stack([a, a + side + 1, a + side], 1)])
    return vertices, faces.astype(np.int64)


def write_obj_typical(path: Path, vertices, faces, textured: bool) -> None:
    """OBJ as common exporters write it: 6 decimals, optionally with vt/vn and v/vt/vn faces."""
    lines = ["# typical exporter", "mtllib face.mtl", "o face"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in vertices]
    if textured:
        lines += [f"vt {u:.6f} {v:.6f}" for u, v in vertices[:, :2] / 200 + 0.5]
        lines += ["vn 0.000000 0.000000 1.000000"]
        lines += ["usemtl skin", "s 1"]
        lines += [f"f {a}/{a}/1 {b}/{b}/1 {c}/{c}/1" for a, b, c in faces + 1]
    else:
        lines += [f"f {a} {b} {c}" for a, b, c in faces + 1]
    path.write_text("\n".join(lines) + "\n")


def time_reads(fn, path: Path, seconds: float, min_repeats: int = 3) -> float:
    """Median seconds of one ``fn(path)``, repeating for at least ``seconds``."""
    fn(path)  # warm the page cache and imports
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < min_repeats or time.perf_counter() - start < seconds:
        t0 = time.perf_counter()
        fn(path)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--vertices", type=int, default=10_000, help="about this many vertices")
    parser.add_argument("--seconds", type=float, default=1.0, help="time per measurement")
    parser.add_argument("--no-save", action="store_true", help="print only, write no JSON")
    args = parser.parse_args(argv)
    if args.vertices < 4:
        parser.error("--vertices must be at least 4")

    import trimesh

    t_start = time.perf_counter()
    vertices, faces = grid_mesh(args.vertices)
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_io_") as tmp:
        tmp = Path(tmp)
        files = {
            "obj %.17g": write_obj(tmp / "a.obj", vertices, faces),
            "obj %.6f": tmp / "b.obj",
            "obj %.6f v/vt/vn": tmp / "c.obj",
            "ply binary_le": write_ply(tmp / "d.ply", vertices, faces),
            "ply ascii": write_ply(tmp / "e.ply", vertices, faces, binary=False),
            "off %.6f": tmp / "f.off",
        }
        files["off %.6f"].write_text(
            f"OFF\n{len(vertices)} {len(faces)} 0\n"
            + "".join(f"{x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in vertices)
            + "".join(f"3 {a} {b} {c}\n" for a, b, c in faces))
        write_obj_typical(files["obj %.6f"], vertices, faces, textured=False)
        write_obj_typical(files["obj %.6f v/vt/vn"], vertices, faces, textured=True)
        for name, path in files.items():
            ours = read_mesh(path)
            theirs = trimesh.load(path, process=False)
            same = (ours.vertices.shape == theirs.vertices.shape
                    and np.allclose(ours.vertices, theirs.vertices, rtol=0, atol=1e-6)
                    and np.array_equal(ours.faces, theirs.faces))
            t_ours = time_reads(read_mesh, path, args.seconds)
            t_trimesh = time_reads(lambda p: trimesh.load(p, process=False), path, args.seconds)
            rows.append({
                "format": name,
                "vertices": ours.n_vertices,
                "faces": ours.n_faces,
                "file_kib": round(path.stat().st_size / 1024, 1),
                "ours_meshes_per_s": 1.0 / t_ours,
                "trimesh_meshes_per_s": 1.0 / t_trimesh,
                "speedup": t_trimesh / t_ours,
                "same_as_trimesh": same,
            })
    wall = time.perf_counter() - t_start

    columns = ["format", "vertices", "faces", "file_kib", "ours_meshes_per_s",
               "trimesh_meshes_per_s", "speedup", "same_as_trimesh"]
    try:
        from facefactor.bench_results import format_table, write_result
    except ImportError:  # the results module is not there: print the table only
        format_table = write_result = None
    if format_table is not None:
        print(format_table(rows, columns))
    else:
        print("\t".join(columns))
        for r in rows:
            print("\t".join(f"{r[c]:.4g}" if isinstance(r[c], float) else str(r[c])
                            for c in columns))
    notes = ("median read time of facefactor.io.read_mesh vs trimesh.load(path, process=False); "
             "speedup = trimesh time / ours; same_as_trimesh: identical vertices (1e-6) and "
             "faces in file order (trimesh splits vertices by texture coordinate on v/vt/vn OBJ)")
    if write_result is not None and not args.no_save:
        path = write_result("io_read", rows, columns=columns, wall_time_s=wall, notes=notes,
                            params={"vertices": args.vertices, "seconds": args.seconds},
                            command=" ".join(["python bench/bench_io.py",
                                              *(sys.argv[1:] if argv is None else argv)]), out_dir=RESULTS)
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
