"""Pictures of a trained parts-sdf run (Gu 2024, Figs. 4.15-4.17, 5.11-5.13): part interpolation
between two training faces, random parts, +/-3 sigma along the first principal component of each
part's training codes (rows of marching-cubes meshes rendered front-on), and, with ``--store``
(the training store, for the registered meshes and their parts), the same +/-3 sigma moves as
motion maps (``motion``) and part editing ("wider nose", "thicker lips": ``edit``): the face's
registered vertices moved onto the model's surface, then onto the moved surface, coloured by how
far each moved (mm).

Run: ``.venv/bin/python bench/parts_sdf_figures.py RUN --out docs/figures [--store STORE --figures motion,edit]``
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

PARTS = ("nose", "eyes", "mouth", "rest")


def _row(model, codes_list, resolution: int, size: int) -> np.ndarray:
    from facefactor.viz.render import render_mesh

    meshes = [model.extract_mesh(c, resolution=resolution) for c in codes_list]
    frame = np.concatenate([v for v, _ in meshes])
    imgs = [render_mesh(v, f, view="front", size=(size, size), fit_to=frame) for v, f in meshes]
    return np.concatenate(imgs, axis=1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--out", type=Path, default=Path("docs/figures"))
    ap.add_argument("--resolution", type=int, default=64)
    ap.add_argument("--size", type=int, default=160)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--figures", default="interpolation,random,pc1", help="which pictures")
    ap.add_argument("--store", type=Path, default=None, help="the training store (motion and edit pictures)")
    ap.add_argument("--vmax", type=float, default=4.0, help="top of the motion colour scale (mm)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1: two were ~20x slower on the loaded machine)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    from facefactor.models import load_model
    from facefactor.models.parts_sdf_train import load_codes
    from facefactor.viz.render import save_png

    model = load_model(args.run)
    codes, names = load_codes(args.run / "train_codes.safetensors")
    neutral = [k for k, n in enumerate(names) if n.endswith("neutral") and "+" not in n]
    a, b = (neutral + [0, 1])[:2]
    ca, cb = codes[a:a + 1], codes[b:b + 1]
    args.out.mkdir(parents=True, exist_ok=True)
    which = set(args.figures.split(","))
    # Fig. 4.15: one part at a time from face a to face b
    rows = []
    for p in PARTS if "interpolation" in which else ():
        seq = []
        for t in np.linspace(0, 1, args.steps):
            z = ca.parts[p] * (1 - t) + cb.parts[p] * t
            seq.append(ca.with_(parts={**ca.parts, p: z}))
        rows.append(_row(model, seq, args.resolution, args.size))
    if rows:
        save_png(args.out / "parts_sdf_interpolation.png", np.concatenate(rows, axis=0))
    # Fig. 4.16: random parts (codes from the fitted prior), expression of face a
    gen = torch.Generator().manual_seed(0)
    rand = model.sample(args.steps, generator=gen)
    seq = [ca.with_(parts={p: rand.parts[p][k:k + 1] for p in PARTS}) for k in range(args.steps)]
    if "random" in which:
        save_png(args.out / "parts_sdf_random.png", _row(model, seq, args.resolution, args.size))
    # Fig. 4.17: -3 sigma .. +3 sigma along each part's first principal component
    rows = []
    for p in PARTS if "pc1" in which else ():
        z = codes.parts[p]
        _, s, vt = torch.linalg.svd(z - z.mean(0), full_matrices=False)
        sd = float(s[0]) / max(1.0, (len(z) - 1) ** 0.5)
        seq = [ca.with_(parts={**ca.parts, p: z.mean(0, keepdim=True) + t * sd * vt[0][None]})
               for t in np.linspace(-3, 3, args.steps)]
        rows.append(_row(model, seq, args.resolution, args.size))
    if rows:
        save_png(args.out / "parts_sdf_pc1.png", np.concatenate(rows, axis=0))
    if args.store is not None and which & {"motion", "edit"}:
        _registered_figures(model, codes, names, a, args, which)
    print(f"wrote {args.out}/parts_sdf_*.png (faces {names[a]} -> {names[b]})")
    return 0


def _registered_figures(model, codes, names, a: int, args, which: set) -> None:
    """Motion maps on the registered mesh of face ``a`` (see the module docstring)."""
    from facefactor.apps.parts import edit_part, part_directions, part_target, project_to_surface, with_part
    from facefactor.data import Store
    from facefactor.viz.render import render_mesh, save_png

    store = Store.open(args.store)
    ident, expr = names[a].split("/", 1)
    row = int(store.indices(identity=ident, expression=expr)[0])
    tri = np.asarray(store.faces)
    rn = list(store.region_names)
    part = np.array([rn[r] if rn[r] in PARTS[:3] else "rest" for r in np.asarray(store.regions)])
    base = codes[a:a + 1]
    x0 = project_to_surface(model, base, np.asarray(store.vertices[row]))

    def tile(x, colors, view="three_quarter"):
        return render_mesh(x.numpy(), tri, view=view, colors=colors, cmap="viridis", vmin=0.0, vmax=args.vmax,
                           size=(args.size, args.size), fit_to=x0.numpy())

    if "motion" in which:
        rows = []
        for p in PARTS:
            d, sd = part_directions(codes, p, 1)
            tiles = []
            for t in (-3.0, 3.0):
                moved = with_part(base, p, base.parts[p] + t * float(sd[0]) * d[0][None])
                x1 = project_to_surface(model, moved, x0)
                tiles.append(tile(x1, (x1 - x0).norm(dim=-1).numpy()))
            rows.append(np.concatenate(tiles, axis=1))
        save_png(args.out / "parts_sdf_pc1_motion.png", np.concatenate(rows, axis=0))
    if "edit" in which:
        rows = []
        for p, axis, scale, view in (("nose", "x", 1.3, "front"), ("mouth", "y", 1.4, "front")):
            res = edit_part(model, base, x0, part, part_target(x0, part, p, axis, scale), steps=150, lr=0.02)
            x1 = project_to_surface(model, res.codes, x0)
            m = (x1 - x0).norm(dim=-1).numpy()
            rows.append(np.concatenate([tile(x0, None, view), tile(x1, None, view), tile(x1, m, view)], axis=1))
            print(f"edit {res.description}: target |SDF| {res.target_before_mm:.2f} -> {res.target_after_mm:.2f} mm, "
                  f"moved {res.motion_by_part_mm}")
        save_png(args.out / "parts_sdf_edit.png", np.concatenate(rows, axis=0))


if __name__ == "__main__":
    sys.exit(main())
