"""``facefactor fit RUN SCAN --out DIR`` and ``facefactor register SCAN --template STORE --out MESH``.

``fit`` fits the model of a run to a raw scan (mesh in any topology, or a .xyz/.txt/.npy/.ply point
cloud) and writes, into a folder built beside DIR and renamed into place: ``fitted.obj`` (the fitted
face in the template topology, in the scan's frame and units), ``codes.json`` (the codes and the
similarity), ``residuals.npy`` (per scan point, mm), ``summary.json``; it prints one line. For an
implicit model (parts-sdf) the codes are fitted to the scan's points with the run's ``fit`` settings
and ``fitted.obj`` is the extracted surface (a mesh of its own topology).

``register`` deforms a template (the store's mean face, or a model fit with ``--model RUN``) onto the
scan by non-rigid ICP and writes the mesh, plus ``MESH.json`` beside it listing the template vertices
that could not be matched to the scan (holes, unseen parts).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from facefactor.cli._command import add_command, add_overwrite, add_seed
from facefactor.cli._types import positive_int as _positive_int

__all__ = ["register", "landmark_indices_for", "load_scan_inputs"]


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (np.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def landmark_indices_for(run: Path | None, store: Path | None) -> np.ndarray | None:
    """The landmark vertex indices of ``store``, or of the store named in ``RUN/config.json``."""
    from facefactor.data import Store

    path = store
    if path is None and run is not None:
        cfg = run / "config.json"
        if cfg.is_file():
            try:
                path = json.loads(cfg.read_text()).get("store")
            except (json.JSONDecodeError, AttributeError):
                path = None
    if path is None or not Path(path).exists():
        return None
    return Store.open(path).landmarks


def load_scan_inputs(scan: Path, landmarks: Path | None, indices: np.ndarray | None) -> tuple[Any, Any]:
    """Read the scan and its landmarks (checked against the store's landmark count)."""
    from facefactor.io.scan import read_landmarks, read_scan

    sc = read_scan(scan)
    lm = None
    if landmarks is not None:
        if indices is None:
            raise ValueError(f"{landmarks}: landmarks need the store's landmark definition; give --store "
                             "STORE (a store with landmarks)")
        lm = read_landmarks(landmarks, expected=int(len(indices)))
    return sc, lm


def _write_outputs(out: Path, result: Any, model: Any, overwrite: bool) -> None:
    from facefactor._atomic import atomic_dir
    from facefactor.io import write_mesh

    codes = {k: v.detach().cpu().double().numpy().reshape(-1).tolist() for k, v in result.codes.tensors().items()}
    doc = {"codes": codes, "model": model.name,
           "similarity": {"comment": "x_scan = scale * rotation @ x_model + translation",
                          "scale": result.scale, "rotation": result.rotation.tolist(),
                          "translation": result.translation.tolist()}}
    summary = result.summary()
    with atomic_dir(out, overwrite=overwrite) as tmp:
        faces = result.faces if result.faces is not None else model.faces.cpu().numpy()
        write_mesh(tmp / "fitted.obj", result.vertices, faces)
        (tmp / "codes.json").write_text(json.dumps(doc, indent=2) + "\n")
        np.save(tmp / "residuals.npy", result.residuals.astype(np.float64))
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")


def _implicit_settings(run: Path) -> dict[str, Any]:
    """The code-fitting and loss settings of an implicit model's run (its config.json)."""
    from facefactor.config import config_from_dict
    from facefactor.models import get_model_class

    doc = json.loads((run / "config.json").read_text())
    cfg = config_from_dict(get_model_class(doc["method"]).Config, doc["config"])
    return {"config": cfg.fit, "loss": cfg.loss}


def _run_fit(args: argparse.Namespace) -> int:
    """Fit RUN's model to a raw scan (mesh of any topology, or a point cloud .xyz/.txt/.npy/.ply)
    and write fitted.obj, codes.json, residuals.npy and summary.json into DIR. An implicit model
    (parts-sdf) fits its codes to the scan's points; fitted.obj is then its extracted surface
    (--iterations: its Adam steps)."""
    from facefactor.apps.fit import fit, is_implicit
    from facefactor.models import load_model

    if args.out.exists() and not args.overwrite:
        raise FileExistsError(f"{args.out} already exists (pass --overwrite to replace it)")
    t0 = time.perf_counter()
    model = load_model(args.run)
    indices = landmark_indices_for(args.run, args.store)
    sc, lm = load_scan_inputs(args.scan, args.landmarks, indices)
    overrides = {"seed": args.seed}
    if args.iterations is not None:
        overrides["iterations"] = args.iterations
    if args.optimizer is not None:
        overrides["optimizer"] = args.optimizer
    if is_implicit(model):  # parts-sdf: codes from the scan's points, a marching-cubes mesh
        overrides = {"seed": args.seed, **_implicit_settings(args.run)}
        if args.iterations is not None:
            overrides["config"].steps = args.iterations
    res = fit(model, sc, landmarks=lm, landmark_indices=indices if lm is not None else None,
              units=args.units, **overrides)
    _write_outputs(args.out, res, model, args.overwrite)
    print(f"fitted {model.name} to {args.scan.name} ({res.residuals.size} points): mean residual "
          f"{res.residuals.mean():.3f} mm, {res.iterations} iterations, {time.perf_counter() - t0:.2f} s "
          f"-> {args.out}")
    return 0


def _run_register(args: argparse.Namespace) -> int:
    """Deform the template (STORE's mean face, or a model fit with --model) onto SCAN by non-rigid
    ICP (Amberg et al. 2007); write MESH and MESH.json (matched / unmatched template vertices)."""
    from facefactor._atomic import atomic_path
    from facefactor.apps.register import register_scan
    from facefactor.io import write_mesh

    if args.out.exists() and not args.overwrite:
        raise FileExistsError(f"{args.out} already exists (pass --overwrite to replace it)")
    store, model = open_template(args.template, args.model)
    indices = store.landmarks
    sc, lm = load_scan_inputs(args.scan, args.landmarks, indices)
    res = register_scan(sc, store.mean_face(), store.faces, model=model, landmarks=lm,
                        landmark_indices=indices if lm is not None else None, units=args.units,
                        max_distance=args.max_distance)
    write_mesh(args.out, res.vertices, store.faces)
    report = {**res.summary(), "scan": str(args.scan), "template": str(args.template),
              "unmatched_vertices": np.flatnonzero(~res.matched).tolist()}
    with atomic_path(args.out.with_name(args.out.name + ".json")) as tmp:
        tmp.write_text(json.dumps(report) + "\n")
    print(f"registered {args.scan.name} to {store.num_vertices} template vertices: "
          f"{int(res.matched.sum())} matched, {int((~res.matched).sum())} unmatched (holes or unseen), "
          f"{res.seconds:.1f} s -> {args.out}")
    return 0


def register(subparsers: Any) -> None:
    """Add ``fit`` and ``register`` to the CLI."""
    p = add_command(subparsers, "fit", _run_fit, "fit a model to a raw scan or point cloud")
    p.add_argument("run", type=Path, metavar="RUN",
                   help="run directory of a model that decodes codes to vertices, or of parts-sdf")
    p.add_argument("scan", type=Path, metavar="SCAN", help="mesh (.obj .ply .off .wrl) or point cloud (.xyz .txt .pts .npy, .ply without faces)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output directory (fitted.obj, codes.json, residuals.npy, summary.json)")
    p.add_argument("--landmarks", type=Path, default=None, metavar="L.txt",
                   help="3D landmarks on the scan, one 'x y z' per line in the store's landmark order")
    p.add_argument("--store", type=Path, default=None,
                   help="store whose landmark definition --landmarks follows (default: RUN's training store)")
    p.add_argument("--units", type=_positive_float, default=None, metavar="MM",
                   help="millimetres per scan unit when known (1 for mm, 1000 for m); default: estimate the scale")
    p.add_argument("--iterations", type=_positive_int, default=None, help="code optimisation steps (default: the optimiser's own)")
    p.add_argument("--optimizer", choices=("gauss-newton", "adam"), default=None, help="gauss-newton (default) or adam (Tewari 2021, step 0.05)")
    add_seed(p, "seed of the point subsets and of the prior's samples (default 0)")
    add_overwrite(p, "DIR if it exists")

    r = add_command(subparsers, "register", _run_register,
                    "register a raw scan to a store's template by non-rigid ICP")
    r.add_argument("scan", type=Path, metavar="SCAN", help="mesh or point cloud to register")
    r.add_argument("--template", type=Path, required=True, metavar="STORE", help="store whose mean face is the template (its topology and landmarks)")
    r.add_argument("--out", type=Path, required=True, metavar="MESH", help="registered mesh (.obj or .ply), with MESH.json beside it")
    r.add_argument("--model", type=Path, default=None, metavar="RUN", help="fit this model first (initialisation)")
    r.add_argument("--landmarks", type=Path, default=None, metavar="L.txt", help="3D landmarks of the scan, one per line, in the store's landmark order")
    r.add_argument("--units", type=_positive_float, default=None, metavar="MM", help="millimetres per scan unit when known (default: estimated with the scale)")
    r.add_argument("--max-distance", type=_positive_float, default=10.0, metavar="MM",
                   help="reject correspondences farther than this (default 10 mm)")
    add_overwrite(r, "MESH if it exists")


def open_template(template: Path, model_dir: Path | None) -> tuple[Any, Any]:
    """The template store of a registration and, when given, the model that initialises it
    (checked to be in the template's topology)."""
    from facefactor.data import Store

    store = Store.open(template)
    model = None
    if model_dir is not None:
        from facefactor.apps.inputs import check_topology
        from facefactor.models import load_model

        model = load_model(model_dir)
        check_topology(model, store.num_vertices, store.faces, str(template))
    return store, model
