"""``facefactor decode RUN CODES --resolution R --out MESH [--index I]``: a mesh from codes of an
implicit model (parts-sdf) by marching cubes at any resolution.

CODES is a codes file (safetensors, rows = faces): ``RUN/train_codes.safetensors`` (the training
faces), or what code fitting wrote. ``--index`` (or ``--name``) picks the row.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from facefactor.cli._command import add_command
from facefactor.cli._types import grid_resolution

__all__ = ["register", "run"]


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "decode", run, "extract the mesh of codes of an implicit model (marching cubes)")
    p.add_argument("run", type=Path, metavar="RUN", help="run directory of an implicit model (parts-sdf)")
    p.add_argument("codes", type=Path, metavar="CODES", help="codes file (e.g. RUN/train_codes.safetensors)")
    p.add_argument("--resolution", type=grid_resolution, default=128, metavar="R", help="grid cells per axis (default 128)")
    p.add_argument("--out", type=Path, required=True, metavar="MESH", help="output mesh (.obj or .ply)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--index", type=int, default=0, metavar="I", help="row of the codes file (default 0)")
    g.add_argument("--name", default=None, help="the face of this name in the codes file")


def run(args: argparse.Namespace) -> int:
    """Evaluate an implicit model's SDF for one row of a codes file on a grid and write its zero
    level set (marching cubes) as a mesh (.obj or .ply, mm)."""
    from facefactor.io import write_mesh
    from facefactor.models import load_model
    from facefactor.models.parts_sdf_train import load_codes

    if args.out.suffix.lower() not in (".obj", ".ply"):
        raise ValueError(f"--out {args.out}: expected a .obj or .ply file")
    model = load_model(args.run)
    if not model.supports("implicit"):
        raise ValueError(f"{args.run}: model {model.name!r} is not an implicit model (decode takes parts-sdf runs)")
    codes, names = load_codes(args.codes)
    n = codes.batch_size
    index = args.index
    if args.name is not None:
        if args.name not in names:
            raise ValueError(f"{args.codes}: no face named {args.name!r} (it holds {n} faces)")
        index = names.index(args.name)
    if not 0 <= index < n:
        raise ValueError(f"--index {index}: {args.codes} holds {n} faces (0..{n - 1})")
    verts, faces = model.extract_mesh(codes[index:index + 1], resolution=args.resolution)
    write_mesh(args.out, verts, faces)
    print(f"decoded face {index}{f' ({names[index]})' if index < len(names) else ''} at resolution "
          f"{args.resolution}: {len(verts)} vertices, {len(faces)} triangles -> {args.out}")
    return 0
