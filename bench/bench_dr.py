"""DR round trip accuracy, DR forward / inverse speed and deformation transfer speed on the ICT face.

Uses the narrow ICT face (vertices 0..6705, the first 13120 triangles) from
``$FACEFACTOR_ICT`` or ``<repo>/../shared/data/ict-face/ict_face.npz``; the 53 expressions are
``neutral + expression_modes[j]`` at weight 1. Prints:

- round trip mesh -> DR -> mesh: mean vertex error over the 53 expressions (the result is
  translated to each expression's centroid: DR does not encode translation), the worst
  expression's mean and the 99th percentile of all vertex errors, for the default inverse
  (``"consistent"``, ``gao_weight=1``), the exact one (``gao_weight=0``) and Gao et al.'s
  edge-averaging solve with several edge weights;
- DR forward (meshes/s, the 53 expressions in one batch) next to a plain numpy implementation
  of the same maths (``np.add.at`` gradients, batched ``np.linalg.svd`` polar, arccos log),
  measured in the same run;
- DR inverse (ms per mesh in a batch of 53, after factorisation; factorisation time apart)
  next to a plain solve without reusing the factorisation (``scipy.sparse.linalg.spsolve``);
- deformation transfer of one expression (jawOpen) to one identity, after factorising the
  identity's system.

Timings are the best of ``--repeats`` runs inside this process.

Run: ``.venv/bin/python bench/bench_dr.py [--repeats 3] [--no-save]``
Results go to ``bench/results/dr.json`` (facefactor.bench_results schema) when that module exists.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
from scipy.sparse.linalg import spsolve

from facefactor.geometry import DeformationTransfer, DRSolver, _kernels
from facefactor.geometry.deformation import edge_weights

RESULTS = Path(__file__).resolve().parent / "results"  # where write_result puts this script's JSON


def ict_path() -> Path:
    env = os.environ.get("FACEFACTOR_ICT")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[1].parent / "shared" / "data" / "ict-face" / "ict_face.npz"


def load_ict():
    path = ict_path()
    if not path.is_file():
        raise FileNotFoundError(f"ICT face data not found at {path} (set FACEFACTOR_ICT)")
    with np.load(path) as d:
        nv, nf = int(d["narrow_vertex_count"]), int(d["narrow_face_count"])
        neutral = d["neutral"][:nv].astype(np.float64)
        faces = d["faces"][:nf].astype(np.int64)
        expr = neutral[None] + d["expression_modes"][:, :nv].astype(np.float64)
        names = [str(x) for x in d["expression_names"]]
        ident = neutral + np.tensordot(np.random.default_rng(0).normal(size=20),
                                       d["identity_modes"][:20, :nv].astype(np.float64), axes=1)
    return neutral, faces, expr, names, ident


def best_time(fn, repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


# ---- the plain numpy reference implementation of the DR forward --------------------------------

def plain_dr_features(ref, faces, verts, weights="cotangent_clamped", normal_weight=1.0):
    """The same DR maths written plainly: np.add.at, np.linalg.inv / svd, arccos."""
    e, w = edge_weights(ref, faces, weights)
    n = len(ref)

    def nu(p):  # (B, V, 3)
        fn = np.cross(p[:, faces[:, 1]] - p[:, faces[:, 0]], p[:, faces[:, 2]] - p[:, faces[:, 0]])
        out = np.zeros(p.shape)
        for k in range(3):
            np.add.at(out, (slice(None), faces[:, k]), fn)
        return out / np.sqrt(np.linalg.norm(out, axis=-1, keepdims=True))

    ev = ref[e[0]] - ref[e[1]]
    q = np.zeros((n, 3, 3))
    outer = w[:, None, None] * ev[:, :, None] * ev[:, None, :]
    np.add.at(q, e[0], outer)
    np.add.at(q, e[1], outer)
    nr = nu(ref[None])[0]
    q += normal_weight * nr[:, :, None] * nr[:, None, :]
    qinv = np.linalg.inv(q)
    evd = verts[:, e[0]] - verts[:, e[1]]  # (B, E, 3)
    pw = w[None, :, None, None] * evd[..., :, None] * ev[None, :, None, :]
    pm = np.zeros((len(verts), n, 3, 3))
    np.add.at(pm, (slice(None), e[0]), pw)
    np.add.at(pm, (slice(None), e[1]), pw)
    nd = nu(verts)
    pm += normal_weight * nd[..., :, None] * nr[None, :, None, :]
    t = pm @ qinv[None]
    u, sig, vt = np.linalg.svd(t)
    d = np.sign(np.linalg.det(u @ vt))
    u[..., :, 2] *= d[..., None]
    sig[..., 2] *= d
    r = u @ vt
    s = np.einsum("...ka,...k,...kb->...ab", vt, sig, vt)
    cos = np.clip((np.trace(r, axis1=-2, axis2=-1) - 1) / 2, -1, 1)
    theta = np.arccos(cos)
    skew = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1)
    sin = np.sin(theta)
    with np.errstate(invalid="ignore", divide="ignore"):
        logr = np.where(sin[..., None] > 1e-8, skew * (theta / (2 * sin))[..., None], skew / 2)
    iu = np.triu_indices(3)
    return np.concatenate([logr, s[..., iu[0], iu[1]]], axis=-1)


def plain_inverse(solver: DRSolver, feats: np.ndarray) -> np.ndarray:
    """Vertices with the same system but a fresh sparse solve (no reused factorisation)."""
    p = solver.poisson
    comps = solver.gradient_components(feats)
    rhs = p.rhs_matrix() @ p._stack(comps, feats.shape[0])
    a = p.system_matrix[1:, 1:].tocsc()
    x = np.zeros_like(rhs)
    x[1:] = spsolve(a, rhs[1:])
    return p._finish(x, feats.shape[0], None)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-save", action="store_true")
    ap.add_argument("--dense", action="store_true",
                    help="also time the dense-inverse backends (builds take 10-100 s)")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    neutral, faces, expr, names, ident = load_ict()
    b = len(expr)
    centroids = expr.mean(axis=1)
    rows = []

    # -- round trip --------------------------------------------------------------------------
    configs = [
        ("consistent, gao_weight=1 (default)", dict()),
        ("consistent, gao_weight=0 (exact)", dict(gao_weight=0.0)),
        ("consistent, gao_weight=0.3", dict(gao_weight=0.3)),
        ("gao, cotangent_clamped", dict(inverse="gao")),
        ("gao, cotangent", dict(inverse="gao", weights="cotangent")),
        ("gao, cotangent_abs", dict(inverse="gao", weights="cotangent_abs")),
        ("gao, uniform", dict(inverse="gao", weights="uniform")),
    ]
    solvers = {}
    for label, kw in configs:
        t = time.perf_counter()
        solver = DRSolver(neutral, faces, **kw)
        build = time.perf_counter() - t
        solvers[label] = (solver, build)
        back = solver.vertices(solver.features(expr), centroid=centroids)
        err = np.linalg.norm(back - expr, axis=-1)  # (B, V) mm
        per = err.mean(axis=1)
        rows.append({"name": f"round trip [{label}]", "mean_mm": float(per.mean()),
                     "worst_expression_mm": float(per.max()),
                     "worst_expression": names[int(per.argmax())],
                     "p99_mm": float(np.percentile(err, 99)), "max_mm": float(err.max())})

    # -- forward speed -------------------------------------------------------------------------
    default, build_default = solvers[configs[0][0]]
    gao, build_gao = solvers["gao, cotangent_clamped"]
    ours = default.features(expr)
    plain = plain_dr_features(neutral, faces, expr)
    same = float(np.abs(np.where(np.linalg.norm(ours[..., :3], axis=-1, keepdims=True) < 3.0,
                                 ours - plain, 0)).max())
    t_ours = best_time(lambda: default.features(expr), args.repeats)
    t_plain = best_time(lambda: plain_dr_features(neutral, faces, expr), max(1, args.repeats - 1))
    kern = "C kernels" if _kernels.AVAILABLE else "NumPy path (C kernels not built)"
    speed = [
        {"name": f"DR forward, facefactor ({kern})", "value": b / t_ours, "unit": "meshes/s",
         "target": ">= 300"},
        {"name": "DR forward, plain numpy (svd polar)", "value": b / t_plain, "unit": "meshes/s",
         "target": "", "note": f"max |difference| {same:.1e}"},
    ]

    if _kernels.AVAILABLE:  # the package's own NumPy path, measured in the same run
        _kernels.AVAILABLE = False
        try:
            numpy_solver = DRSolver(neutral, faces)
            t_np = best_time(lambda: numpy_solver.features(expr), args.repeats)
            f_np = numpy_solver.features(expr)
            t_np_inv = best_time(lambda: numpy_solver.vertices(f_np), args.repeats)
        finally:
            _kernels.AVAILABLE = True
        speed.append({"name": "DR forward, facefactor NumPy path", "value": b / t_np,
                      "unit": "meshes/s", "target": "", "note": "FACEFACTOR_NO_CKERNELS=1"})
        speed.append({"name": "DR inverse [consistent], facefactor NumPy path + SuperLU solve",
                      "value": 1e3 * t_np_inv / b, "unit": "ms/mesh", "target": "",
                      "note": "FACEFACTOR_NO_CKERNELS=1"})

    # -- inverse speed -------------------------------------------------------------------------
    for label, solver, build in (("consistent (default)", default, build_default), ("gao", gao, build_gao)):
        feats = solver.features(expr)
        t_inv = best_time(lambda: solver.vertices(feats), args.repeats)
        t = time.perf_counter()
        DRSolver(neutral, faces, inverse=solver.poisson.method)  # factorisation included
        build = min(build, time.perf_counter() - t)
        nnz = solver.poisson._lu.L.nnz + solver.poisson._lu.U.nnz
        speed.append({"name": f"DR inverse [{label}], factorised", "value": 1e3 * t_inv / b,
                      "unit": "ms/mesh", "target": "<= 3", "note": f"batch {b}, LU nnz {nnz}"})
        speed.append({"name": f"DR solver build [{label}] incl. factorisation", "value": 1e3 * build,
                      "unit": "ms", "target": ""})
        sub = feats[:4]
        t_plain_inv = best_time(lambda: plain_inverse(solver, sub), 1)
        speed.append({"name": f"DR inverse [{label}], plain spsolve per batch", "value": 1e3 * t_plain_inv / len(sub),
                      "unit": "ms/mesh", "target": "", "note": "no reused factorisation, batch 4"})

    # dense backends of the default inverse: the explicit inverse, one BLAS product per batch
    ref_feats = default.features(expr)
    ref_back = default.vertices(ref_feats)
    for backend in ("dense64", "dense32") if args.dense else ():
        t = time.perf_counter()
        dense = DRSolver(neutral, faces, backend=backend)
        build = time.perf_counter() - t
        t_inv = best_time(lambda: dense.vertices(ref_feats), args.repeats)
        diff = float(np.abs(dense.vertices(ref_feats) - ref_back).max())
        speed.append({"name": f"DR inverse [consistent, backend={backend}], factorised",
                      "value": 1e3 * t_inv / b, "unit": "ms/mesh", "target": "<= 3",
                      "note": f"batch {b}; build {1e3 * build:.0f} ms; max |diff| to sparse {diff:.1e} mm"})

    # -- deformation transfer ----------------------------------------------------------------
    jaw = expr[names.index("jawOpen")]
    t = time.perf_counter()
    dt = DeformationTransfer(ident, faces)
    dt_build = time.perf_counter() - t
    dt(neutral, jaw)  # builds the source operator once
    t_dt = best_time(lambda: dt(neutral, jaw), max(args.repeats, 5))
    speed.append({"name": "deformation transfer, 1 expression -> 1 identity", "value": 1e3 * t_dt,
                  "unit": "ms", "target": "< 50", "note": f"after factorising the identity ({1e3 * dt_build:.0f} ms)"})

    try:
        from facefactor.bench_results import format_table
    except ImportError:  # pragma: no cover
        format_table = None
    acc_cols = ["name", "mean_mm", "worst_expression_mm", "worst_expression", "p99_mm", "max_mm"]
    speed_cols = ["name", "value", "unit", "target", "note"]
    if format_table is not None:
        print(format_table(rows, acc_cols))
        print()
        print(format_table(speed, speed_cols))
    else:  # pragma: no cover
        for r in rows + speed:
            print(r)
    wall = time.perf_counter() - t_start
    print(f"\n{b} expressions, {len(neutral)} vertices; best of {args.repeats}; wall {wall:.1f} s")
    if not args.no_save:
        try:
            from facefactor.bench_results import write_result
        except ImportError:  # pragma: no cover
            return 0
        path = write_result(
            "dr", rows + speed, command="python bench/bench_dr.py",
            params={"repeats": args.repeats, "vertices": len(neutral), "faces": len(faces), "expressions": b,
                    "c_kernels": _kernels.AVAILABLE, "threads": os.environ.get("OMP_NUM_THREADS", "default")},
            wall_time_s=wall, columns=sorted({k for r in rows + speed for k in r}),
            notes="Round-trip errors in mm after matching each expression's centroid. Timings on the "
                  "2-core CPU machine, best of the repeats; see docs/benchmarks.md for what ran beside it.", out_dir=RESULTS)
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
