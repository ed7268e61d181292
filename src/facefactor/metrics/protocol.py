"""The one evaluation protocol of facefactor: every model, one metric suite, one JSON schema.

``evaluate(model, store, split=None, part="test")`` runs, on the test samples of a split
(identities never seen in training, as Jiang et al. §4.3 and Gu §3.2.1 split them):

1. Reconstruction of every test mesh: E_avd and E_sed (Jiang §4.2.1) per mesh, mean and median;
   E_avd per facial region when the store has part labels; the CoMA-style cumulative error curve
   (share of vertices under x mm).
2. Decomposition, for models that disentangle (capability "disentangle"): E_id over test
   identities (identity meshes extracted from each expressive sample; Jiang eq. 9), E_exp over
   expressions (expression meshes of one expression across test identities), E_dis (Gu eq. 3.10)
   and AVD_neu against the true neutral (Gu eq. 3.11) where the store has neutrals.
3. Rank-1 identification (Gu §3.2.7): gallery = the neutral of each test identity, probes = its
   expressive samples, cosine similarity of identity codes.
4. Generation, for models that can sample: DIV, DIV-ID, DIV-EXP (normalised by the training data)
   and SP against the training meshes (Taherkhani et al. §4.3).
5. Timings: encode and decode throughput in meshes/s (after one warm-up batch).
6. With ``refine=K``: the reconstruction metrics of 1 again from codes refined for K steps with the
   decoder frozen (``reconstruction_refined``), beside the plain ones.

What a model cannot do is listed under ``"unsupported"`` with the reason, never faked.
The JSON schema is ``facefactor.eval/1`` (docs/evaluation.md).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from facefactor._batching import batches
from facefactor.metrics.curves import cumulative_error_curve
from facefactor.metrics.decomposition import (
    disentanglement_error,
    expression_error,
    identity_error,
    neutral_distance,
)
from facefactor.metrics.recognition import gallery_and_probes, rank1_identification
from facefactor.metrics.reconstruction import per_vertex_error, spatial_edge_difference
from facefactor.metrics.regional import regional_mean
from facefactor.metrics.summary import summarize
from facefactor.progress import progress

__all__ = ["EVAL_SCHEMA", "evaluate", "format_eval_table", "CURVE_THRESHOLDS"]

EVAL_SCHEMA = "facefactor.eval/1"
#: thresholds (mm) of the cumulative error curve: every 0.25 mm to 5 mm, then coarser to 200 mm
#: so that the curve of a poor model reaches 100% too (the report plots the span the data need)
CURVE_THRESHOLDS = tuple(float(x) for x in np.round(np.concatenate([
    np.arange(0.0, 5.01, 0.25), np.arange(5.5, 10.01, 0.5), np.arange(11.0, 20.01, 1.0),
    np.arange(22.5, 50.01, 2.5), np.arange(60.0, 200.01, 10.0)]), 2))


def _to_tensor(model: Any, verts: np.ndarray) -> torch.Tensor:
    ref = next(iter(model.buffers()), None)
    dtype = ref.dtype if ref is not None and ref.is_floating_point() else torch.float32
    device = ref.device if ref is not None else torch.device("cpu")
    return torch.as_tensor(np.asarray(verts), dtype=dtype, device=device)


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy().astype(np.float64)


class _Reconstruction:
    """The reconstruction section, accumulated batch by batch."""

    def __init__(self, num_vertices: int):
        self.V = num_vertices
        self.e_avd: list[np.ndarray] = []
        self.e_sed: list[np.ndarray] = []
        self.curve_counts = np.zeros(len(CURVE_THRESHOLDS))
        self.region_sums: dict[str, list[float]] = {}

    def add(self, pred: np.ndarray, gt: np.ndarray, faces: np.ndarray, store: Any) -> None:
        err = per_vertex_error(pred, gt)                                   # (B, V)
        self.e_avd.append(err.mean(axis=1))
        self.e_sed.append(np.atleast_1d(spatial_edge_difference(pred, gt, faces)))
        self.curve_counts += cumulative_error_curve(err.ravel(), CURVE_THRESHOLDS) * err.size
        if store.regions is not None:
            for name, value in regional_mean(err, store.regions, store.region_names).items():
                self.region_sums.setdefault(name, []).extend(np.atleast_1d(value).tolist())

    def section(self, idx: np.ndarray) -> dict[str, Any]:
        e_avd_all, e_sed_all = np.concatenate(self.e_avd), np.concatenate(self.e_sed)
        return {"e_avd": summarize(e_avd_all), "e_sed": summarize(e_sed_all),
                "regions": {k: summarize(np.asarray(v)) for k, v in self.region_sums.items()},
                "cumulative": {"thresholds_mm": list(CURVE_THRESHOLDS),
                               "share": (self.curve_counts / (len(idx) * self.V)).tolist()},
                "per_sample": {"index": idx.tolist(), "e_avd": e_avd_all.tolist()}}


@torch.no_grad()
def evaluate(model: Any, store: Any, *, split: str | None = None, part: str = "test", batch_size: int = 64,
             generation: bool = True, n_pairs: int = 10000, n_specificity: int = 1000,
             max_train_for_sp: int = 4000, seed: int = 0, refine: int = 0) -> dict[str, Any]:
    """Evaluate ``model`` on the ``part`` samples of ``store``'s split ``split``.

    Args:
        model: a facefactor.models.FaceModel (its topology must be the store's).
        store: a facefactor.data.Store.
        split, part: which samples (``Store.resolve``: the "test" part of the store's default split
            by default; part "all" = every sample).
        batch_size: meshes per encode/decode call.
        generation: compute DIV/SP for models that can sample.
        n_pairs, n_specificity: sample counts of the generation metrics (the paper: 10000, 1000).
        max_train_for_sp: training meshes SP searches (a seeded subset beyond that).
        seed: seeds every random draw of the protocol.
        refine: with K > 0, each test face's codes are also refined for K steps with the decoder
            frozen (``model.encode(verts, refine=K)``, facefactor.models.refine: from the
            encoder's codes, its default optimiser) and the reconstruction of the refined codes is
            reported beside the plain one, in ``reconstruction_refined`` (the same keys, plus
            ``steps`` and ``seconds_per_mesh``, the refined encode's wall time per face); timing
            gains ``refine_meshes_per_s``. The other sections use the encoder's codes.

    Returns:
        The result document (schema ``facefactor.eval/1``).

    Raises:
        ValueError: ``refine`` not a non-negative integer; a model and store that do not match.
    """
    if isinstance(refine, bool) or not isinstance(refine, (int, np.integer)) or refine < 0:
        raise ValueError(f"evaluate: refine: expected a non-negative integer number of refinement steps, "
                         f"got {refine!r}")
    refine = int(refine)
    model.eval()
    V = store.num_vertices
    if getattr(model, "num_vertices", V) != V:
        raise ValueError(f"the model has {model.num_vertices} vertices, the store {store.path} has {V}")
    if hasattr(model, "faces") and not np.array_equal(model.faces.cpu().numpy(), store.faces):
        raise ValueError(f"the model's faces differ from those of {store.path}: not the same topology")
    used, idx = store.resolve(split, part)
    split = used if used is not None else (split if split is not None else store.default_split())
    spl = store.split(split) if split in store.splits else None  # its train part: the SP reference
    samples = store.samples
    faces = store.faces
    caps = sorted(getattr(model, "capabilities", ()))
    disentangles = "disentangle" in caps
    doc: dict[str, Any] = {"schema": EVAL_SCHEMA, "method": getattr(model, "name", "?"),
                           "store": str(store.path), "split": split, "part": part, "n_samples": int(len(idx)),
                           "n_identities": int(len(np.unique(samples.identity[idx]))),
                           "num_vertices": int(V), "capabilities": caps, "unsupported": {}}

    # -- reconstruction (and codes, identity and expression meshes) ----------------------------
    plain = _Reconstruction(V)
    refined = _Reconstruction(V) if refine else None
    id_codes, id_meshes, exp_meshes = [], [], []
    t_enc = t_dec = t_ref = 0.0
    warm = False
    # a slow encoder (bilinear's ALS, a fit) takes minutes over a large test set: not silently
    bar = progress(len(idx), "eval reconstruction", "meshes")
    for b in batches(idx, batch_size):
        gt = np.asarray(store.vertices[b], dtype=np.float64)
        if not np.isfinite(gt).all():  # the store is damaged, not the model's prediction
            store.check_finite(b)
        x = _to_tensor(model, gt)
        if not warm:  # one warm-up call so timings exclude lazy initialisation
            model.decode(model.encode(x[:1]))
            warm = True
        t0 = time.perf_counter()
        codes = model.encode(x)
        t1 = time.perf_counter()
        rec = model.decode(codes)
        t2 = time.perf_counter()
        t_enc += t1 - t0
        t_dec += t2 - t1
        plain.add(_np(rec), gt, faces, store)
        if refined is not None:
            t3 = time.perf_counter()
            better = model.encode(x, refine=refine)
            t_ref += time.perf_counter() - t3
            refined.add(_np(model.decode(better)), gt, faces, store)
        if disentangles:
            id_codes.append(_np(codes.identity))
            id_meshes.append(_np(model.identity_mesh(codes)).astype(np.float32))
            exp_meshes.append(_np(model.expression_mesh(codes)).astype(np.float32))
        bar.update(len(b))
    bar.close()
    n = len(idx)
    doc["reconstruction"] = plain.section(idx)
    if refined is not None:
        doc["reconstruction_refined"] = {"steps": refine, "seconds_per_mesh": t_ref / n if n else None,
                                         **refined.section(idx)}
    doc["timing"] = {"encode_meshes_per_s": n / t_enc if t_enc > 0 else None,
                     "decode_meshes_per_s": n / t_dec if t_dec > 0 else None}
    if refined is not None:
        doc["timing"]["refine_meshes_per_s"] = n / t_ref if t_ref > 0 else None

    # -- decomposition and recognition --------------------------------------------------------
    if disentangles:
        ident = samples.identity[idx]
        expr = samples.expression[idx]
        neutral = samples.is_neutral[idx]
        codes_id = np.concatenate(id_codes)
        meshes_id = np.concatenate(id_meshes)
        meshes_exp = np.concatenate(exp_meshes)
        expressive = ~neutral
        dec: dict[str, Any] = {}
        for key, fn, meshes, labels in (
                ("e_id", identity_error, meshes_id, ident), ("e_dis", disentanglement_error, meshes_id, ident),
                ("e_exp", expression_error, meshes_exp, expr)):
            try:
                dec[key] = fn(meshes[expressive], labels[expressive]).summary()
            except ValueError as err:  # e.g. one test identity: no expression seen twice
                doc["unsupported"][key] = str(err)
        true_neutral = store.neutral_table().of(ident)  # over the whole store; -1: none
        has = expressive & (true_neutral >= 0)
        if has.any():
            rows, pos = np.unique(true_neutral[has], return_inverse=True)
            gt_neu = np.asarray(store.vertices[rows], dtype=np.float64)
            d = neutral_distance(meshes_id[has], gt_neu[pos.ravel()])
            dec["avd_neu"] = summarize(np.atleast_1d(d))
        else:
            doc["unsupported"]["avd_neu"] = "the test samples have no neutral ground truth"
        doc["decomposition"] = dec
        try:
            gallery, probes = gallery_and_probes(ident, neutral)
        except ValueError:  # no identity with both a neutral and an expressive sample
            gallery = probes = np.zeros(0, dtype=np.int64)
        if len(gallery) >= 2 and len(probes):
            r = rank1_identification(codes_id[gallery], ident[gallery], codes_id[probes], ident[probes])
            doc["recognition"] = {"rank1": float(r.accuracy), "n_gallery": len(gallery), "n_probes": int(len(probes))}
        else:
            doc["unsupported"]["rank1"] = "needs neutrals of at least two test identities"
    else:
        reason = f"{doc['method']} does not disentangle identity from expression"
        for key in ("e_id", "e_exp", "e_dis", "avd_neu", "rank1"):
            doc["unsupported"][key] = reason

    # -- generation ---------------------------------------------------------------------------
    if "sample" in caps and generation:
        from facefactor.metrics.generation import generation_metrics

        train = np.asarray(spl.train if spl is not None else np.setdiff1d(np.arange(len(store)), idx))
        if len(train) > max_train_for_sp:
            train = np.sort(np.random.default_rng(seed).choice(train, max_train_for_sp, replace=False))
        train_verts = np.asarray(store.vertices[train], dtype=np.float32)
        from facefactor.metrics.generation import SamplesOutOfRangeError

        try:
            g = generation_metrics(model, train_verts, samples.identity[train], samples.expression[train],
                                   n_pairs=n_pairs, n_specificity=n_specificity, seed=seed)
        except SamplesOutOfRangeError as err:
            doc["unsupported"]["generation"] = str(err)
        else:
            doc["generation"] = g.as_dict()
            doc["generation"]["n_train_for_sp"] = int(len(train))
    elif "sample" not in caps:
        doc["unsupported"]["generation"] = f"{doc['method']} cannot sample"
    return doc


def _fmt(summary: dict[str, Any] | None, key: str = "mean") -> str:
    if not summary:
        return "n/a"
    return f"{summary[key]:.4f}"


def format_eval_table(docs: list[dict[str, Any]], names: list[str] | None = None) -> str:
    """A markdown table of one or more evaluation documents, one row each."""
    cols = ["model", "E_avd mean", "E_avd median", "E_sed mean", "E_id mean", "E_id median",
            "E_exp mean", "E_exp median", "E_dis", "AVD_neu", "rank-1", "enc/s", "dec/s"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for i, d in enumerate(docs):
        rec, dec = d["reconstruction"], d.get("decomposition", {})
        rank = d.get("recognition", {}).get("rank1")
        t = d.get("timing", {})
        row = [names[i] if names else d["method"], _fmt(rec["e_avd"]), _fmt(rec["e_avd"], "median"),
               _fmt(rec["e_sed"]), _fmt(dec.get("e_id")), _fmt(dec.get("e_id"), "median"),
               _fmt(dec.get("e_exp")), _fmt(dec.get("e_exp"), "median"), _fmt(dec.get("e_dis")),
               _fmt(dec.get("avd_neu")), "n/a" if rank is None else f"{100 * rank:.1f}%",
               f"{t['encode_meshes_per_s']:.0f}" if t.get("encode_meshes_per_s") else "n/a",
               f"{t['decode_meshes_per_s']:.0f}" if t.get("decode_meshes_per_s") else "n/a"]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)
