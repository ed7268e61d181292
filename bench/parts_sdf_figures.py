"""Pictures of a trained parts-sdf run (Gu 2024, Figs. 4.15-4.17): part interpolation between two
training faces, random parts, and +/-3 sigma along the first principal component of each part's
training codes. Each picture is a row of marching-cubes meshes rendered front-on.

Run: ``.venv/bin/python bench/parts_sdf_figures.py RUN --out docs/figures``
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
    args = ap.parse_args(argv)
    torch.set_num_threads(2)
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
    print(f"wrote {args.out}/parts_sdf_{{interpolation,random,pc1}}.png (faces {names[a]} -> {names[b]})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
