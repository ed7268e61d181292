"""A self-contained HTML report of one or more trained runs on a dataset store.

``write_report(runs, store, out)`` writes one HTML page (no external files: every image is a PNG
embedded as a base64 ``data:`` URI, the error curves an inline SVG) with

1. the runs and the store;
2. the metric table of the shared protocol (facefactor.metrics.protocol), runs side by side, the
   numbers formatted as ``facefactor eval`` prints them. Each run is evaluated on the test part of
   the split, unless ``RUN/eval.json`` exists and was computed on this store, split and test set;
3. CoMA-style cumulative error curves (share of vertices under x mm), one line per run;
4. the best, median and worst test reconstruction of each run (by E_avd), with per-vertex error
   heatmaps on one colour scale across runs and a colour bar (Gu, Figs. 3.6-3.11);
5. for models with the "disentangle" capability: the decomposition of test faces into identity
   and expression meshes (Jiang et al. 2019, Fig. 3), interpolation strips between two test faces
   along identity and along expression in steps of 0.25 (Fig. 4), and an expression-transfer grid,
   rows identities and columns expressions (Fig. 5), and a t-SNE figure of the test samples'
   identity and expression codes (:func:`facefactor.viz.tsne.tsne`), each coloured by identity
   label and by expression label, with the silhouette score of each colouring on the codes
   themselves (:func:`facefactor.metrics.clusters.silhouette_score`): a disentangled model's
   identity codes cluster by identity and not by expression, and its expression codes the other
   way round (Taherkhani et al. 2023, Fig. 3). Models without it get a one-line note.

Under each figure stands the command that reproduces it. Rendering is the numpy software
rasteriser of facefactor.viz.render: headless, CPU only.
"""

from __future__ import annotations

import base64
import html
import json
import os
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from facefactor._atomic import atomic_path
from facefactor.viz.render import add_colorbar, encode_png, render_grid

__all__ = [
    "RunReport",
    "cumulative_curves_svg",
    "learning_curves",
    "line_chart_svg",
    "tsne_scatter_svg",
    "svg_data_uri",
    "png_data_uri",
    "metric_rows",
    "load_or_evaluate",
    "build_report",
    "write_report",
]

#: colours of the runs' curves (cycled)
_CURVE_COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf", "#8c564b", "#e377c2")
#: t of the interpolation strips (Jiang Fig. 4: steps of 0.25)
_STEPS = 5
#: at most this many test samples (evenly drawn, seeded) in the t-SNE figure: exact t-SNE is O(N^2)
TSNE_MAX_POINTS = 600
#: colours of labels in scatter plots: Tableau 10, then golden-ratio hues
_LABEL_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
                 "#bcbd22", "#17becf")


@dataclass
class RunReport:
    """One run of the report: where it is, its model and its evaluation document."""

    path: Path
    label: str
    model: Any
    doc: dict[str, Any]
    evaluated: bool = True  # False when the document was read from RUN/eval.json
    figures: list[str] = field(default_factory=list)


def png_data_uri(image: np.ndarray) -> str:
    """A ``data:image/png;base64,...`` URI of an (H, W, 3) uint8 image."""
    return "data:image/png;base64," + base64.b64encode(encode_png(image)).decode("ascii")


def _q(path: Any) -> str:
    return shlex.quote(os.fspath(path))


def _face(store: Any, index: int) -> str:
    """``STORE#index`` as a shell word (``#`` inside a word starts no comment)."""
    return f"{_q(store)}#{int(index)}"


# ---------------------------------------------------------------------------------------------
# Metrics


def metric_rows(docs: Sequence[dict[str, Any]], names: Sequence[str]) -> tuple[list[str], list[list[str]]]:
    """The rows of :func:`format_eval_table` transposed: one row per metric, one column per run.

    Returns:
        (header, rows): header ``["metric", *names]`` and rows ``[metric, value per run]``, the
        values formatted exactly as ``facefactor eval`` prints them.
    """
    from facefactor.metrics.protocol import format_eval_table

    lines = format_eval_table(list(docs), list(names)).splitlines()
    cells = [[c.strip() for c in line.strip().strip("|").split("|")] for line in lines]
    cols, body = cells[0], cells[2:]
    rows = [[cols[k]] + [r[k] for r in body] for k in range(1, len(cols))]
    return ["metric", *[r[0] for r in body]], rows


#: metric row name -> (unit, lower is better?) for the report's table
_METRIC_UNITS = {"E_avd mean": ("mm", True), "E_avd median": ("mm", True), "E_sed mean": ("mm", True),
                 "E_id mean": ("mm", True), "E_id median": ("mm", True), "E_exp mean": ("mm", True),
                 "E_exp median": ("mm", True), "E_dis": ("mm", True), "AVD_neu": ("mm", True),
                 "rank-1": ("%", False), "enc/s": ("meshes/s", False), "dec/s": ("meshes/s", False),
                 "DIV": ("mm", False), "DIV-ID": ("mm", False), "DIV-EXP": ("mm", False), "SP": ("mm", True)}


def metric_table_html(docs: Sequence[dict[str, Any]], names: Sequence[str]) -> str:
    """The metric table: one row per metric with its unit and direction, the best run's value bold.

    DIV (higher: more varied samples) and SP (lower: samples closer to the data) come from the
    documents' ``generation`` part where measured.
    """
    header, rows = metric_rows(docs, names)
    for label, key in (("DIV", "div"), ("DIV-ID", "div_id"), ("DIV-EXP", "div_exp"), ("SP", "sp")):
        vals = [d.get("generation", {}).get(key) for d in docs]
        rows.append([label] + ["n/a" if v is None else f"{float(v):.4f}" for v in vals])
    out = ["<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in ["metric", "unit", *header[1:]])
           + "</tr>"]
    for row in rows:
        unit, lower = _METRIC_UNITS.get(row[0], ("", True))
        nums = [_number(c) for c in row[1:]]
        valid = [v for v in nums if v is not None]
        best = (min(valid) if lower else max(valid)) if len(valid) > 1 else None
        arrow = "lower is better" if lower else "higher is better"
        cells = "".join(f"<td class=\"best\">{html.escape(c)}</td>" if best is not None and v == best
                        else f"<td>{html.escape(c)}</td>" for c, v in zip(row[1:], nums))
        out.append(f"<tr><td>{html.escape(row[0])}</td><td title=\"{arrow}\">{html.escape(unit)} "
                   f"{'&darr;' if lower else '&uarr;'}</td>{cells}</tr>")
    out.append("</table><p class=\"note\">&darr; lower is better, &uarr; higher is better; the best run of each "
               "row in bold.</p>")
    return "".join(out)


def _number(cell: str) -> float | None:
    try:
        return float(cell.rstrip("%"))
    except ValueError:
        return None


def training_section_html(run: Path) -> str:
    """A run's training: epochs, wall time, loss curves of every ``log.csv`` under the run (each
    numeric ``train/...`` and ``val/...`` column), and the resolved config."""
    import csv
    import json

    parts = []
    summary_path = run / "train_summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    if summary:
        parts.append(f"<p>trained on {summary.get('n_train_samples', '?')} samples (split "
                     f"<code>{html.escape(str(summary.get('split')))}</code>) in "
                     f"{float(summary.get('train_time_s', 0.0)):.1f} s</p>")
    for log in sorted(run.glob("**/log.csv")):
        with open(log, newline="") as fh:
            rows = list(csv.DictReader(fh))
        if not rows:
            continue
        cols = [c for c in rows[0] if c.startswith(("train/", "val/")) and c.endswith("loss")] or \
               [c for c in rows[0] if c.startswith(("train/", "val/"))][:4]
        epochs = [float(r["epoch"]) for r in rows]
        curves = []
        for c in cols:
            ys = [float(r[c]) if r.get(c) not in (None, "") else float("nan") for r in rows]
            curves.append((c, epochs, ys))
        wall = sum(float(r.get("time/epoch_s") or 0.0) for r in rows)
        stage = log.parent.relative_to(run).as_posix() if log.parent != run else "training"
        parts.append(f"<h4>{html.escape(stage)}: {len(rows)} epochs, {wall:.1f} s</h4>")
        if curves:
            parts.append(loss_curves_svg(curves))
    config_path = run / "config.json"
    if config_path.is_file():
        parts.append("<details><summary>resolved config</summary><pre>"
                     + html.escape(config_path.read_text()) + "</pre></details>")
    return "<section class=\"training\"><h3>Training</h3>" + "".join(parts) + "</section>"


def loss_curves_svg(curves: Sequence[tuple[str, Sequence[float], Sequence[float]]],
                    width: int = 420, height: int = 220) -> str:
    """An inline SVG of loss curves (label, epochs, values), each column scaled to its own range
    (curves of different losses differ by orders of magnitude): the y axis is "share of its range"
    and each legend entry gives the first and last value."""
    left, right, top, bottom = 12, 12, 12, 28
    pw, ph = width - left - right, height - top - bottom
    xs_all = [x for _, xs, _ in curves for x in xs]
    x0, x1 = min(xs_all), max(xs_all)
    out = [f'<svg class="loss" xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height + 16 * len(curves)}" '
           f'font-family="sans-serif" font-size="11"><rect x="{left}" y="{top}" width="{pw}" height="{ph}" '
           'fill="none" stroke="#888"/>',
           f'<text x="{left + pw / 2}" y="{top + ph + 18}" text-anchor="middle">epoch {x0:g} to {x1:g}</text>']
    for i, (label, xs, ys) in enumerate(curves):
        y = np.asarray(ys, dtype=float)
        ok = np.isfinite(y)
        if not ok.any():
            continue
        lo, hi = float(y[ok].min()), float(y[ok].max())
        span = hi - lo or 1.0
        color = _CURVE_COLORS[i % len(_CURVE_COLORS)]
        pts = " ".join(f"{left + pw * ((x - x0) / ((x1 - x0) or 1.0)):.1f},{top + ph * (1 - (v - lo) / span):.1f}"
                       for x, v, good in zip(xs, y, ok) if good)
        out.append(f'<polyline fill="none" stroke="{color}" stroke-width="2" points="{pts}"/>')
        first, last = y[ok][0], y[ok][-1]
        ly = height + 12 + 16 * i - 4
        out.append(f'<text x="{left}" y="{ly}" fill="{color}">{html.escape(label)}: {first:.4g} &rarr; {last:.4g} '
                   f'(range {lo:.4g} to {hi:.4g})</text>')
    out.append("</svg>")
    return "".join(out)


def _doc_matches(doc: dict[str, Any], store: Any, split: str, test: np.ndarray) -> bool:
    from facefactor.metrics.protocol import EVAL_SCHEMA

    try:
        same_store = Path(doc["store"]).resolve() == Path(store.path).resolve()
        return (doc.get("schema") == EVAL_SCHEMA and same_store and doc.get("split") == split
                and doc.get("part") == "test" and doc.get("num_vertices") == store.num_vertices
                and np.array_equal(np.asarray(doc["reconstruction"]["per_sample"]["index"]), test))
    except (KeyError, TypeError, ValueError):
        return False


def load_or_evaluate(run: str | os.PathLike, model: Any, store: Any, split: str | None = None,
                     seed: int = 0) -> tuple[dict[str, Any], bool]:
    """The evaluation document of ``run`` on the test part of ``store``'s split ``split``.

    Reads ``RUN/eval.json`` when it holds the ``facefactor.eval/1`` document of this store, split
    and test samples (and is newer than the model file); else evaluates the model (without the
    generation metrics, which the report does not show).

    Returns:
        (doc, evaluated): evaluated is False when the document was read from the file.
    """
    from facefactor.metrics.protocol import evaluate

    path = Path(run) / "eval.json"
    split, test = store.resolve(split, "test")
    if path.is_file():
        try:
            doc = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            doc = None
        model_file = Path(run) / "model.safetensors"
        fresh = not model_file.exists() or path.stat().st_mtime >= model_file.stat().st_mtime
        if isinstance(doc, dict) and fresh and _doc_matches(doc, store, split, test):
            return doc, False
    return evaluate(model, store, split=split, part="test", generation=False, seed=seed), True


# ---------------------------------------------------------------------------------------------
# Figures


def cumulative_curves_svg(curves: Sequence[tuple[str, Sequence[float], Sequence[float]]],
                          width: int = 480, height: int = 300) -> str:
    """An inline SVG of cumulative error curves: share of vertices (%) under x mm, one line each.

    Args:
        curves: (label, thresholds_mm, share in [0, 1]) per line.
        width, height: size of the SVG in pixels.

    Returns:
        The ``<svg>`` element as text.

    Raises:
        ValueError: no curve, or thresholds and shares of different lengths.
    """
    if not curves:
        raise ValueError("cumulative_curves_svg: no curve to draw")
    left, right, top, bottom = 48, 12, 12, 40
    pw, ph = width - left - right, height - top - bottom
    xmax = _curve_span(curves)

    def px(x: float) -> float:
        return left + pw * x / xmax

    def py(y: float) -> float:
        return top + ph * (1.0 - y)

    out = [f'<svg class="curve" xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
           f'viewBox="0 0 {width} {height}" font-family="sans-serif" font-size="11">',
           f'<rect x="{left}" y="{top}" width="{pw}" height="{ph}" fill="none" stroke="#888"/>']
    for k in range(6):  # y grid: 0..100 %
        y = k / 5
        out.append(f'<line x1="{left}" y1="{py(y):.1f}" x2="{left + pw}" y2="{py(y):.1f}" stroke="#ddd"/>'
                   f'<text x="{left - 4}" y="{py(y) + 4:.1f}" text-anchor="end">{100 * y:.0f}%</text>')
    step = _tick_step(xmax)
    for k in range(int(np.floor(xmax / step + 1e-9)) + 1):
        x = k * step
        out.append(f'<line x1="{px(x):.1f}" y1="{top}" x2="{px(x):.1f}" y2="{top + ph}" stroke="#eee"/>'
                   f'<text x="{px(x):.1f}" y="{top + ph + 14}" text-anchor="middle">{x:g}</text>')
    out.append(f'<text x="{left + pw / 2}" y="{height - 6}" text-anchor="middle">error (mm)</text>')
    for i, (label, thr, share) in enumerate(curves):
        thr, share = np.asarray(thr, dtype=float), np.asarray(share, dtype=float)
        if thr.shape != share.shape:
            raise ValueError(f"cumulative_curves_svg: {label}: {thr.size} thresholds but {share.size} shares")
        color = _CURVE_COLORS[i % len(_CURVE_COLORS)]
        keep = thr <= xmax * (1 + 1e-9)
        pts = " ".join(f"{px(x):.1f},{py(y):.1f}" for x, y in zip(thr[keep], share[keep]))
        out.append(f'<polyline fill="none" stroke="{color}" stroke-width="2" points="{pts}"/>')
        ly = top + ph - 12 - 16 * (len(curves) - 1 - i)
        out.append(f'<line x1="{left + pw - 150}" y1="{ly}" x2="{left + pw - 130}" y2="{ly}" stroke="{color}" '
                   f'stroke-width="2"/><text x="{left + pw - 125}" y="{ly + 4}">{html.escape(label)}</text>')
    out.append("</svg>")
    return "".join(out)


def line_chart_svg(series: Sequence[tuple[str, Sequence[float], Sequence[float]]], *, xlabel: str, ylabel: str,
                   width: int = 480, height: int = 300, dashed: Sequence[bool] | None = None) -> str:
    """An inline SVG line chart, one polyline per series (label, xs, ys); NaNs are skipped.

    Raises:
        ValueError: no series with a finite point, or xs and ys of different lengths.
    """
    pts_all = []
    for label, xs, ys in series:
        xs, ys = np.asarray(xs, dtype=float), np.asarray(ys, dtype=float)
        if xs.shape != ys.shape:
            raise ValueError(f"line_chart_svg: {label}: {xs.size} x values but {ys.size} y values")
        ok = np.isfinite(xs) & np.isfinite(ys)
        pts_all.append((label, xs[ok], ys[ok]))
    if not any(x.size for _, x, _ in pts_all):
        raise ValueError("line_chart_svg: no finite point to draw")
    left, right, top, bottom = 52, 12, 12, 40
    pw, ph = width - left - right, height - top - bottom
    x0 = min(float(x.min()) for _, x, _ in pts_all if x.size)
    x1 = max(float(x.max()) for _, x, _ in pts_all if x.size)
    y1 = max(float(y.max()) for _, _, y in pts_all if y.size) * 1.05 or 1.0
    x1 = x1 if x1 > x0 else x0 + 1.0

    def px(x: float) -> float:
        return left + pw * (x - x0) / (x1 - x0)

    def py(y: float) -> float:
        return top + ph * (1.0 - y / y1)

    out = [f'<svg class="curve" xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
           f'viewBox="0 0 {width} {height}" font-family="sans-serif" font-size="11">',
           f'<rect x="{left}" y="{top}" width="{pw}" height="{ph}" fill="none" stroke="#888"/>']
    for k in range(6):
        y = y1 * k / 5
        out.append(f'<line x1="{left}" y1="{py(y):.1f}" x2="{left + pw}" y2="{py(y):.1f}" stroke="#ddd"/>'
                   f'<text x="{left - 4}" y="{py(y) + 4:.1f}" text-anchor="end">{y:.2g}</text>')
    for k in range(5):
        x = x0 + (x1 - x0) * k / 4
        out.append(f'<text x="{px(x):.1f}" y="{top + ph + 14}" text-anchor="middle">{x:.3g}</text>')
    out.append(f'<text x="{left + pw / 2}" y="{height - 6}" text-anchor="middle">{html.escape(xlabel)}</text>')
    out.append(f'<text x="12" y="{top + ph / 2}" text-anchor="middle" transform="rotate(-90 12 {top + ph / 2})">'
               f'{html.escape(ylabel)}</text>')
    for i, (label, xs, ys) in enumerate(pts_all):
        color = _CURVE_COLORS[(i // 2 if dashed else i) % len(_CURVE_COLORS)]
        dash = ' stroke-dasharray="5,3"' if dashed and dashed[i] else ""
        pts = " ".join(f"{px(x):.1f},{py(y):.1f}" for x, y in zip(xs, ys))
        out.append(f'<polyline fill="none" stroke="{color}" stroke-width="2"{dash} points="{pts}"/>')
        ly = top + 12 + 14 * i
        out.append(f'<line x1="{left + pw - 190}" y1="{ly}" x2="{left + pw - 170}" y2="{ly}" stroke="{color}" '
                   f'stroke-width="2"{dash}/><text x="{left + pw - 165}" y="{ly + 4}">{html.escape(label)}</text>')
    out.append("</svg>")
    return "".join(out)


def learning_curves(run: str | os.PathLike) -> list[tuple[str, list[float], list[float]]]:
    """The per-epoch ``eval/*`` columns of every ``log.csv`` of a run (stages in order): one
    (name, epochs, values) per column, the epochs counted over all stages; [] if none was logged."""
    import csv

    rows: list[dict[str, str]] = []
    # stages run one after the other, so their logs were last written in stage order
    for log in sorted(Path(run).rglob("log.csv"), key=lambda p: (p.stat().st_mtime_ns, str(p))):
        with log.open(newline="") as fh:
            rows += list(csv.DictReader(fh))
    names = sorted({k for r in rows for k in r if k.startswith("eval/")})
    out = []
    for name in names:
        xs, ys = [], []
        for n, r in enumerate(rows, 1):
            if r.get(name) not in (None, ""):
                xs.append(float(n))
                ys.append(float(r[name]))
        out.append((name[len("eval/"):], xs, ys))
    return out


def svg_data_uri(svg: str) -> str:
    """A ``data:image/svg+xml;base64,...`` URI of an SVG document."""
    return "data:image/svg+xml;base64," + base64.b64encode(svg.encode("utf-8")).decode("ascii")


def _label_color(k: int) -> str:
    if k < len(_LABEL_COLORS):
        return _LABEL_COLORS[k]
    import colorsys

    r, g, b = colorsys.hsv_to_rgb((0.13 + 0.618034 * k) % 1.0, 0.75, 0.85)
    return f"#{int(255 * r):02x}{int(255 * g):02x}{int(255 * b):02x}"


def tsne_scatter_svg(points: Any, labels: Sequence[Any], title: str, size: int = 280,
                     radius: float = 3.0) -> str:
    """An SVG scatter plot of 2-D points, one colour per distinct label (in sorted label order).

    The points' bounding box is fitted into the square plot area ``[12, size - 12]`` x
    ``[28, size - 12]`` with its aspect ratio kept and centred; +y is up.

    Args:
        points: (N, 2) float, e.g. a t-SNE embedding.
        labels: (N,) labels (any sortable values).
        title: text above the plot.
        size: width and height in pixels.
        radius: of each point, in pixels.

    Returns:
        The ``<svg>`` document as text.

    Raises:
        ValueError: points not (N, 2) with N >= 1, non-finite points, or labels of another length.
    """
    pts = np.asarray(points, dtype=np.float64)
    lab = np.asarray(labels)
    if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 1:
        raise ValueError(f"tsne_scatter_svg: expected points of shape (N, 2) with N >= 1, got {pts.shape}")
    if not np.isfinite(pts).all():
        raise ValueError("tsne_scatter_svg: points contain NaN or inf")
    if lab.shape != (pts.shape[0],):
        raise ValueError(f"tsne_scatter_svg: {pts.shape[0]} points but labels of shape {lab.shape}")
    left, top, right, bottom = 12.0, 28.0, size - 12.0, size - 12.0
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    span = float(max(hi[0] - lo[0], hi[1] - lo[1])) or 1.0
    scale = min(right - left, bottom - top) / span
    cx, cy = (left + right) / 2, (top + bottom) / 2
    mid = (lo + hi) / 2
    _, code = np.unique(lab, return_inverse=True)
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{size}" height="{size}" viewBox="0 0 {size} {size}" '
           'font-family="sans-serif" font-size="12">',
           f'<rect x="0.5" y="0.5" width="{size - 1}" height="{size - 1}" fill="#fff" stroke="#bbb"/>',
           f'<text x="{size / 2}" y="17" text-anchor="middle">{html.escape(title)}</text>']
    for (x, y), k in zip(pts, code):
        px, py = cx + scale * (x - mid[0]), cy - scale * (y - mid[1])
        out.append(f'<circle cx="{px:.2f}" cy="{py:.2f}" r="{radius:g}" fill="{_label_color(int(k))}" '
                   'fill-opacity="0.8"/>')
    out.append("</svg>")
    return "".join(out)


def _curve_span(curves: Sequence[tuple[str, Sequence[float], Sequence[float]]]) -> float:
    """The x range the curves need: the first threshold at which every curve reaches 99.9%
    (else the largest threshold)."""
    span = 0.0
    for _, thr, share in curves:
        thr, share = np.asarray(thr, dtype=float), np.asarray(share, dtype=float)
        if thr.shape != share.shape or thr.size == 0:
            continue
        full = np.flatnonzero(share >= 0.999)
        span = max(span, float(thr[full[0]] if full.size else thr.max()))
    return span or 1.0


def _tick_step(xmax: float) -> float:
    """A 1-2-5 step giving 4 to 10 ticks on [0, xmax]."""
    raw = xmax / 5
    e = 10 ** np.floor(np.log10(raw))
    for m in (1, 2, 5, 10):
        if m * e >= raw:
            return float(m * e)
    return float(10 * e)


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().to(torch.float64).numpy()


def _nice_max(value: float) -> float:
    """``value`` rounded up to two significant digits (the top of a colour bar)."""
    if not np.isfinite(value) or value <= 0:
        return 1.0
    e = 10 ** np.floor(np.log10(value) - 1)
    return float(np.ceil(value / e) * e)


def _figure(title: str, images: Sequence[np.ndarray], caption: str, commands: Sequence[str]) -> str:
    imgs = "".join(f'<img alt="{html.escape(title)}" src="{png_data_uri(im)}">' for im in images)
    cmds = "".join(f"<pre class=\"cmd\">{html.escape(c)}</pre>" for c in commands)
    return (f'<figure><h3>{html.escape(title)}</h3>{imgs}<figcaption>{html.escape(caption)}</figcaption>'
            f"{cmds}</figure>")


def _pick_pair(store: Any, test: np.ndarray) -> tuple[int, int]:
    """Two expressive test samples of different identities and expressions (fallbacks if none)."""
    s = store.samples
    expressive = [int(i) for i in test if not s.is_neutral[i]] or [int(i) for i in test]
    a = expressive[0]
    for b in expressive[1:]:
        if s.identity[b] != s.identity[a] and s.expression[b] != s.expression[a]:
            return a, b
    for b in [int(i) for i in test[1:]]:
        if s.identity[b] != s.identity[a]:
            return a, b
    return a, int(test[-1])


def _first_per(values: np.ndarray, indices: Sequence[int], n: int) -> list[int]:
    seen, out = set(), []
    for i in indices:
        if values[i] not in seen:
            seen.add(values[i])
            out.append(int(i))
        if len(out) == n:
            break
    return out


@torch.no_grad()
def _disentangle_figures(r: RunReport, store: Any, store_arg: str, test: np.ndarray, cell: tuple[int, int],
                         n_faces: int) -> list[str]:
    from facefactor.apps.inputs import to_model
    from facefactor.apps.interpolate import interpolate
    from facefactor.apps.transfer import transfer_expression

    model, s, faces = r.model, store.samples, store.faces
    run = _q(r.path)
    figs = []
    # Decomposition (Jiang Fig. 3): expressive test faces of distinct identities.
    expressive = [int(i) for i in test if not s.is_neutral[i]] or [int(i) for i in test]
    sel = _first_per(s.identity, expressive, n_faces)
    x = to_model(model, np.array(store.vertices[sel], dtype=np.float64))
    codes = model.encode(x)
    ident, expr = _np(model.identity_mesh(codes)), _np(model.expression_mesh(codes))
    meshes, titles = [], []
    for k, i in enumerate(sel):
        meshes += [np.array(store.vertices[i], dtype=np.float64), ident[k], expr[k]]
        titles += [f"#{i} {s.expression[i]}", "identity", "expression"]
    img = render_grid(meshes, faces, views=("front",), titles=titles, cell=cell, ncols=3)
    figs.append(_figure(
        f"{r.label}: decomposition", [img],
        "Rows: test faces. Columns: input, identity mesh (expression removed), expression mesh (the "
        "expression on the mean face), as Jiang et al. 2019 Fig. 3.",
        [f"facefactor neutralize {run} {_face(store_arg, i)} --out neutral_{i}.obj" for i in sel]))
    # Interpolation strips (Jiang Fig. 4).
    a, b = _pick_pair(store, test)
    va, vb = np.array(store.vertices[a], dtype=np.float64), np.array(store.vertices[b], dtype=np.float64)
    strips, titles = [], []
    t = [k / (_STEPS - 1) for k in range(_STEPS)]
    for factor in ("identity", "expression"):
        strips.extend(_np(interpolate(model, va, vb, factor, _STEPS)))
        titles += [f"{factor} t={w:.2f}" for w in t]
    img = render_grid(strips, faces, views=("front",), titles=titles, cell=cell, ncols=_STEPS)
    figs.append(_figure(
        f"{r.label}: interpolation", [img],
        f"From test face #{a} ({s.identity[a]}, {s.expression[a]}) towards #{b} ({s.identity[b]}, "
        f"{s.expression[b]}); top row along the identity code, bottom row along the expression code, "
        "the other code kept (Jiang et al. 2019 Fig. 4).",
        [f"facefactor interpolate {run} {_face(store_arg, a)} {_face(store_arg, b)} --factor {f} "
         f"--steps {_STEPS} --out interp_{f}" for f in ("identity", "expression")]))
    # Transfer grid (Jiang Fig. 5): rows identities (their neutral or first test face), columns expressions.
    ids = _first_per(s.identity, [int(i) for i in test if s.is_neutral[i]] + [int(i) for i in test], n_faces)
    exps = _first_per(s.expression, expressive, n_faces)
    vi, ve = np.array(store.vertices[ids], dtype=np.float64), np.array(store.vertices[exps], dtype=np.float64)
    grid, titles = [], []
    for k, i in enumerate(ids):
        out = _np(transfer_expression(model, np.repeat(vi[k:k + 1], len(exps), axis=0), ve))
        grid += [vi[k].astype(np.float64), *out]
        titles += [f"#{i} {s.identity[i]}", *[f"+ {s.expression[j]}" for j in exps]]
    head = render_grid([v.astype(np.float64) for v in ve], faces, views=("front",),
                       titles=[f"#{j} {s.expression[j]}" for j in exps], cell=cell, ncols=len(exps))
    img = render_grid(grid, faces, views=("front",), titles=titles, cell=cell, ncols=len(exps) + 1)
    figs.append(_figure(
        f"{r.label}: expression transfer", [head, img],
        "Top: the faces giving the expressions. Grid: each row keeps the identity of its first face and "
        "takes the expression of each column (Jiang et al. 2019 Fig. 5). Each cell is one transfer "
        "command like the one below.",
        [f"facefactor transfer {run} --identity {_face(store_arg, ids[0])} --expression "
         f"{_face(store_arg, exps[0])} --out transfer_{ids[0]}_{exps[0]}.obj"]))
    return figs


@torch.no_grad()
def _tsne_figure(r: RunReport, store: Any, store_arg: str, split: str, test: np.ndarray, seed: int) -> str:
    """The t-SNE figure of the identity and expression codes of the test samples (module docstring)."""
    from facefactor.apps.inputs import encode_faces
    from facefactor.metrics.clusters import silhouette_score
    from facefactor.viz.tsne import tsne

    idx = np.asarray(test, dtype=np.int64)
    if len(idx) > TSNE_MAX_POINTS:
        idx = np.sort(np.random.default_rng(seed).choice(idx, TSNE_MAX_POINTS, replace=False))
    if len(idx) < 4:
        return f'<p class="note">{html.escape(r.label)}: too few test samples ({len(idx)}) for a t-SNE figure.</p>'
    codes = encode_faces(r.model, store.vertices[idx])
    if codes.identity is None or codes.expression is None:
        return ""
    n = len(idx)
    perplexity = min(30.0, max(1.0, (n - 1) / 3.0))
    s = store.samples
    labels = {"identity": np.asarray(s.identity)[idx].astype(str), "expression": np.asarray(s.expression)[idx].astype(str)}
    svgs, scores = [], {}
    for factor in ("identity", "expression"):
        x = _np(getattr(codes, factor))
        emb = tsne(x, perplexity=perplexity, seed=seed)
        for by in ("identity", "expression"):
            k = len(np.unique(labels[by]))
            score = silhouette_score(x, labels[by]) if 2 <= k <= n - 1 else None
            scores[(factor, by)] = score
            shown = "n/a" if score is None else f"{score:.2f}"
            svgs.append(tsne_scatter_svg(emb, labels[by], f"{factor} codes by {by} (silhouette {shown})"))
    imgs = "".join(f'<img class="tsne" alt="t-SNE" src="{svg_data_uri(svg)}">' for svg in svgs)
    drawn = "all" if n == len(test) else f"{n} (drawn at random, seed {seed}) of the"
    caption = (f"t-SNE (perplexity {perplexity:.3g}, seed {seed}) of the codes of {drawn} {len(test)} test samples: "
               "top row the identity codes, bottom row the expression codes; left coloured by identity, right "
               "by expression (one colour per label). The silhouette score is computed on the codes themselves "
               "(Euclidean), not on the picture: a disentangled model scores high on the diagonal and near or "
               "below zero off it (Taherkhani et al. 2023, Fig. 3).")
    cmd = f"facefactor report {_q(r.path)} --store {_q(store_arg)} --split {_q(split)} --seed {seed} --out report.html"
    return (f'<figure class="tsne"><h3>{html.escape(r.label)}: t-SNE of the codes</h3>'
            f'<div class="tsne-grid">{imgs}</div><figcaption>{html.escape(caption)}</figcaption>'
            f'<pre class="cmd">{html.escape(cmd)}</pre></figure>')


# ---------------------------------------------------------------------------------------------
# The page

_CSS = """body{font-family:sans-serif;margin:2em;max-width:1400px;color:#222}
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}
th:first-child,td:first-child{text-align:left}td.best{font-weight:bold;background:#e8f4e8}figure{margin:1.5em 0;border-top:1px solid #ddd}
figure img{display:block;max-width:100%;margin:4px 0}figcaption{color:#444;margin:4px 0}
pre.cmd{background:#f4f4f4;padding:4px 8px;margin:2px 0;white-space:pre-wrap}p.note{color:#a33}
code{background:#f4f4f4}div.tsne-grid{display:grid;grid-template-columns:repeat(2,max-content);gap:6px}
div.tsne-grid img{margin:0}"""


@torch.no_grad()
def build_report(runs: Sequence[str | os.PathLike], store_path: str | os.PathLike, *, split: str | None = None,
                 cell: Sequence[int] = (160, 160), n_faces: int = 3, seed: int = 0) -> str:
    """The HTML text of the report of ``runs`` on the store at ``store_path`` (see module doc).

    Args:
        runs: run directories (``facefactor train --out RUN``), at least one.
        store_path: the dataset store; its test part of ``split`` is used.
        split: split name (None: the store's default split, ``Store.resolve``).
        cell: (H, W) pixels of one rendered face.
        n_faces: faces per row/column of the decomposition and transfer figures.
        seed: seed of the evaluation protocol.

    Raises:
        FileNotFoundError: a run or the store does not exist.
        ValueError: no run, a model not in the store's topology, a split without test samples.
    """
    from facefactor.apps.inputs import check_topology, to_model
    from facefactor.data import Store
    from facefactor.models import load_model

    if not runs:
        raise ValueError("report: give at least one run")
    store = Store.open(store_path)
    split, test = store.resolve(split, "test")
    store_arg = os.fspath(store_path)
    cell = tuple(int(c) for c in cell)
    reports: list[RunReport] = []
    labels = [Path(r).name or os.fspath(r) for r in runs]
    if len(set(labels)) < len(labels):
        labels = [os.fspath(r) for r in runs]
    from facefactor.progress import progress

    bar = progress(2 * len(runs), "report", "steps")  # per run: evaluation, then figures
    for run, label in zip(runs, labels):
        bar.set(f"evaluating {label}")
        model = load_model(run)
        check_topology(model, store.num_vertices, store.faces, f"store {store.path}")
        doc, evaluated = load_or_evaluate(run, model, store, split, seed=seed)
        reports.append(RunReport(Path(run), f"{doc['method']} ({label})", model, doc, evaluated))
        bar.update(1)

    # Best / median / worst reconstructions, each figure on its own error scale (the 99th
    # percentile of its errors, so that a good run's faces are not one dark blue beside a poor one).
    picks, errs, recs = [], [], []
    for r in reports:
        ps = r.doc["reconstruction"]["per_sample"]
        order = np.argsort(np.asarray(ps["e_avd"]), kind="stable")
        idx = np.asarray(ps["index"])[order[[0, len(order) // 2, -1]]]
        gt = np.array(store.vertices[idx], dtype=np.float64)
        rec = _np(r.model.decode(r.model.encode(to_model(r.model, gt))))
        picks.append(idx)
        recs.append(rec)
        errs.append(np.linalg.norm(rec - gt, axis=-1))  # (3, V)
    for r, idx, rec, err in zip(reports, picks, recs, errs):
        bar.set(f"figures of {r.label}")
        vmax = _nice_max(float(np.percentile(err, 99)))
        meshes, colors, titles = [], [], []
        for k, (what, i) in enumerate(zip(("best", "median", "worst"), idx)):
            meshes += [np.array(store.vertices[i], dtype=np.float64), rec[k]]
            colors += [None, err[k]]
            titles += [f"{what} #{i}", f"E_avd {err[k].mean():.3f} mm"]
        img = render_grid(meshes, store.faces, views=("front",), colors=colors, titles=titles, cell=cell,
                          ncols=6, cmap="jet", vmin=0.0, vmax=vmax)
        img = add_colorbar(img, 0.0, vmax, cmap="jet", label="error mm (p99)")
        r.figures.append(_figure(
            f"{r.label}: best / median / worst test reconstructions", [img],
            "Pairs of input and reconstruction, coloured by per-vertex error (mm), the test faces of "
            "lowest, median and highest E_avd (as Gu, Figs. 3.6-3.11); the colour scale is this figure's own, "
            f"0 to {vmax:g} mm (the 99th percentile of its per-vertex errors; larger errors are red).",
            [f"facefactor eval {_q(r.path)} {_q(store_arg)} --split {_q(split)} --json eval.json",
             f"facefactor report {_q(r.path)} --store {_q(store_arg)} --out report.html"]))
        if r.model.supports("disentangle"):
            r.figures.extend(_disentangle_figures(r, store, store_arg, test, cell, n_faces))
            r.figures.append(_tsne_figure(r, store, store_arg, split, test, seed))
        else:
            r.figures.append(f'<p class="note">{html.escape(r.doc["method"])} does not disentangle identity '
                             "from expression: no decomposition, interpolation or transfer figure.</p>")
        bar.update(1)
    bar.close()

    table = metric_table_html([r.doc for r in reports], [r.label for r in reports])
    curves = cumulative_curves_svg([(r.label, r.doc["reconstruction"]["cumulative"]["thresholds_mm"],
                                     r.doc["reconstruction"]["cumulative"]["share"]) for r in reports])
    run_items = "".join(
        f"<li><code>{html.escape(os.fspath(r.path))}</code>: {html.escape(r.doc['method'])}, capabilities "
        f"{html.escape(', '.join(sorted(r.model.capabilities)))}; metrics "
        f"{'evaluated now' if r.evaluated else 'read from eval.json'}</li>" for r in reports)
    runs_q = " ".join(_q(r.path) for r in reports)
    parts = [
        "<!DOCTYPE html><html><head><meta charset=\"utf-8\"><title>facefactor report</title>",
        f"<style>{_CSS}</style></head><body>",
        "<h1>facefactor report</h1>",
        f"<p>Store <code>{html.escape(os.fspath(store.path))}</code>: {len(store)} meshes, "
        f"{store.num_vertices} vertices; split <code>{html.escape(split)}</code>, {len(test)} test samples "
        f"of {len(np.unique(store.samples.identity[test]))} identities.</p>",
        f"<h2>Runs</h2><ul>{run_items}</ul>",
        "<h2>Metrics (test samples, mm)</h2>", table,
        *[f"<p>{html.escape(r.label)}: {html.escape(k)} not measured ({html.escape(str(v))})</p>"
          for r in reports for k, v in r.doc.get("unsupported", {}).items()],
        "<pre class=\"cmd\">" + html.escape(f"facefactor eval RUN {_q(store_arg)} --split {_q(split)}") + "</pre>",
        "<h2>Cumulative error</h2><p>Share of test vertices with error under x mm (CoMA style).</p>", curves,
        "<pre class=\"cmd\">" + html.escape(f"facefactor report {runs_q} --store {_q(store_arg)} --out report.html")
        + "</pre>",
    ]
    for r in reports:
        parts.append(f"<h2>{html.escape(r.label)}</h2>")
        parts.append(training_section_html(r.path))
        curves_of = learning_curves(r.path)
        if curves_of:
            parts.append("<p>Learning curves: the <code>eval/*</code> columns of the run's log.csv, per "
                         "epoch over all stages.</p>")
            parts.append(line_chart_svg(curves_of, xlabel="epoch", ylabel="mm"))
        parts.extend(r.figures)
    parts.append("</body></html>\n")
    return "\n".join(parts)


def write_report(runs: Sequence[str | os.PathLike], store_path: str | os.PathLike, out: str | os.PathLike,
                 **kwargs: Any) -> Path:
    """Write :func:`build_report`'s page to ``out`` atomically and return its path."""
    text = build_report(runs, store_path, **kwargs)
    out = Path(out)
    with atomic_path(out) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return out
