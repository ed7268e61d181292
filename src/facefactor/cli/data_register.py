"""``facefactor data register SCANDIR OUT --template STORE``: a folder of raw scans into a new store.

Every scan file in SCANDIR (mesh or point cloud, by suffix; sub-folders name the identity, as
``data import`` reads folders) is registered to the template topology (non-rigid ICP from the
store's mean face, or from a model fit with ``--model RUN``); a scan ``NAME.ext`` may have landmarks
in ``NAME.lmk.txt`` beside it. The new store holds the registered meshes with the template's faces,
landmarks and regions, a ``registration`` label (matched fraction, mean matched distance in mm per
sample) and ``matched.npy`` (N, V) bool: which template vertices matched the scan (the rest are
holes filled by the stiffness term, not measurements).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from facefactor.cli._command import add_command, add_overwrite

__all__ = ["register_data"]


def _scan_files(root: Path) -> list[Path]:
    from facefactor.io.scan import SCAN_SUFFIXES

    files = sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in SCAN_SUFFIXES
                   and not p.name.endswith(".lmk.txt") and not p.name.startswith("."))
    if not files:
        raise ValueError(f"{root}: no scan files ({', '.join(SCAN_SUFFIXES)})")
    return files


def _run(args: argparse.Namespace) -> int:
    """Register every scan in SCANDIR to STORE's template topology (non-rigid ICP) and write the
    results as a new store OUT."""
    from facefactor.apps.register import register_scan
    from facefactor.cli.fit import load_scan_inputs, open_template
    from facefactor.data import StoreWriter

    if not args.scandir.is_dir():
        raise NotADirectoryError(f"expected a folder of scans, got {args.scandir}")
    store, model = open_template(args.template, args.model)
    files = _scan_files(args.scandir)
    template = store.mean_face()
    with StoreWriter(args.out, name=f"registered-{args.scandir.name}", faces=store.faces,
                     num_vertices=store.num_vertices, overwrite=args.overwrite,
                     labels={"registration": ["matched_fraction", "mean_distance_mm"]}) as w:
        if store.landmarks is not None:
            w.set_landmarks(store.landmarks, store.landmark_names)
        if store.regions is not None:
            w.set_regions(store.regions, store.region_names)
        matched = []
        for k, path in enumerate(files):
            lmk = path.with_name(path.stem + ".lmk.txt")
            sc, lm = load_scan_inputs(path, lmk if lmk.exists() else None, store.landmarks)
            res = register_scan(sc, template, store.faces, model=model, landmarks=lm,
                                landmark_indices=store.landmarks if lm is not None else None,
                                units=args.units, max_distance=args.max_distance)
            rel = path.relative_to(args.scandir)
            identity = rel.parts[0] if len(rel.parts) > 1 else path.stem
            scale = args.units or 1.0
            s = res.summary()
            w.add(res.vertices * scale, identity=identity, expression=path.stem, source=str(rel),
                  is_neutral=False,
                  labels={"registration": np.array([s["matched_fraction"],
                                                    (s["mean_distance_matched"] or 0.0) * scale])})
            matched.append(res.matched)
            print(f"[{k + 1}/{len(files)}] {rel}: {int(res.matched.sum())}/{res.matched.size} vertices "
                  f"matched, {res.seconds:.1f} s")
        np.save(w.tmp_path / "matched.npy", np.stack(matched))
        (w.tmp_path / "registration.json").write_text(json.dumps(
            {"template": str(args.template), "model": str(args.model) if args.model else None,
             "files": [str(p.relative_to(args.scandir)) for p in files]}, indent=2) + "\n")
    print(f"wrote {args.out}: {len(files)} registered scans, {store.num_vertices} vertices")
    return 0


def register_data(sub: argparse._SubParsersAction) -> None:
    """Add ``register`` to the ``facefactor data`` group."""
    p = add_command(sub, "register", _run, "register a folder of raw scans into a new store")
    p.add_argument("scandir", type=Path, metavar="SCANDIR", help="folder of scans (meshes or point clouds; sub-folders name identities, NAME.lmk.txt gives landmarks)")
    p.add_argument("out", type=Path, metavar="OUT", help="the new store's directory")
    p.add_argument("--template", type=Path, required=True, metavar="STORE", help="store whose mean face is the template (its topology, landmarks and parts)")
    p.add_argument("--model", type=Path, default=None, metavar="RUN", help="fit this model to each scan first (initialisation of the non-rigid ICP)")
    p.add_argument("--units", type=float, default=None, metavar="MM",
                   help="millimetres per scan unit (the store is in mm); default: the scans are in mm")
    p.add_argument("--max-distance", type=float, default=10.0, metavar="MM", help="template vertices farther than this from the scan count as unmatched (default 10 mm)")
    add_overwrite(p, "OUT if it is a store facefactor wrote")
