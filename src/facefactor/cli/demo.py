"""``facefactor demo --out DIR``: the main job end to end on built-in data, through the model zoo.

Builds (or reuses) two zoo models, ``linear-fw`` (the linear identity + expression baseline) and
``bilinear-fw`` (the bilinear model): the zoo makes a FaceWarehouse-like dataset from the built-in
procedural face (no third-party data), trains each on its training identities and evaluates it on
the held-out identities with the shared protocol (facefactor.zoo). The demo prints their tables
side by side and renders a few test faces with their reconstructions (coloured by error) and
identity meshes. A second demo reuses the built models and only renders.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from facefactor.cli._command import add_command

__all__ = ["DEMO_MODELS", "register", "run_demo"]

#: The zoo models the demo shows: the first is rendered.
DEMO_MODELS = ("linear-fw", "bilinear-fw")


def run_demo(out: Path, models: tuple[str, ...] | list[str] = DEMO_MODELS, rebuild: bool = False) -> dict:
    import json

    import numpy as np
    import torch

    from facefactor import zoo
    from facefactor.data import Store
    from facefactor.data.procedural import ProceduralFace
    from facefactor.metrics.protocol import format_eval_table
    from facefactor.models import load_model
    from facefactor.viz.render import add_colorbar, render_grid, save_png

    models = list(models)
    if not models:
        raise ValueError("demo: --models names no zoo model (facefactor zoo list)")
    for name in models:
        zoo.run_dir(name)  # an unknown name: the zoo's one-line error, before anything is built
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"1. zoo models {', '.join(models)} in {zoo.zoo_dir()} (built once, reused afterwards)")
    docs = []
    for name in models:
        run = zoo.build(name, rebuild=rebuild, say=lambda line: print(f"   {line}"), table=False)
        docs.append(json.loads((run / "eval.json").read_text()))
    print("2. evaluation on the test identities (mm):")
    print(format_eval_table(docs, models))
    first = zoo.RECIPES[models[0]]
    store = Store.open(zoo.store_dir(models[0]))
    split = store.split("default")
    model = load_model(zoo.run_dir(models[0]))
    test = split.test[:: max(1, len(split.test) // 4)][:4]
    gt = np.asarray(store.vertices[test], dtype=np.float64)
    with torch.no_grad():
        codes = model.encode(torch.as_tensor(gt, dtype=torch.float32))
        rec = model.decode(codes).double().numpy()
        neutral = model.identity_mesh(codes).double().numpy()
    skin = None
    if first.source == "procedural":  # eyeballs and irises of the built-in face
        skin = ProceduralFace(resolution=first.resolution, seed=first.seed).vertex_colors()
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
    print(f"3. renders of {len(test)} test faces -> {figure}")
    print(f"   next: facefactor eval {zoo.run_dir(models[0])}   |   "
          f"import facefactor as ff; ff.zoo.load({models[0]!r})")
    return {"store": str(zoo.store_dir(models[0])), "runs": [str(zoo.run_dir(m)) for m in models],
            "evals": docs, "figure": str(figure)}


def _run(args: argparse.Namespace) -> int:
    models = [m for m in args.models.split(",") if m]
    run_demo(args.out, models=models, rebuild=args.rebuild)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "demo", _run, "build two zoo models on built-in data, evaluate and render (no downloads)",
                    description="Builds the zoo models linear-fw and bilinear-fw (facefactor zoo build: "
                                 "built-in procedural data, training, evaluation; about a minute the first "
                                 "time, reused afterwards), prints their eval tables side by side and "
                                 "renders test faces with their reconstructions.",
                    epilog="example: facefactor demo --out ~/.cache/facefactor/demo")
    p.add_argument("--out", type=Path, required=True, help="folder for the renders (demo.png)")
    p.add_argument("--models", default=",".join(DEMO_MODELS),
                   help=f"comma-separated zoo models to show, the first rendered (default {','.join(DEMO_MODELS)})")
    p.add_argument("--rebuild", action="store_true", help="build the zoo models again even if they are built")
