"""``facefactor data swap | sdf``: composite faces by part swapping, SDF samples for implicit models."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from facefactor.cli._command import add_command, add_overwrite, add_quiet, add_seed
from facefactor.cli._types import positive_float as _positive_float
from facefactor.cli._types import nonneg_int as _nonneg_int
from facefactor.cli._types import positive_int as _positive_int

__all__ = ["register_data"]

_MESH_SUFFIXES = (".obj", ".ply")


def _swap(args: argparse.Namespace) -> int:
    """Put the nose, eyes and/or mouth of face a onto face b (Gu 2024, section 4.1.4): affine fit of
    the part's ring, Laplacian blend. OUT ending in .obj/.ply writes one mesh (--a, --b); otherwise
    a store."""
    import numpy as np

    from facefactor.data import Store
    from facefactor.data.swap import PartSwapper, random_pairs, write_swap_store

    store = Store.open(args.store)
    out = Path(args.out)
    if (args.a is None) != (args.b is None):
        raise ValueError("--a and --b go together (the face giving the parts and the one giving the rest)")
    for name in ("a", "b"):
        i = getattr(args, name)
        if i is not None and not 0 <= i < len(store):
            raise ValueError(f"--{name} {i}: sample index out of range 0..{len(store) - 1}")
    if out.suffix.lower() in _MESH_SUFFIXES:
        if args.a is None:
            raise ValueError(f"writing one mesh ({out.name}) needs --a and --b")
        from facefactor.io import write_mesh

        if out.exists() and not args.overwrite:
            raise FileExistsError(f"{out} already exists (pass --overwrite to replace it)")
        sw = PartSwapper(store.faces, store.regions, store.region_names, blend=args.blend, fit=args.fit)
        mesh = sw.swap(store.vertices[args.a], store.vertices[args.b], args.parts)
        write_mesh(out, mesh, store.faces)
        print(f"wrote {out}: parts {args.parts} of sample {args.a} on sample {args.b} ({args.blend})")
        return 0
    indices = None
    if args.a is not None:
        pairs = np.array([[args.a, args.b]])
    else:  # by default the training identities only: composites for training never carry test parts
        use = store.splits or args.part == "all" or args.split is not None
        indices = store.resolve(args.split, args.part)[1] if use else None
        pairs = random_pairs(store, args.pairs, seed=args.seed, indices=indices)
    write_swap_store(store, out, pairs, parts=args.parts, blend=args.blend, fit=args.fit,
                     sequential=args.sequential, template_indices=indices, overwrite=args.overwrite)
    new = Store.open(out)
    print(f"wrote {out}: {len(new)} meshes from {len(pairs)} pairs ({args.blend} blend)")
    return 0


def _sdf(args: argparse.Namespace) -> int:
    """Signed-distance samples of each face for implicit models, written as memory-mapped arrays
    (needs facefactor[sdf])."""
    from facefactor.data import Store
    from facefactor.data.sdf_store import SDFConfig, write_sdf_store

    store = Store.open(args.store)
    cfg = SDFConfig(surface=args.surface, near=args.near, uniform=args.uniform,
                    near_sigma=tuple(args.near_sigma), sign=args.sign, seed=args.seed)
    indices = None
    if args.max is not None:
        indices = range(min(args.max, len(store)))
    progress = None if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    out = write_sdf_store(store, args.out, cfg, indices=indices, workers=args.workers,
                          overwrite=args.overwrite, progress=progress)
    from facefactor.data.sdf_store import SDFStore

    d = SDFStore.open(out)
    print(f"wrote {out}: {len(d)} meshes x ({cfg.surface} surface, {cfg.near} near, {cfg.uniform} "
          f"uniform) samples in {d.meta['seconds']:.1f} s")
    return 0


def register_data(sub: argparse._SubParsersAction) -> None:
    """Add swap and sdf to the ``facefactor data`` group."""
    from facefactor.data.swap import BLENDS, FITS
    from facefactor.geometry.sdf import SIGN_METHODS

    p = add_command(sub, "swap", _swap, "composite faces: facial parts of one face on another (Laplacian blend)")
    p.add_argument("store", type=Path, help="store with part labels (regions.npy)")
    p.add_argument("out", type=Path, help="a store directory, or a .obj/.ply file for one composite")
    p.add_argument("--a", type=_nonneg_int, default=None, help="sample giving the parts")
    p.add_argument("--b", type=_nonneg_int, default=None, help="sample giving the rest")
    p.add_argument("--pairs", type=_positive_int, default=16,
                   help="random (a, b) pairs of neutrals of different identities (default 16)")
    p.add_argument("--split", default=None, help="split the random pairs are drawn from (default: the store's default split)")
    p.add_argument("--part", choices=("train", "test", "val", "all"), default="train",
                   help="part of --split whose identities the random pairs use (default train, so test "
                        "identities never enter a composite; all: every identity)")
    p.add_argument("--parts", default="nose,eyes,mouth", help="comma-separated parts (default all)")
    p.add_argument("--blend", choices=BLENDS, default="laplacian", help="laplacian (seamless, default) or affine (the fitted part alone, Table 4.7's ablation)")
    p.add_argument("--fit", choices=FITS, default="affine", help="transform of the part's ring onto the graft site: affine (default) or similarity")
    p.add_argument("--sequential", action="store_true",
                   help="also the parts networks' targets (all three parts): template nose, then "
                        "eyes, then mouth")
    add_seed(p, "seed of the random pairs (default 0)")
    add_overwrite(p, "OUT if facefactor wrote it")

    s = add_command(sub, "sdf", _sdf, "SDF samples (surface + normals, near, uniform) of every mesh")
    s.add_argument("store", type=Path, help="store of meshes to sample")
    s.add_argument("out", type=Path, help="directory to create, e.g. STORE.sdf")
    s.add_argument("--surface", type=_nonneg_int, default=50_000, help="surface points per mesh (50000)")
    s.add_argument("--near", type=_nonneg_int, default=10_000, help="near-surface points per mesh (10000)")
    s.add_argument("--uniform", type=_nonneg_int, default=5_000, help="points uniform in the ball (5000)")
    s.add_argument("--near-sigma", type=_positive_float, nargs="+", default=[1.0, 5.0], metavar="MM",
                   help="noise scales of the near points (default 1 5)")
    s.add_argument("--sign", choices=SIGN_METHODS, default="winding", help="inside/outside by the fast winding number (default) or the pseudo-normal")
    s.add_argument("--workers", type=_positive_int, default=1, help="processes (default 1)")
    s.add_argument("--max", type=_positive_int, default=None, help="only the first N meshes")
    add_seed(s, "seed of the samples (sample i uses [seed, i]; default 0)")
    add_quiet(s, "no progress lines")
    add_overwrite(s, "OUT if facefactor wrote it")
