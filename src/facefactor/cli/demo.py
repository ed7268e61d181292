"""``facefactor demo --out DIR``: the main job end to end on built-in data.

Makes a FaceWarehouse-like dataset from the built-in procedural face (no third-party data),
trains the linear identity + expression baseline and the bilinear model on its training
identities, evaluates both on the held-out identities with the shared protocol, prints the table
and renders a few test faces with their reconstructions.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from facefactor.cli._command import add_command, add_seed

__all__ = ["register", "run_demo"]


def run_demo(out: Path, ids: int = 30, resolution: int = 32, seed: int = 0) -> dict:
    import json

    import numpy as np
    import torch

    from facefactor._atomic import atomic_path
    from facefactor.data import Store
    from facefactor.data.synth import SynthConfig, synthesize
    from facefactor.metrics.protocol import evaluate, format_eval_table
    from facefactor.models import load_model
    from facefactor.workflow import train_run
    from facefactor.viz.render import add_colorbar, render_grid, save_png

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    store_path = out / "fw-procedural"
    print(f"1. dataset: fw preset from the procedural face, {ids} identities -> {store_path}")
    synthesize(SynthConfig(preset="fw", source="procedural", ids=ids, resolution=resolution, seed=seed),
               store_path, overwrite=True, progress=lambda msg: None)
    store = Store.open(store_path)
    split = store.split("default")
    print(f"   {len(store)} meshes, {store.num_vertices} vertices, {len(split.train)} train / "
          f"{len(split.test)} test samples")
    n_train_ids = len(set(store.samples.identity[split.train]))
    if n_train_ids < 3:
        raise ValueError(f"the demo needs at least 3 training identities, got {n_train_ids}: raise --ids")
    latent_id = min(20, n_train_ids - 1)
    docs, names = [], []
    for method, overrides in (("linear", [f"latent_id={latent_id}", "latent_exp=20"]),
                              ("bilinear", [f"latent_id={latent_id}", "latent_exp=20"])):
        run = out / f"run-{method}"
        print(f"2. train {method} -> {run}")
        train_run(method, store_path, run, overrides=overrides, overwrite=True, seed=seed)
        doc = evaluate(load_model(run), store, n_pairs=2000, n_specificity=200, seed=seed)
        with atomic_path(run / "eval.json") as tmp:
            tmp.write_text(json.dumps(doc, indent=2) + "\n")
        docs.append(doc)
        names.append(method)
    print("3. evaluation on the test identities (mm):")
    print(format_eval_table(docs, names))
    model = load_model(out / "run-linear")
    test = split.test[:: max(1, len(split.test) // 4)][:4]
    gt = np.asarray(store.vertices[test], dtype=np.float64)
    with torch.no_grad():
        codes = model.encode(torch.as_tensor(gt, dtype=torch.float32))
        rec = model.decode(codes).double().numpy()
        neutral = model.identity_mesh(codes).double().numpy()
    from facefactor.data.procedural import ProceduralFace

    skin = ProceduralFace(resolution=resolution, seed=seed).vertex_colors()  # eyeballs, irises
    meshes, colors, titles = [], [], []
    for k, i in enumerate(test):
        err = np.linalg.norm(rec[k] - gt[k], axis=1)
        meshes += [gt[k], rec[k], neutral[k]]
        colors += [skin, err, skin]
        titles += [f"{store.samples.expression[i]}", "reconstruction (error)", "identity mesh"]
    figure = out / "demo.png"
    grid = render_grid(meshes, store.faces, views=("front",), colors=colors, titles=titles,
                       cell=(192, 192), ncols=6, vmin=0.0, vmax=2.0, cmap="jet")
    save_png(figure, add_colorbar(grid, 0.0, 2.0, cmap="jet", label="error (mm)"))
    print(f"4. renders -> {figure}")
    return {"store": str(store_path), "evals": docs, "figure": str(figure)}


def _run(args: argparse.Namespace) -> int:
    run_demo(args.out, ids=args.ids, resolution=args.resolution, seed=args.seed)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "demo", _run, "generate built-in data, train, evaluate and render (no downloads)")
    p.add_argument("--out", type=Path, required=True, help="folder for the dataset, runs and renders")
    p.add_argument("--ids", type=int, default=30, help="identities (default 30)")
    p.add_argument("--resolution", type=int, default=32, help="procedural face grid resolution")
    add_seed(p, "seed of the data and the models (default 0)")
