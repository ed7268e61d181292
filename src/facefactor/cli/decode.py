"""``facefactor decode RUN CODES --resolution R --out MESH [--index I]``: a mesh from codes of an
implicit model (parts-sdf) by marching cubes at any resolution.

CODES is a codes file (safetensors, rows = faces): ``RUN/train_codes.safetensors`` (the training
faces), or what code fitting wrote. ``--index`` (or ``--name``) picks the row.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from facefactor.cli._command import add_command
from facefactor.cli._types import grid_resolution

__all__ = ["pick_codes", "register", "run"]


def pick_codes(path: Path, index: int, name: str | None) -> tuple[Any, list[str], int]:
    """The codes file ``path`` (``--codes``), its face names and the row ``--index`` / ``--name``
    picks; one clear error for a name it lacks or a row out of range."""
    from facefactor.models.parts_sdf_train import load_codes

    codes, names = load_codes(path)
    n = codes.batch_size
    if name is not None:
        if name not in names:
            raise ValueError(f"{path}: no face named {name!r} (it holds {n} faces)")
        index = names.index(name)
    if not 0 <= index < n:
        raise ValueError(f"--index {index}: {path} holds {n} faces (0..{n - 1})")
    return codes, names, index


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

    if args.out.suffix.lower() not in (".obj", ".ply"):
        raise ValueError(f"--out {args.out}: expected a .obj or .ply file")
    model = load_model(args.run)
    if not model.supports("implicit"):
        raise ValueError(f"{args.run}: model {model.name!r} is not an implicit model (decode takes parts-sdf runs)")
    codes, names, index = pick_codes(args.codes, args.index, args.name)
    verts, faces = model.extract_mesh(codes[index:index + 1], resolution=args.resolution)
    write_mesh(args.out, verts, faces)
    print(f"decoded face {index}{f' ({names[index]})' if index < len(names) else ''} at resolution "
          f"{args.resolution}: {len(verts)} vertices, {len(faces)} triangles -> {args.out}")
    return 0
