"""``facefactor edit-part RUN CODES --store STORE --part P --axis A --scale S --out DIR``: part
editing with the parts-based implicit model (parts-sdf; Gu 2024, Figs. 5.11-5.13): one part's code
optimised so that the surface passes through that part's points scaled about their centroid along
one axis ("wider nose": ``--part nose --axis x --scale 1.2``; "thicker lips": ``--part mouth
--axis y --scale 1.3``), every other code fixed.

The face's part points are the vertices of its registered mesh in STORE (whose regions name the
parts) moved onto the model's surface; by default the store sample named like the code row
("identity/expression").
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from facefactor.cli._command import add_command, add_overwrite
from facefactor.cli._types import grid_resolution, positive_float, positive_int

__all__ = ["register", "run"]


def register(sub: argparse._SubParsersAction) -> None:
    from facefactor.apps.parts import AXES, PART_NAMES

    p = add_command(sub, "edit-part", run, "edit one facial part of an implicit parts model towards a target shape")
    p.add_argument("run", type=Path, metavar="RUN", help="run directory of a parts-sdf model (variant parts)")
    p.add_argument("codes", type=Path, metavar="CODES", help="codes file (e.g. RUN/train_codes.safetensors)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--index", type=int, default=0, metavar="I", help="row of the codes file (default 0)")
    g.add_argument("--name", default=None, help="the face of this name in the codes file")
    p.add_argument("--store", type=Path, required=True, metavar="STORE",
                   help="mesh store with the face's registered mesh and part regions (nose, eyes, mouth)")
    p.add_argument("--sample", type=int, default=None, metavar="K",
                   help="the store sample of the face (default: the one named like the code row)")
    p.add_argument("--part", required=True, choices=PART_NAMES, help="the part to edit")
    p.add_argument("--axis", default="x", choices=sorted(AXES), help="axis of the scaling (default x: width)")
    p.add_argument("--scale", type=positive_float, default=1.2, metavar="S",
                   help="factor of the part's extent along the axis (default 1.2)")
    p.add_argument("--steps", type=positive_int, default=200, metavar="N", help="Adam steps (default 200)")
    p.add_argument("--lr", type=positive_float, default=0.01, metavar="LR", help="learning rate (default 0.01)")
    p.add_argument("--reg", type=float, default=1e-3, metavar="W",
                   help="weight of the code's move in prior standard deviations (default 1e-3)")
    p.add_argument("--resolution", type=grid_resolution, default=128, metavar="R",
                   help="marching-cubes grid cells per axis of the two meshes (default 128)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="folder to create: before.ply, after.ply, codes.safetensors, edit.json")
    add_overwrite(p, "an existing output folder")


def run(args: argparse.Namespace) -> int:
    """Optimise one part's code of a parts-sdf face towards a scaled copy of that part (the other
    codes and the network fixed) and write the meshes before and after, the edited codes and a
    report (how close the surface came to the target; how far each part moved)."""
    import numpy as np

    from facefactor._atomic import atomic_dir
    from facefactor.apps.parts import edit_part, part_target, project_to_surface
    from facefactor.data import Store
    from facefactor.io import write_mesh
    from facefactor.models import load_model
    from facefactor.cli.decode import pick_codes
    from facefactor.models.parts_sdf_train import save_codes

    model = load_model(args.run)
    codes, names, index = pick_codes(args.codes, args.index, args.name)
    store = Store.open(args.store)
    if store.regions is None or not {"nose", "eyes", "mouth"} <= set(store.region_names or []):
        raise ValueError(f"--store {args.store}: it has no part regions nose / eyes / mouth")
    k = args.sample
    if k is None:
        name = names[index] if index < len(names) else ""
        ident, _, expr = name.partition("/")
        found = store.indices(identity=ident, expression=expr) if ident and expr else []
        if len(found) == 0:
            raise ValueError(f"--store {args.store}: no sample named {name!r}; give --sample K")
        k = int(found[0])
    if not 0 <= k < len(store):
        raise ValueError(f"--sample {k}: {args.store} holds {len(store)} samples (0..{len(store) - 1})")
    base = codes[index:index + 1]
    names_r = list(store.region_names)
    vp = np.array([n if n in ("nose", "eyes", "mouth") else "rest" for n in np.asarray(names_r)[np.asarray(store.regions)]])
    surface = project_to_surface(model, base, np.asarray(store.vertices[k]))
    target = part_target(surface, vp, args.part, args.axis, args.scale)
    res = edit_part(model, base, surface, vp, target, steps=args.steps, lr=args.lr, reg=args.reg)
    v0, f0 = model.extract_mesh(base, resolution=args.resolution)
    v1, f1 = model.extract_mesh(res.codes, resolution=args.resolution)
    report = {"run": str(args.run), "codes": str(args.codes), "index": index,
              "name": names[index] if index < len(names) else None, "store": str(args.store), "sample": k,
              "target": res.description, "steps": args.steps, "lr": args.lr, "reg": args.reg,
              "target_before_mm": res.target_before_mm, "target_after_mm": res.target_after_mm,
              "motion_part_mm": res.motion_part_mm, "motion_other_mm": res.motion_other_mm,
              "motion_by_part_mm": res.motion_by_part_mm}
    with atomic_dir(args.out, overwrite=args.overwrite) as tmp:
        write_mesh(tmp / "before.ply", v0, f0)
        write_mesh(tmp / "after.ply", v1, f1)
        save_codes(tmp / "codes.safetensors", res.codes, [report["name"] or f"face_{index}"])
        (tmp / "edit.json").write_text(json.dumps(report, indent=2) + "\n")
    print(f"{res.description}: target |SDF| {res.target_before_mm:.3f} -> {res.target_after_mm:.3f} mm; "
          f"moved {args.part} {res.motion_part_mm:.3f} mm, the other parts {res.motion_other_mm:.3f} mm -> {args.out}")
    return 0
