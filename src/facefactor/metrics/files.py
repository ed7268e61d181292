"""Reconstruction metrics between two dataset stores or two mesh folders (``facefactor metrics``).

PRED and GT are either two dataset stores (samples matched by index; their identity and
expression labels must agree) or two folders of mesh files (.obj .ply .off .wrl, searched
recursively) matched by relative path without the suffix. Pairs with the same vertex count are
corresponded: E_avd and E_sed (and per-region values with ``--regions``). When every pair has
different vertex counts (different topologies, e.g. an implicit model's output), or with
``--surface``, the symmetric Chamfer distance and F-scores over surface samples are computed.
A mix of corresponded and uncorresponded pairs is an error (name the intent with ``--surface``).

``compute_metrics`` returns the summaries and the per-sample values (schema
``facefactor.metrics/1``); ``format_table`` prints them as a markdown table (mean, median, std, n
over samples).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

__all__ = ["SCHEMA", "compute_metrics", "format_table"]

SCHEMA = "facefactor.metrics/1"
_CHUNK = 64  # samples per vectorised block (store mode)
_SHOW = 5  # names listed in an error message


@dataclass(frozen=True)
class _Request:
    """What to compare and how (the arguments of :func:`compute_metrics`)."""

    pred: str
    gt: str
    surface: bool
    regions: bool
    region_labels: Path | None
    region_names: str | None
    samples: int
    region_samples: int | None
    tau: list[float]
    seed: int


# ----------------------------------------------------------------------------------------------
# Inputs
# ----------------------------------------------------------------------------------------------


@dataclass
class _Group:
    """Pairs of one topology each side: names (B,), pred (B, Vp, 3), gt (B, Vg, 3)."""

    names: list[str]
    first: int  # index of the first pair in the whole set
    pred: np.ndarray
    pred_faces: np.ndarray
    gt: np.ndarray
    gt_faces: np.ndarray


@dataclass
class _Inputs:
    kind: str
    names: list[str]
    corresponded: bool
    groups: Any  # callable -> Iterator[_Group]
    regions: np.ndarray | None
    region_names: list[str] | None
    num_vertices: int  # of the (first) ground-truth mesh


def _is_store(path: Path) -> bool:
    return path.is_dir() and (path / "meta.json").is_file()


def _listing(names: list[str]) -> str:
    more = f" and {len(names) - _SHOW} more" if len(names) > _SHOW else ""
    return ", ".join(names[:_SHOW]) + more


def _store_inputs(pred_path: Path, gt_path: Path) -> _Inputs:
    from facefactor.data import Store

    pred, gt = Store.open(pred_path), Store.open(gt_path)
    if len(pred) != len(gt):
        raise ValueError(f"{pred_path} has {len(pred)} samples but {gt_path} has {len(gt)}; "
                         "stores are matched sample by sample")
    ps, gs = pred.samples, gt.samples
    for column in ("identity", "expression"):
        a, b = np.asarray(getattr(ps, column)), np.asarray(getattr(gs, column))
        bad = np.flatnonzero(a != b)
        if bad.size:
            i = int(bad[0])
            raise ValueError(f"sample {i}: {column} {a[i]!r} in {pred_path} but {b[i]!r} in {gt_path} "
                             f"({bad.size} samples differ); the stores do not hold the same samples")
    names = [f"{i}:{ps.identity[i]}/{ps.expression[i]}" for i in range(len(gt))]
    corresponded = pred.num_vertices == gt.num_vertices

    def groups() -> Iterator[_Group]:
        for s in range(0, len(gt), _CHUNK):
            e = min(s + _CHUNK, len(gt))
            yield _Group(names[s:e], s, np.asarray(pred.vertices[s:e], dtype=np.float64),
                         np.asarray(pred.faces), np.asarray(gt.vertices[s:e], dtype=np.float64),
                         np.asarray(gt.faces))

    regions = None if gt.regions is None else np.asarray(gt.regions)
    return _Inputs("store", names, corresponded, groups, regions, gt.region_names, gt.num_vertices)


def _mesh_files(root: Path) -> dict[str, Path]:
    from facefactor.io import READ_SUFFIXES

    suffixes = {s.lower() for s in READ_SUFFIXES}
    found: dict[str, Path] = {}
    for path in sorted(root.rglob("*")):
        if path.is_file() and path.suffix.lower() in suffixes:
            key = path.relative_to(root).with_suffix("").as_posix()
            if key in found:
                raise ValueError(f"{root}: {found[key].name} and {path.name} both match sample {key!r}")
            found[key] = path
    if not found:
        raise ValueError(f"{root}: no mesh files ({', '.join(sorted(suffixes))}) found")
    return found


def _folder_inputs(pred_path: Path, gt_path: Path, surface: bool) -> _Inputs:
    from facefactor.io import read_mesh

    pf, gf = _mesh_files(pred_path), _mesh_files(gt_path)
    only_gt = sorted(set(gf) - set(pf))
    only_pred = sorted(set(pf) - set(gf))
    if only_gt or only_pred:
        parts = []
        if only_gt:
            parts.append(f"{len(only_gt)} in {gt_path} without a prediction ({_listing(only_gt)})")
        if only_pred:
            parts.append(f"{len(only_pred)} in {pred_path} without a ground truth ({_listing(only_pred)})")
        raise ValueError("unmatched samples: " + "; ".join(parts))
    names = sorted(gf)
    meshes = [(read_mesh(pf[n]), read_mesh(gf[n])) for n in names]
    same = [p.n_vertices == g.n_vertices for p, g in meshes]
    if all(same):
        corresponded = True
    elif not any(same) or surface:
        corresponded = False
    else:
        bad = [f"{n} ({p.n_vertices} vs {g.n_vertices} vertices)"
               for n, (p, g), s in zip(names, meshes, same) if not s]
        raise ValueError(f"vertex counts differ for {len(bad)} of {len(names)} samples: {_listing(bad)}; "
                         "per-vertex metrics need corresponded meshes (use --surface to compare "
                         "surfaces only)")

    def groups() -> Iterator[_Group]:
        for i, (n, (p, g)) in enumerate(zip(names, meshes)):
            yield _Group([n], i, p.vertices[None], p.faces, g.vertices[None], g.faces)

    return _Inputs("folder", names, corresponded, groups, None, None, meshes[0][1].n_vertices)


def _region_labels(args: _Request, inputs: _Inputs, num_vertices: int
                   ) -> tuple[np.ndarray, list[str]] | None:
    if args.region_labels is not None:
        if not args.region_names:
            raise ValueError("--region-labels needs --region-names")
        labels = np.load(args.region_labels, allow_pickle=False)
        names = [s.strip() for s in args.region_names.split(",")]
    elif args.regions:
        if inputs.regions is None:
            where = args.gt if inputs.kind == "store" else "a mesh folder"
            hint = " (give --region-labels and --region-names)" if inputs.kind == "folder" else ""
            raise ValueError(f"--regions: {where} has no region labels{hint}")
        labels, names = inputs.regions, list(inputs.region_names or [])
    else:
        return None
    if not inputs.corresponded:
        raise ValueError("--regions needs corresponded meshes (the same vertex count in PRED and GT)")
    from facefactor.metrics.regional import check_regions

    lab, names_t = check_regions(labels, names, num_vertices)
    return lab, list(names_t)


# ----------------------------------------------------------------------------------------------
# Computation
# ----------------------------------------------------------------------------------------------


def _tau_key(tau: float) -> str:
    return f"F@{tau:g}mm"


def compute_metrics(pred: str | Path, gt: str | Path, *, surface: bool = False, regions: bool = False,
                    region_labels: str | Path | None = None, region_names: str | None = None,
                    samples: int | None = None, region_samples: int | None = None,
                    taus: Any = None, seed: int = 0) -> dict[str, Any]:
    """Metrics of PRED against GT (see the module docstring); returns the JSON document.

    Args mirror ``facefactor metrics`` (``region_names`` comma-separated; ``samples`` and ``taus``
    None: the surface defaults).
    """
    from facefactor.metrics.surface import DEFAULT_SURFACE_SAMPLES, DEFAULT_TAUS

    args = _Request(pred=str(pred), gt=str(gt), surface=surface, regions=regions,
                    region_labels=None if region_labels is None else Path(region_labels),
                    region_names=region_names,
                    samples=DEFAULT_SURFACE_SAMPLES if samples is None else samples,
                    region_samples=region_samples,
                    tau=list(DEFAULT_TAUS) if taus is None else list(taus), seed=seed)
    return _compute(args)


def _compute(args: _Request) -> dict[str, Any]:
    from facefactor.geometry.topology import edges as topology_edges
    from facefactor.metrics import (
        DEFAULT_REGION_SAMPLES,
        edge_difference_deviation,
        per_vertex_error,
        regional_mean,
        regional_surface_metrics,
        summarize,
        surface_metrics,
    )

    pred_path, gt_path = Path(args.pred), Path(args.gt)
    for p in (pred_path, gt_path):
        if not p.exists():
            raise FileNotFoundError(f"{p}: no such store or folder")
        if not p.is_dir():
            raise ValueError(f"{p}: expected a dataset store or a folder of mesh files")
    kinds = (_is_store(pred_path), _is_store(gt_path))
    if kinds[0] != kinds[1]:
        which = (pred_path, gt_path) if kinds[0] else (gt_path, pred_path)
        raise ValueError(f"{which[0]} is a dataset store but {which[1]} is not; compare two stores or "
                         "two folders of meshes")
    inputs = (_store_inputs(pred_path, gt_path) if kinds[0]
              else _folder_inputs(pred_path, gt_path, args.surface))
    taus = [float(t) for t in args.tau]
    do_surface = args.surface or not inputs.corresponded
    region_samples = args.region_samples or DEFAULT_REGION_SAMPLES

    per_sample: list[dict[str, Any]] = []
    region_spec = _region_labels(args, inputs, inputs.num_vertices)
    edge_cache: dict[bytes, np.ndarray] = {}
    for group in inputs.groups():
        try:
            rows = [{"name": n} for n in group.names]
            if inputs.corresponded:
                key = group.gt_faces.tobytes()
                if key not in edge_cache:
                    edge_cache = {key: topology_edges(group.gt_faces)}
                e = edge_cache[key]
                err = per_vertex_error(group.pred, group.gt)  # (B, V)
                sigma, has = edge_difference_deviation(group.pred, group.gt, edges=e)
                avd = err.mean(axis=1)
                if not has.any():
                    raise ValueError("the ground-truth mesh has no edges")
                sed = sigma[:, has].mean(axis=1)
                for r, a, s in zip(rows, avd, sed):
                    r["E_avd"], r["E_sed"] = float(a), float(s)
                if region_spec:
                    lab, names = region_spec
                    ra = regional_mean(err, lab, names)
                    rs = regional_mean(sigma, lab, names, mask=has)
                    for k, r in enumerate(rows):
                        r["regions"] = {n: {"E_avd": float(ra[n][k]), "E_sed": float(rs[n][k])}
                                        for n in names}
            if do_surface:
                res = surface_metrics(group.pred, group.pred_faces, group.gt, group.gt_faces,
                                      n=args.samples, taus=taus, seed=args.seed, first_index=group.first)
                for k, r in enumerate(rows):
                    r["SCD"] = float(res.scd[k])
                    for t, f in zip(taus, res.fscore[k]):
                        r[_tau_key(t)] = float(f)
                if inputs.corresponded and region_spec:
                    lab, names = region_spec
                    rr = regional_surface_metrics(group.pred, group.pred_faces, lab, group.gt, group.gt_faces,
                                                  lab, names, n=region_samples, taus=taus, seed=args.seed,
                                                  first_index=group.first)
                    for k, r in enumerate(rows):
                        for n in names:
                            r["regions"][n]["SCD"] = float(rr[n].scd[k])
                            for t, f in zip(taus, rr[n].fscore[k]):
                                r["regions"][n][_tau_key(t)] = float(f)
        except ValueError as err:
            where = (group.names[0] if len(group.names) == 1
                     else f"samples {group.first}..{group.first + len(group.names) - 1}")
            raise ValueError(f"{where}: {err}") from None
        per_sample.extend(rows)

    metric_keys = [k for k in ("E_avd", "E_sed") if inputs.corresponded]
    if do_surface:
        metric_keys += ["SCD"] + [_tau_key(t) for t in taus]
    doc: dict[str, Any] = {
        "schema": SCHEMA,
        "pred": str(pred_path),
        "gt": str(gt_path),
        "kind": inputs.kind,
        "num_samples": len(per_sample),
        "corresponded": inputs.corresponded,
        "units": {"E_avd": "mm", "E_sed": "1 (relative)", "SCD": "mm", "F": "share in [0, 1]"},
        "surface": ({"samples": args.samples, "region_samples": region_samples, "taus": taus,
                     "seed": args.seed} if do_surface else None),
        "metrics": {k: summarize([r[k] for r in per_sample]) for k in metric_keys},
    }
    if region_spec:
        _, names = region_spec
        doc["regions"] = {n: {k: summarize([r["regions"][n][k] for r in per_sample]) for k in metric_keys}
                          for n in names}
    doc["samples"] = per_sample
    return doc


# ----------------------------------------------------------------------------------------------
# Output
# ----------------------------------------------------------------------------------------------


def _fmt(x: float) -> str:
    return f"{x:.4g}" if abs(x) < 1e4 else f"{x:.4e}"


def format_table(doc: dict[str, Any]) -> str:
    """The markdown table of a metrics document: one row per metric (and region)."""
    lines = ["| metric | region | mean | median | std | n |", "|---|---|---:|---:|---:|---:|"]
    units = {"E_avd": " (mm)", "SCD": " (mm)"}

    def add(key: str, region: str, s: dict[str, Any]) -> None:
        lines.append(f"| {key}{units.get(key, '')} | {region} | {_fmt(s['mean'])} | {_fmt(s['median'])} | "
                     f"{_fmt(s['std'])} | {s['n']} |")

    for key, s in doc["metrics"].items():
        add(key, "all", s)
    for region, metrics in (doc.get("regions") or {}).items():
        for key, s in metrics.items():
            add(key, region, s)
    return "\n".join(lines)
