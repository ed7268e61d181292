"""``facefactor data ...``: import datasets into stores, summarise stores, export them as meshes.

Subcommands here: ``import LAYOUT SRC OUT``, ``info STORE [--json]``, ``export STORE OUT``.

Adding more ``data`` subcommands from other modules (e.g. ``facefactor data generate``), either:

- create a module ``facefactor/cli/data_<topic>.py`` defining ``register_data(subparsers)``, which
  receives the ``data`` group's subparsers and adds its own parsers (each with
  :func:`facefactor.cli._command.add_command`); :func:`register` imports every ``facefactor.cli.data_*``
  module it finds, in name order, so nothing here needs editing; or
- call :func:`add_data_command` ``(name, configure, run, help=...)`` before the parser is built:
  ``configure(parser)`` adds the arguments, ``run(args) -> int | None`` does the work.
"""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import re
import sys
import time
from dataclasses import dataclass
from typing import Any, Callable

from facefactor.cli._command import add_command, add_overwrite, add_quiet

__all__ = ["register", "add_data_command", "parse_indices", "store_summary"]


@dataclass(frozen=True)
class _Command:
    name: str
    configure: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int | None]
    help: str


_EXTRA_COMMANDS: list[_Command] = []


def add_data_command(name: str, configure: Callable[[argparse.ArgumentParser], None],
                     run: Callable[[argparse.Namespace], int | None], *, help: str = "") -> None:
    """Add ``facefactor data NAME`` (takes effect for parsers built afterwards).

    Args:
        name: the subcommand name.
        configure: adds the subcommand's arguments to its parser.
        run: called with the parsed arguments; returns the exit code (None for 0).
        help: one line for ``facefactor data --help``.

    Raises:
        ValueError: ``name`` is already taken.
    """
    taken = {c.name for c in _EXTRA_COMMANDS} | {"import", "info", "export"}
    if name in taken:
        raise ValueError(f"facefactor data {name} already exists")
    _EXTRA_COMMANDS.append(_Command(name, configure, run, help))


# ----------------------------------------------------------------------------------------------
# import
# ----------------------------------------------------------------------------------------------


def _configure_import(p: argparse.ArgumentParser) -> None:
    from facefactor.data.importers import LAYOUTS, UNITS

    p.add_argument("layout", metavar="LAYOUT", choices=LAYOUTS, help=f"one of: {', '.join(LAYOUTS)}")
    p.add_argument("src", metavar="SRC", help="the dataset folder (the CSV file for manifest)")
    p.add_argument("out", metavar="OUT", help="the store directory to create")
    p.add_argument("--units", choices=tuple(UNITS), default="mm", help="unit of the mesh files (default mm)")
    p.add_argument("--align", action="store_true",
                   help="rigidly align every mesh to the first neutral mesh (Procrustes, no scaling)")
    p.add_argument("--align-template", metavar="MESH", default=None,
                   help="rigidly align every mesh to this mesh instead (same vertex count and units)")
    p.add_argument("--workers", type=int, default=1, metavar="N",
                   help="processes reading meshes (default 1; 0 = one per CPU)")
    p.add_argument("--skip-mismatched", action="store_true",
                   help="leave out meshes whose topology differs from the first instead of failing")
    add_overwrite(p, "an existing store at OUT")
    p.add_argument("--name", default=None, help="the store's name (default: OUT's folder name)")
    p.add_argument("--neutral-expression", default="neutral", metavar="LABEL",
                   help="manifest: expression label of neutral samples (default 'neutral')")
    add_quiet(p)


def _run_import(args: argparse.Namespace) -> int:
    from facefactor.data.importers import import_dataset

    start = time.monotonic()
    store = import_dataset(args.layout, args.src, args.out, units=args.units, align=args.align,
                           align_template=args.align_template, workers=args.workers,
                           skip_mismatched=args.skip_mismatched, overwrite=args.overwrite, name=args.name,
                           neutral_expression=args.neutral_expression, progress=not args.quiet)
    print(f"imported {len(store)} meshes (V={store.num_vertices}, F={store.num_faces}, "
          f"{len(store.identities())} identities, {len(store.expressions())} expressions) into {store.path} "
          f"in {time.monotonic() - start:.1f} s")
    return 0


# ----------------------------------------------------------------------------------------------
# info
# ----------------------------------------------------------------------------------------------


def store_summary(store: Any) -> dict[str, Any]:
    """The facts ``facefactor data info --json`` prints about an opened store."""
    lo, hi = store.bounding_box()
    bad = store.nonfinite_samples()
    s = store.samples
    counts: dict[str, int] = {}
    for e in s.expression.tolist():
        counts[e] = counts.get(e, 0) + 1
    splits = {}
    for name in store.splits:
        split = store.split(name)
        splits[name] = {part: int(len(idx)) for part, idx in split.parts().items()}
    return {
        "path": str(store.path),
        "name": store.name,
        "format_version": store.meta["format_version"],
        "units": store.meta.get("units", "mm"),
        "num_samples": len(store),
        "num_identities": len(store.identities()),
        "num_expressions": len(store.expressions()),
        "num_neutral": int(s.is_neutral.sum()),
        "num_vertices": store.num_vertices,
        "num_faces": store.num_faces,
        "identities": store.identities(),
        "expressions": store.expressions(),
        "expression_counts": counts,
        "bounding_box_mm": {"min": lo.tolist(), "max": hi.tolist(), "size": (hi - lo).tolist()},
        "non_finite": {"num_samples": len(bad), "samples": [{"index": i, "identity": s.identity[i],
                                                             "expression": s.expression[i], "first_vertex": v}
                                                            for i, v in list(bad.items())[:100]]},
        "splits": splits,
        "labels": {name: store.label_columns(name) for name in store.label_names},
        "num_landmarks": None if store.landmarks is None else int(len(store.landmarks)),
        "region_names": store.region_names,
        "provenance": store.meta.get("provenance", {}),
    }


def _provenance_line(prov: dict[str, Any]) -> str:
    """One line on where a store came from: its importer and source, or its generator's config."""
    created = prov.get("created", "unknown time")
    gen = prov.get("generator")
    if isinstance(gen, dict):
        cfg = gen.get("config") or {}
        keys = ("preset", "source", "ids", "seed", "region", "decimate", "resolution")
        shown = ", ".join(f"{k} {cfg[k]}" for k in keys if cfg.get(k) is not None)
        return f"generated by {gen.get('module', 'an unnamed generator')} ({shown}), created {created}"
    parts = [f"importer {prov['importer']}" if prov.get("importer") else None,
             f"source {prov['source']}" if prov.get("source") else None]
    parts = [p for p in parts if p] or ["origin not recorded"]
    return ", ".join(parts) + f", created {created}"


def _short_list(items: list[str], limit: int = 12) -> str:
    text = ", ".join(items[:limit])
    return text + (f", ... ({len(items)} in all)" if len(items) > limit else "")


def _configure_info(p: argparse.ArgumentParser) -> None:
    p.add_argument("store", metavar="STORE", help="a store directory")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")


def _run_info(args: argparse.Namespace) -> int:
    from facefactor.data.store import Store

    info = store_summary(Store.open(args.store))
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    box = info["bounding_box_mm"]
    fmt = lambda v: "[" + ", ".join(f"{x:.2f}" for x in v) + "]"  # noqa: E731
    lines = [
        f"store        {info['path']} (name {info['name']!r}, format {info['format_version']}, {info['units']})",
        f"samples      {info['num_samples']} ({info['num_neutral']} neutral)",
        f"topology     {info['num_vertices']} vertices, {info['num_faces']} faces",
        f"bbox (mm)    min {fmt(box['min'])}  max {fmt(box['max'])}  size {fmt(box['size'])}"
        + ("  (of the finite vertices)" if info["non_finite"]["num_samples"] else ""),
        f"identities   {info['num_identities']}: {_short_list(info['identities'])}",
        f"expressions  {info['num_expressions']}: {_short_list(info['expressions'])}",
    ]
    if info["non_finite"]["num_samples"]:
        shown = [f"sample {d['index']} ({d['identity']}/{d['expression']}) at vertex {d['first_vertex']}"
                 for d in info["non_finite"]["samples"][:5]]
        more = info["non_finite"]["num_samples"] - len(shown)
        lines.append(f"DAMAGED      {info['non_finite']['num_samples']} sample(s) with non-finite vertices "
                     f"(NaN or inf): {', '.join(shown)}" + (f", and {more} more" if more else ""))
    if info["splits"]:
        parts = [f"{n} (" + ", ".join(f"{k} {v}" for k, v in p.items()) + ")" for n, p in info["splits"].items()]
        lines.append(f"splits       {len(parts)}: {_short_list(parts, 6)}")
    if info["labels"]:
        lines.append("labels       " + ", ".join(f"{n} ({len(c)} columns)" for n, c in info["labels"].items()))
    if info["num_landmarks"] is not None:
        lines.append(f"landmarks    {info['num_landmarks']}")
    if info["region_names"]:
        lines.append(f"regions      {', '.join(info['region_names'])}")
    prov = info["provenance"]
    if prov:
        lines.append(f"provenance   {_provenance_line(prov)}")
    print("\n".join(lines))
    return 0


# ----------------------------------------------------------------------------------------------
# export
# ----------------------------------------------------------------------------------------------


def parse_indices(tokens: list[str]) -> list[int]:
    """Sample indices from tokens like ``3``, ``5-9`` (inclusive) or ``0,2,7-8``.

    Raises:
        ValueError: a token that is not a non-negative integer or an ``a-b`` range with a <= b.
    """
    out: list[int] = []
    for token in tokens:
        for part in filter(None, (p.strip() for p in token.split(","))):
            m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
            if not m:
                raise ValueError(f"--indices: {part!r} is not an index or an inclusive range a-b")
            a = int(m.group(1))
            b = int(m.group(2)) if m.group(2) is not None else a
            if b < a:
                raise ValueError(f"--indices: range {part!r} is empty")
            out.extend(range(a, b + 1))
    return out


def _configure_export(p: argparse.ArgumentParser) -> None:
    from facefactor.data import EXPORT_LAYOUTS

    p.add_argument("store", metavar="STORE", help="a store directory")
    p.add_argument("out", metavar="OUT", help="the folder to create")
    p.add_argument("--format", choices=("obj", "ply"), default="obj", help="mesh file format (default obj)")
    p.add_argument("--layout", choices=EXPORT_LAYOUTS, default="flat", help="folder layout (default flat)")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--indices", nargs="+", metavar="I", default=None,
                       help="sample indices to export, e.g. 0 3 10-19 (default: all)")
    which.add_argument("--split", metavar="NAME:PART", default=None,
                       help="export one part of a stored split, e.g. coma_interpolation:test")
    add_overwrite(p, "an existing export at OUT")


def _run_export(args: argparse.Namespace) -> int:
    from facefactor.data import Store, export_store

    store = Store.open(args.store)
    indices = None
    if args.indices is not None:
        indices = parse_indices(args.indices)
    elif args.split is not None:
        name, _, part = args.split.partition(":")
        parts = store.split(name).parts()
        part = part or "test"
        if part not in parts:
            raise ValueError(f"split {name!r} has no part {part!r} (it has: {', '.join(parts)})")
        indices = parts[part]
    out = export_store(store, args.out, format=args.format, layout=args.layout, indices=indices,
                       overwrite=args.overwrite)
    count = len(store) if indices is None else len(indices)
    print(f"exported {count} meshes ({args.format}, {args.layout} layout) to {out}")
    return 0


# ----------------------------------------------------------------------------------------------
# registration
# ----------------------------------------------------------------------------------------------

_BUILTIN = (
    _Command("import", _configure_import, _run_import, "import a dataset folder into a new store"),
    _Command("info", _configure_info, _run_info, "summarise a store (counts, labels, bounding box, splits)"),
    _Command("export", _configure_export, _run_export, "write a store's meshes out as OBJ or PLY files"),
)


def _discovered_modules() -> list[str]:
    import facefactor.cli as cli

    return sorted(f"facefactor.cli.{m.name}" for m in pkgutil.iter_modules(cli.__path__)
                  if m.name.startswith("data_"))


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``data`` command group (import, info, export and any extensions) to ``subparsers``."""
    data = subparsers.add_parser("data", help="dataset stores: import, info, export",
                                 description="Dataset stores: import public datasets, summarise, export.")

    def _usage(_: argparse.Namespace) -> int:
        data.print_help(sys.stderr)
        return 2

    data.set_defaults(func=_usage)
    sub = data.add_subparsers(dest="data_command", metavar="SUBCOMMAND")
    for cmd in (*_BUILTIN, *_EXTRA_COMMANDS):
        cmd.configure(add_command(sub, cmd.name, cmd.run, cmd.help, description=cmd.help))
    for name in _discovered_modules():
        module = importlib.import_module(name)
        hook = getattr(module, "register_data", None)
        if hook is not None:
            hook(sub)
    # Name every subcommand (those of the data_* modules too) in both help texts.
    names = ", ".join(sub.choices)
    data.description = f"Dataset stores: {names}."
    for action in subparsers._choices_actions:
        if action.dest == "data":
            action.help = f"dataset stores: {names}"
