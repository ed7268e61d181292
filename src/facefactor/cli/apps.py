"""The application commands: transfer, neutralize, interpolate, sample, recognize, edit.

Each loads the model of a run directory RUN (``facefactor train ... --out RUN``), reads faces given
as mesh files in the model's topology or ``STORE#index`` (with ``--fit``, raw scans too: the model
is fitted to each and its fitted face used, :func:`facefactor.apps.inputs.load_face`), calls the library function of
:mod:`facefactor.apps` and writes meshes atomically (files by their suffix, .obj or .ply; a
folder is built beside its destination and renamed into place, with a ``manifest.json`` saying
what each file is). A model that cannot do what is asked (PCA asked to transfer an expression)
is a one-line error and exit 1.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from facefactor.cli._command import add_command, add_overwrite, add_seed
from facefactor.cli._types import finite_float as _finite_float
from facefactor.cli._types import positive_int as _positive_int

__all__ = ["register"]




def _mesh_out(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, type=Path, metavar="OUT.obj",
                        help="the mesh to write (.obj or .ply), atomically")


def _dir_out(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, type=Path, metavar="DIR", help="the folder to create")
    parser.add_argument("--format", choices=("obj", "ply"), default="obj", help="mesh format (default obj)")
    add_overwrite(parser, "DIR if it exists")


def _run_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", metavar="RUN", help="the run directory holding the model")


def _fit_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--fit", action="store_true",
                   help="take face files not in the model's topology (a mesh of any topology, a point cloud "
                        ".xyz/.txt/.pts/.npy/.ply) as raw scans: fit the model to each (as facefactor fit) and use "
                        "the fitted face; the output is then in the model's frame, mm")


def _faces(args: argparse.Namespace, specs: list[str], model: Any) -> Any:
    """The faces of ``specs`` (with ``--fit``, raw scans fitted first, a line printed for each)."""
    from facefactor.apps.inputs import load_faces

    def said(where: str, result: Any) -> None:
        s = result.summary()
        print(f"fitted {where}: mean residual {s['mean_residual_mm']:.3f} mm over {s['points']} points, "
              f"{s['iterations']} iterations, {s['seconds']:.1f} s")

    return load_faces(specs, model, fit_scans=getattr(args, "fit", False), on_fit=said)


def register(subparsers: Any) -> None:
    """Add the application commands to the CLI."""
    face_help = ("a mesh file in the model's topology, STORE#index or STORE#identity/expression "
                 "(a raw scan with --fit)")

    p = add_command(subparsers, "transfer", run_transfer, "a face with the identity of A and the expression of B")
    _run_arg(p)
    p.add_argument("--identity", required=True, metavar="A", help=f"the identity face ({face_help})")
    p.add_argument("--expression", required=True, metavar="B", help=f"the expression face ({face_help})")
    p.add_argument("--intensity", type=_finite_float, default=None, metavar="X",
                   help="scale the transferred expression's intensity (0 neutral, 1 as it is)")
    _fit_arg(p)
    _mesh_out(p)

    p = add_command(subparsers, "neutralize", run_neutralize, "remove a face's expression (its identity mesh)")
    _run_arg(p)
    p.add_argument("face", metavar="FACE", help=face_help)
    _fit_arg(p)
    _mesh_out(p)

    p = add_command(subparsers, "interpolate", run_interpolate,
                    "faces from A to B along one code (identity, expression, latent, a part)")
    _run_arg(p)
    p.add_argument("a", metavar="A", help=face_help)
    p.add_argument("b", metavar="B", help=face_help)
    p.add_argument("--factor", required=True, metavar="FACTOR",
                   help="identity, expression, latent, a part name, or all (every code)")
    p.add_argument("--steps", type=_positive_int, default=5, metavar="N",
                   help="number of faces, endpoints included (>= 2, default 5)")
    _fit_arg(p)
    _dir_out(p)

    p = add_command(subparsers, "sample", run_sample, "random faces from the model's prior")
    _run_arg(p)
    p.add_argument("-n", type=_positive_int, required=True, metavar="N", help="number of faces")
    p.add_argument("--factor", choices=("identity", "expression"), default=None,
                   help="vary only this factor")
    add_seed(p, "random seed (default 0)", metavar="S")
    p.add_argument("--intensity", type=_finite_float, default=None, metavar="X",
                   help="scale the sampled expressions' intensity (models with an expression code)")
    p.add_argument("--au", default=None, metavar="AU12=1.0,AU6=0.5",
                   help="action-unit activations (models conditioned on action units)")
    p.add_argument("--identity", default=None, metavar="NAME",
                   help="generate this training identity class (models with a conditional generator)")
    p.add_argument("--expression", default=None, metavar="NAME",
                   help="with --identity: generate this expression class")
    _dir_out(p)

    p = add_command(subparsers, "recognize", run_recognize, "rank-1 face identification by identity codes")
    _run_arg(p)
    p.add_argument("--gallery", required=True, metavar="DIR_OR_STORE", help="the gallery faces")
    p.add_argument("--probe", required=True, metavar="DIR_OR_STORE", help="the probe faces")
    p.add_argument("--json", type=Path, default=None, metavar="OUT", help="write per-probe results here")

    p = add_command(subparsers, "edit", run_edit, "move a face along a principal direction of a code")
    _run_arg(p)
    p.add_argument("face", metavar="FACE", help=face_help)
    p.add_argument("--factor", required=True, metavar="FACTOR",
                   help="identity, expression (latent or a part name where the model has them)")
    p.add_argument("--direction", required=True, metavar="pcK", help="principal direction, pc1 the largest")
    p.add_argument("--amount", type=_finite_float, required=True, metavar="A",
                   help="how far, in standard deviations along the direction")
    p.add_argument("--stats", default=None, metavar="DIR_OR_STORE",
                   help="faces whose codes give the directions (default: the training samples)")
    _fit_arg(p)
    _mesh_out(p)


# ---------------------------------------------------------------------------------------------


def _check_mesh_suffix(path: Path) -> None:
    from facefactor.io import WRITE_SUFFIXES

    if path.suffix.lower() not in WRITE_SUFFIXES:
        raise ValueError(f"--out {path}: cannot write suffix {path.suffix!r}; expected one of "
                         f"{', '.join(WRITE_SUFFIXES)}")


def _load(run: str) -> Any:
    from facefactor.models import load_model

    return load_model(run)


def _write_one(path: Path, verts: Any, model: Any) -> None:
    from facefactor.apps.inputs import decode_numpy, model_faces
    from facefactor.io import write_mesh

    faces = model_faces(model)
    if faces is None:
        raise ValueError(f"model {model.name!r} has no mesh topology to write")
    write_mesh(path, decode_numpy(verts)[0], faces)


def _write_dir(out: Path, verts: Any, model: Any, stem: str, fmt: str, overwrite: bool,
               manifest: dict[str, Any]) -> list[str]:
    from facefactor._atomic import atomic_dir
    from facefactor.apps.inputs import decode_numpy, model_faces
    from facefactor.io import write_mesh

    faces = model_faces(model)
    if faces is None:
        raise ValueError(f"model {model.name!r} has no mesh topology to write")
    arr = decode_numpy(verts)
    width = max(3, len(str(len(arr) - 1)))
    names = [f"{stem}_{k:0{width}d}.{fmt}" for k in range(len(arr))]
    with atomic_dir(out, overwrite=overwrite) as tmp:
        for name, v in zip(names, arr):
            write_mesh(tmp / name, v, faces)
        doc = {**manifest, "files": names}
        (tmp / "manifest.json").write_text(json.dumps(doc, indent=2) + "\n")
    return names


def run_transfer(args: argparse.Namespace) -> int:
    """Decode the identity code of A with the expression code of B."""
    from facefactor.apps.transfer import transfer_expression

    _check_mesh_suffix(args.out)
    model = _load(args.run)
    model.require("disentangle")
    faces = _faces(args, [args.identity, args.expression], model)
    out = transfer_expression(model, faces[:1], faces[1:], intensity=args.intensity)
    _write_one(args.out, out, model)
    extra = "" if args.intensity is None else f", intensity x{args.intensity:g}"
    print(f"wrote {args.out}: identity of {args.identity}, expression of {args.expression}{extra}")
    return 0


def run_neutralize(args: argparse.Namespace) -> int:
    """Write the neutral face of FACE as the model sees it."""
    from facefactor.apps.neutralize import neutralize

    _check_mesh_suffix(args.out)
    model = _load(args.run)
    model.require("disentangle")
    _write_one(args.out, neutralize(model, _faces(args, [args.face], model)), model)
    print(f"wrote {args.out}: the neutral of {args.face}")
    return 0


def run_interpolate(args: argparse.Namespace) -> int:
    """Linear interpolation of one code from A's to B's, the other codes held at A's; writes
    DIR/step_000.obj ... (step 0 is A's reconstruction)."""
    from facefactor.apps.interpolate import interpolate, interpolation_weights

    t = interpolation_weights(args.steps)
    model = _load(args.run)
    faces = _faces(args, [args.a, args.b], model)
    out = interpolate(model, faces[:1], faces[1:], args.factor, args.steps)
    manifest = {"command": "interpolate", "run": str(args.run), "a": args.a, "b": args.b,
                "factor": args.factor, "t": t}
    _write_dir(args.out, out, model, "step", args.format, args.overwrite, manifest)
    print(f"wrote {len(t)} faces to {args.out}: {args.factor} from {args.a} to {args.b}")
    return 0


def run_sample(args: argparse.Namespace) -> int:
    """Draw N faces from the model's prior: whole faces, or with --factor identity only identities
    (neutral faces) or --factor expression only expressions (on the mean face). Writes
    DIR/sample_000.obj ..."""
    from facefactor.apps.controls import parse_action_units
    from facefactor.apps.sample import sample_faces

    from facefactor.apps.sample import generate_faces

    aus = parse_action_units(args.au) if args.au is not None else None
    model = _load(args.run)
    if args.expression is not None and args.identity is None:
        raise ValueError("sample: --expression needs --identity (the conditional generator takes both)")
    if args.identity is not None:
        if args.factor is not None:
            raise ValueError("sample: --factor does not combine with --identity")
        out = generate_faces(model, args.n, args.identity, args.expression, intensity=args.intensity,
                             aus=aus, seed=args.seed)
    else:
        out = sample_faces(model, args.n, factor=args.factor, seed=args.seed, intensity=args.intensity, aus=aus)
    manifest = {"command": "sample", "run": str(args.run), "n": args.n, "factor": args.factor,
                "seed": args.seed, "intensity": args.intensity, "au": aus,
                "identity": args.identity, "expression": args.expression}
    _write_dir(args.out, out, model, "sample", args.format, args.overwrite, manifest)
    what = {None: "faces", "identity": "identities (neutral faces)",
            "expression": "expressions (on the mean face)"}[args.factor]
    print(f"wrote {args.n} sampled {what} to {args.out} (seed {args.seed})")
    return 0


def run_recognize(args: argparse.Namespace) -> int:
    """Identify each probe as the gallery identity with the most similar identity code (cosine). A
    store gallery holds each identity's first neutral; store probes are its samples not in the
    gallery. Folders: identity = the first subfolder's name, or a top-level file's stem before its
    first underscore, or labels.csv (path,identity)."""
    from facefactor._atomic import atomic_path
    from facefactor.apps.recognize import recognize

    model = _load(args.run)
    model.require("disentangle")
    res = recognize(model, args.gallery, args.probe)
    print(f"rank-1 accuracy {100 * res.accuracy:.1f}% ({res.n_correct}/{len(res.probes)} probes, "
          f"{len(res.gallery_names)} gallery identities)")
    if res.skipped:
        print(f"skipped {len(res.skipped)} probes whose identity is not in the gallery "
              f"(e.g. {res.skipped[0]})")
    if args.json is not None:
        doc = res.to_json(run=str(args.run), model=model.name, gallery=str(args.gallery),
                          probe=str(args.probe))
        with atomic_path(args.json) as tmp:
            tmp.write_text(json.dumps(doc, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


def run_edit(args: argparse.Namespace) -> int:
    """Move FACE's code along its K-th principal direction by AMOUNT standard deviations. The
    directions are the PCA of the codes of --stats, else of the model's training samples
    (RUN/config.json)."""
    from facefactor.apps.edit import edit_face, parse_direction, run_code_statistics
    from facefactor.apps.factors import require_factor
    from facefactor.apps.inputs import encode_faces

    _check_mesh_suffix(args.out)
    k = parse_direction(args.direction)
    model = _load(args.run)
    face = _faces(args, [args.face], model)
    require_factor(model, encode_faces(model, face), args.factor)  # a plain error before any statistics
    stats = run_code_statistics(model, args.factor, run_dir=args.run, source=args.stats)
    stats.direction(k)  # fail before decoding when K is out of range
    _write_one(args.out, edit_face(model, face, args.factor, k, args.amount, stats), model)
    print(f"wrote {args.out}: {args.factor} pc{k} {args.amount:+g} std (std {stats.std[k - 1]:.4g}; "
          f"directions from {stats.source})")
    return 0
