"""``facefactor data synth | render | fetch-ict``: synthetic datasets, renders, the ICT download."""

from __future__ import annotations

import argparse
from pathlib import Path

from facefactor.cli._command import add_command, add_overwrite, add_seed
from facefactor.cli._types import nonneg_float as _nonneg_float
from facefactor.cli._types import positive_int as _positive_int

__all__ = ["register_data"]




def _synth(args: argparse.Namespace) -> int:
    """Generate a synthetic dataset shaped like a seed dataset (fw FaceWarehouse, bu BU-3DFE, coma
    CoMA, scape FaceScape)."""
    from facefactor.data.synth import SynthConfig, synthesize

    id_modes = args.id_modes if args.id_modes is not None else (40 if args.identity == "linear" else 100)
    config = SynthConfig(preset=args.preset, source=args.source, ids=args.ids, seed=args.seed,
                         region=args.region, id_modes=id_modes, decimate=args.decimate,
                         noise=args.noise, rigid_deg=args.rigid_deg, frames=args.frames,
                         resolution=args.resolution, identity=args.identity, expression=args.expression,
                         traits=args.traits)
    path = synthesize(config, args.out, ict_path=args.ict, overwrite=args.overwrite, workers=args.workers,
                      measure=not args.no_measure)
    from facefactor.data import Store

    store = Store.open(path)
    print(f"wrote {path}: {len(store)} meshes, {len(store.identities())} identities, "
          f"{len(store.expressions())} expressions, {store.num_vertices} vertices")
    return 0


def _select(store, text: str | None, limit: int):
    import numpy as np

    if not text:
        return np.arange(min(len(store), limit))
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if part.startswith("identity="):
            out += store.indices(identity=part.split("=", 1)[1]).tolist()
        elif part.startswith("expression="):
            out += store.indices(expression=part.split("=", 1)[1]).tolist()
        elif "-" in part[1:]:
            a, b = part.split("-", 1)
            out += list(range(int(a), int(b) + 1))
        else:
            try:
                out.append(int(part))
            except ValueError:
                raise ValueError(f"--select: cannot read {part!r} (use indices, ranges a-b, "
                                 "identity=NAME or expression=NAME, comma separated)") from None
    idx = np.asarray(out[:limit], dtype=np.int64)
    if idx.size == 0:
        raise ValueError(f"--select {text!r} matches no sample")
    if idx.min() < 0 or idx.max() >= len(store):
        raise ValueError(f"--select: index out of range 0..{len(store) - 1}")
    return idx


def _render(args: argparse.Namespace) -> int:
    import numpy as np

    from facefactor.data import Store
    from facefactor.viz.render import part_colors, render_grid, save_png

    store = Store.open(args.store)
    idx = _select(store, args.select, args.max)
    meshes = [np.asarray(store.vertices[i], dtype=np.float64) for i in idx]
    colors = None
    if args.color == "parts":
        if store.regions is None:
            raise ValueError(f"{args.store}: the store has no part labels to colour by")
        colors = [part_colors(store.regions)] * len(meshes)
    titles = [f"{i}: {store.samples.identity[i]} {store.samples.expression[i]}" for i in idx]
    image = render_grid(meshes, store.faces, views=tuple(args.views.split(",")), colors=colors,
                        titles=titles, cell=(args.size, args.size), ncols=args.columns)
    save_png(args.out, image)
    print(f"wrote {args.out} ({len(meshes)} meshes)")
    return 0


def _fetch(args: argparse.Namespace) -> int:
    from facefactor.data.ict import fetch_ict

    path = fetch_ict(args.dest)
    print(f"ICT-FaceKit cloned to {path}; use --ict {path}")
    return 0


def register_data(sub: argparse._SubParsersAction) -> None:
    """Add synth, render and fetch-ict to the ``facefactor data`` group."""
    from facefactor.data.presets import PRESETS

    p = add_command(sub, "synth", _synth, "generate a synthetic dataset with ground truth")
    p.add_argument("preset", choices=sorted(PRESETS), help="the dataset it imitates: " + ", ".join(sorted(PRESETS)))
    p.add_argument("out", type=Path, help="store directory to create")
    p.add_argument("--source", choices=("ict", "procedural"), default="ict",
                   help="ict: the ICT face model (default); procedural: the built-in face, no third-party data")
    p.add_argument("--ict", default=None, help="ict_face.npz or an ICT-FaceKit clone (default: $FACEFACTOR_ICT)")
    p.add_argument("--ids", type=_positive_int, default=None, help="identities (default: the preset's)")
    add_seed(p, "seed of every random choice (default 0)")
    p.add_argument("--region", choices=("narrow", "full"), default="narrow",
                   help="ict: the face only (narrow, default) or with the head and neck (full)")
    p.add_argument("--id-modes", type=_positive_int, default=None,
                   help="ICT identity modes used (1-100; default 40 for --identity linear, 100 otherwise)")
    p.add_argument("--identity", choices=("linear", "detailed", "manifold"), default="linear",
                   help="identity regime (docs/data.md): linear ICT modes; all 100 modes plus surface "
                        "detail no PCA spans; a curved manifold of --traits latent traits")
    p.add_argument("--expression", choices=("standard", "corrective"), default="standard",
                   help="expression regime: standard, or with combination correctives and a wider jaw")
    p.add_argument("--traits", type=_positive_int, default=12, help="manifold: latent traits k")
    p.add_argument("--no-measure", action="store_true",
                   help="skip measuring the regime (identity floor, non-additive part)")
    p.add_argument("--decimate", type=_positive_int, default=None, metavar="V",
                   help="resample to a template of about V vertices")
    p.add_argument("--noise", type=_nonneg_float, default=0.0, metavar="MM", help="Gaussian vertex noise (mm)")
    p.add_argument("--rigid-deg", type=_nonneg_float, default=0.0, metavar="DEG",
                   help="random rigid motion per mesh: rotation std (deg), translation std (mm)")
    p.add_argument("--frames", type=_positive_int, default=None, help="coma: frames per sequence")
    p.add_argument("--resolution", type=_positive_int, default=48, help="procedural: grid resolution")
    p.add_argument("--workers", type=_positive_int, default=1, help="processes making identities")
    add_overwrite(p, "an existing store at OUT")

    r = add_command(sub, "render", _render, "render a grid of store samples to PNG")
    r.add_argument("store", type=Path, help="the dataset store directory")
    r.add_argument("--out", type=Path, required=True, help="the PNG file to write")
    r.add_argument("--select", default=None, help="indices, ranges a-b, identity=NAME, expression=NAME")
    r.add_argument("--max", type=_positive_int, default=12, help="at most this many meshes")
    r.add_argument("--views", default="front,side", help="views per mesh, comma-separated (front, side, ...)")
    r.add_argument("--color", choices=("none", "parts"), default="none", help="parts: colour the facial parts")
    r.add_argument("--size", type=_positive_int, default=192, help="pixels per cell (default 192)")
    r.add_argument("--columns", type=_positive_int, default=None, help="cells per row (default: one row per mesh)")

    f = add_command(sub, "fetch-ict", _fetch, "download ICT-FaceKit (git clone) for --ict")
    f.add_argument("dest", type=Path, help="folder to clone ICT-FaceKit into")
