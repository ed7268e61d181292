"""Generation metrics: diversity (DIV, DIV-ID, DIV-EXP) and specificity (SP).

After Taherkhani et al. 2023 (3DFaceCAM), §4.3, who follow Fernández Abrevaya et al. 2019:

* **Diversity** "is measured by calculating the mean vertex distance over n pairs of generated
  samples" (n = 10000). DIV-ID uses pairs that differ only in the identity code, DIV-EXP pairs
  that differ only in the expression code. Table 1 reports each *normalised* by the same statistic
  on the training data (training data = 1).
* **Specificity** measures how close generated samples are to the training data (n = 1000).

Where the paper is ambiguous, and what this module does:

1. *Pairs.* Each pair is two independent draws from the model's prior (so n pairs cost 2n
   decodes); "mean vertex distance" is E_avd between the two meshes (mean over vertices of the
   Euclidean distance); DIV is its mean over pairs. :func:`diversity` instead draws pairs of
   distinct members from a fixed pool of samples.
2. *DIV-ID / DIV-EXP.* A pair shares every code of the first draw except the identity
   (respectively expression) code, which comes from a second, independent draw; per-part codes
   and ``extra`` stay those of the first draw.
3. *Normalisation.* DIV is divided by the mean E_avd of random pairs of distinct training meshes,
   DIV-ID by that of training pairs with the same expression label and different identities,
   DIV-EXP by that of pairs with the same identity and different expression labels
   (:func:`training_diversity`). Expression labels are compared as they are, intensity ignored.
4. *Specificity.* The text says "the mean value over the mean vertex distances between each
   generated sample and each member of training set", which read literally averages over *all*
   training meshes; Abrevaya et al. and the classic specificity (Styner et al. 2003, used by
   Booth et al.'s LSFM) take the distance to the *nearest* training mesh. We default to the
   nearest (``reduction="nearest"``) and offer the literal reading as ``reduction="mean"``.
   The nearest training mesh under E_avd is found exactly when ``candidates=None``; by default
   the ``candidates`` nearest training meshes in the Euclidean (Frobenius) norm of the stacked
   coordinates are pre-selected with one matrix product, and the exact E_avd minimum is taken
   among them (E_avd and the Frobenius distance rank neighbours almost alike; a KD-tree cannot
   prune in 3V dimensions, so a blocked GEMM does the search).

All distances are in the units of the input (mm).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from facefactor.metrics._common import (
    as_labels,
    check_finite,
    positive_int,
    rng_from,
    to_numpy,
    vertex_pair,
)

__all__ = [
    "paired_diversity",
    "diversity",
    "training_diversity",
    "SpecificityResult",
    "specificity",
    "GenerationResult",
    "generation_metrics",
    "SamplesOutOfRangeError",
    "check_samples_in_range",
    "samples_outside_box",
]

# Number of float64 values one block of pairwise differences may hold (4 MiB: small blocks stay
# in cache and run faster than large ones).
_BLOCK_VALUES = 1 << 19
# Training rows per block of the candidate search's matrix product (in float64 values).
_GEMM_VALUES = 1 << 24


def _vertex_source(x: Any, name: str) -> Any:
    """A (N, V, 3) array to index lazily (keeps numpy memmaps unloaded); torch -> numpy."""
    if type(x).__module__.split(".")[0] == "torch":
        x = x.detach().cpu().numpy()
    if not isinstance(x, np.ndarray):
        x = to_numpy(x, name)
    if x.ndim != 3 or x.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape (N, V, 3), got {tuple(x.shape)}")
    if x.shape[0] == 0 or x.shape[1] == 0:
        raise ValueError(f"{name}: expected at least one mesh with at least one vertex, got "
                         f"{tuple(x.shape)}")
    if not np.issubdtype(x.dtype, np.floating):
        raise TypeError(f"{name}: expected floating-point vertices, got dtype {x.dtype}")
    return x


def _rows(src: Any, index: np.ndarray, name: str) -> np.ndarray:
    out = np.asarray(src[index], dtype=np.float64)
    check_finite(out, name)
    return out


def _avd_pairs(a: Any, ia: np.ndarray, b: Any, ib: np.ndarray, names=("a", "b")) -> np.ndarray:
    """E_avd between a[ia[k]] and b[ib[k]] for every k, in blocks; (K,) float64."""
    nv = a.shape[1]
    block = max(1, _BLOCK_VALUES // (3 * nv))
    out = np.empty(ia.shape[0])
    for s in range(0, ia.shape[0], block):
        d = _rows(a, ia[s:s + block], names[0])
        d -= _rows(b, ib[s:s + block], names[1])
        out[s:s + block] = np.sqrt(np.einsum("bvc,bvc->bv", d, d)).mean(axis=-1)
    return out


def paired_diversity(a: Any, b: Any) -> float:
    """Mean E_avd over given pairs ``(a[k], b[k])``: the diversity of n pairs of samples.

    Args:
        a: (n, V, 3) float, first mesh of each pair.
        b: (n, V, 3) float, second mesh of each pair.

    Returns:
        float, mm.

    Raises:
        ValueError: shapes differ, n = 0, NaN or inf.
    """
    p, q, batched = vertex_pair(a, b, "a", "b")
    if not batched or p.shape[0] == 0:
        raise ValueError(f"a, b: expected shape (n, V, 3) with n >= 1, got {tuple(np.shape(p))}")
    return float(np.linalg.norm(p - q, axis=-1).mean())


def _distinct_pairs(n_items: int, n_pairs: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    i = rng.integers(0, n_items, n_pairs)
    j = rng.integers(0, n_items - 1, n_pairs)
    j = j + (j >= i)  # uniform over the other n_items - 1
    return i, j


def diversity(samples: Any, n_pairs: int = 10000, *, seed: Any = None) -> float:
    """Mean E_avd over ``n_pairs`` random pairs of distinct members of a pool of meshes.

    Pairs (i, j), i != j, are drawn uniformly with replacement.

    Args:
        samples: (N, V, 3) float, N >= 2 (e.g. decoded samples of a model; a memmap is read
            in blocks).
        n_pairs: number of pairs.
        seed: None, an int or a numpy Generator.

    Returns:
        float, mm.
    """
    src = _vertex_source(samples, "samples")
    n_pairs = positive_int(n_pairs, "n_pairs")
    if src.shape[0] < 2:
        raise ValueError(f"samples: expected at least 2 meshes, got {src.shape[0]}")
    i, j = _distinct_pairs(src.shape[0], n_pairs, rng_from(seed))
    return float(_avd_pairs(src, i, src, j, ("samples", "samples")).mean())


def _partner_pairs(same: np.ndarray, differ: np.ndarray, n_pairs: int, rng: np.random.Generator,
                   what: str) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (i, j) with same[i] == same[j] and differ[i] != differ[j]."""
    _, gs = np.unique(same, return_inverse=True)
    _, gd = np.unique(differ, return_inverse=True)
    order = np.lexsort((gd, gs))
    counts = np.bincount(gs)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    # a sample can pair when its group holds a sample of another `differ` label
    gmin = np.full(counts.size, np.iinfo(np.int64).max)
    gmax = np.full(counts.size, -1)
    np.minimum.at(gmin, gs, gd)
    np.maximum.at(gmax, gs, gd)
    valid = np.flatnonzero(gmin[gs] != gmax[gs])
    if valid.size == 0:
        raise ValueError(f"training_diversity: no two training meshes {what}")
    i = valid[rng.integers(0, valid.size, n_pairs)]
    j = np.empty(n_pairs, dtype=np.int64)
    todo = np.arange(n_pairs)
    for _ in range(1000):
        g = gs[i[todo]]
        pick = order[starts[g] + (rng.random(todo.size) * counts[g]).astype(np.int64)]
        ok = gd[pick] != gd[i[todo]]
        j[todo[ok]] = pick[ok]
        todo = todo[~ok]
        if todo.size == 0:
            break
    else:  # pragma: no cover - needs a group where partners are vanishingly rare
        raise RuntimeError("training_diversity: could not draw partner pairs")
    return i, j


def training_diversity(verts: Any, identity: Any = None, expression: Any = None, *,
                       mode: str = "all", n_pairs: int = 10000, seed: Any = None) -> float:
    """The diversity statistic on training meshes, the denominator of normalised DIV scores.

    Args:
        verts: (N, V, 3) float training meshes (a memmap is read in blocks).
        identity: (N,) identity labels (needed for "identity" and "expression").
        expression: (N,) expression labels (needed for "identity" and "expression").
        mode: "all": random pairs of distinct meshes (for DIV); "identity": pairs with the same
            expression and different identities (DIV-ID); "expression": pairs with the same
            identity and different expressions (DIV-EXP). A partner is drawn uniformly among
            the valid partners of a uniformly drawn first mesh.
        n_pairs: number of pairs.
        seed: None, an int or a numpy Generator.

    Returns:
        float, mm.

    Raises:
        ValueError: unknown mode, missing labels, or no valid pair.
    """
    src = _vertex_source(verts, "verts")
    n_pairs = positive_int(n_pairs, "n_pairs")
    rng = rng_from(seed)
    if mode == "all":
        if src.shape[0] < 2:
            raise ValueError(f"verts: expected at least 2 meshes, got {src.shape[0]}")
        i, j = _distinct_pairs(src.shape[0], n_pairs, rng)
    elif mode in ("identity", "expression"):
        if identity is None or expression is None:
            raise ValueError(f"training_diversity: mode {mode!r} needs identity and expression labels")
        idl = as_labels(identity, src.shape[0], "identity")
        exl = as_labels(expression, src.shape[0], "expression")
        if mode == "identity":
            i, j = _partner_pairs(exl, idl, n_pairs, rng, "share an expression and differ in identity")
        else:
            i, j = _partner_pairs(idl, exl, n_pairs, rng, "share an identity and differ in expression")
    else:
        raise ValueError(f"mode: expected 'all', 'identity' or 'expression', got {mode!r}")
    return float(_avd_pairs(src, i, src, j, ("verts", "verts")).mean())


@dataclass(frozen=True)
class SpecificityResult:
    """Specificity of generated samples w.r.t. training meshes.

    Attributes:
        value: mean over samples of ``distances`` (mm): SP.
        distances: (n,) float64, per sample the E_avd to its nearest training mesh
            (``reduction="nearest"``) or the mean E_avd to all training meshes ("mean").
        nearest: (n,) int64 index of the nearest training mesh found, or None for "mean".
        exact: True if the nearest was searched over all training meshes.
    """

    value: float
    distances: np.ndarray
    nearest: np.ndarray | None
    exact: bool


def _frobenius_candidates(s: np.ndarray, train: Any, k: int) -> np.ndarray:
    """(n, k) indices of the k training meshes nearest to each sample in the Frobenius norm."""
    n, nv = s.shape[0], s.shape[1]
    d = 3 * nv
    center = s.reshape(n, d).mean(axis=0)
    q = s.reshape(n, d) - center
    qq = (q * q).sum(axis=1)
    rows = max(1, _GEMM_VALUES // d)
    best_d = np.empty((n, 0))
    best_i = np.empty((n, 0), dtype=np.int64)
    for start in range(0, train.shape[0], rows):
        t = np.asarray(train[start:start + rows], dtype=np.float64)
        check_finite(t, "train")
        t = t.reshape(t.shape[0], d) - center
        d2 = qq[:, None] + (t * t).sum(axis=1)[None] - 2.0 * (q @ t.T)  # (n, m)
        cat_d = np.concatenate([best_d, d2], axis=1)
        idx = np.broadcast_to(np.arange(start, start + t.shape[0]), d2.shape)
        cat_i = np.concatenate([best_i, idx], axis=1)
        if cat_d.shape[1] > k:
            part = np.argpartition(cat_d, k - 1, axis=1)[:, :k]
            cat_d = np.take_along_axis(cat_d, part, axis=1)
            cat_i = np.take_along_axis(cat_i, part, axis=1)
        best_d, best_i = cat_d, cat_i
    return best_i


def specificity(samples: Any, train: Any, *, reduction: str = "nearest",
                candidates: int | None = 32) -> SpecificityResult:
    """SP: how far generated samples lie from the training data (Taherkhani et al. 2023, §4.3).

    ``SP = (1 / n) sum_s min_t E_avd(s, t)`` over generated samples s and training meshes t
    (``reduction="nearest"``, the default; see the module docstring for the ambiguity), or
    ``(1 / n) sum_s mean_t E_avd(s, t)`` (``reduction="mean"``, the paper's literal wording).

    Args:
        samples: (n, V, 3) float generated meshes.
        train: (N, V, 3) float training meshes (a memmap is read in blocks).
        reduction: "nearest" or "mean".
        candidates: for "nearest", how many Frobenius-nearest training meshes to compare by exact
            E_avd; None (or >= N) searches all training meshes exactly.

    Returns:
        SpecificityResult.

    Raises:
        ValueError: shapes differ, bad reduction or candidates.
    """
    s = to_numpy(samples, "samples")
    if s.ndim != 3 or s.shape[-1] != 3 or s.shape[0] == 0:
        raise ValueError(f"samples: expected shape (n, V, 3) with n >= 1, got {tuple(s.shape)}")
    check_finite(s, "samples")
    t = _vertex_source(train, "train")
    if t.shape[1] != s.shape[1]:
        raise ValueError(f"samples and train: vertex counts differ, {s.shape[1]} and {t.shape[1]}")
    n, big_n = s.shape[0], t.shape[0]
    if reduction not in ("nearest", "mean"):
        raise ValueError(f"reduction: expected 'nearest' or 'mean', got {reduction!r}")
    if candidates is not None:
        candidates = positive_int(candidates, "candidates")
    exact = reduction == "mean" or candidates is None or candidates >= big_n
    if exact:
        cand = np.broadcast_to(np.arange(big_n), (n, big_n))
    else:
        cand = _frobenius_candidates(s, t, candidates)
    k = cand.shape[1]
    ia = np.repeat(np.arange(n), k)
    d = _avd_pairs(s, ia, t, cand.reshape(-1), ("samples", "train")).reshape(n, k)
    if reduction == "mean":
        return SpecificityResult(float(d.mean()), d.mean(axis=1), None, True)
    arg = d.argmin(axis=1)
    dist = d[np.arange(n), arg]
    nearest = np.asarray(cand[np.arange(n), arg], dtype=np.int64)
    return SpecificityResult(float(dist.mean()), dist, nearest, exact)


@dataclass(frozen=True)
class GenerationResult:
    """Diversity and specificity of a generative model (mm; normalised values are ratios).

    Attributes:
        div, div_id, div_exp: mean E_avd over generated pairs (None where the model does not
            disentangle identity from expression).
        div_norm, div_id_norm, div_exp_norm: the same divided by the training statistic (None
            where unavailable: no model support or no training labels).
        train_div, train_div_id, train_div_exp: the training statistics used.
        sp: specificity (see :func:`specificity`).
        n_pairs, n_specificity: sample counts used.
    """

    div: float
    div_id: float | None
    div_exp: float | None
    div_norm: float | None
    div_id_norm: float | None
    div_exp_norm: float | None
    train_div: float
    train_div_id: float | None
    train_div_exp: float | None
    sp: SpecificityResult
    n_pairs: int
    n_specificity: int

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready values (SP as its mean, plus whether its search was exact)."""
        out = {k: getattr(self, k) for k in ("div", "div_id", "div_exp", "div_norm", "div_id_norm",
                                              "div_exp_norm", "train_div", "train_div_id",
                                              "train_div_exp", "n_pairs", "n_specificity")}
        out["sp"] = self.sp.value
        out["sp_exact"] = self.sp.exact
        return out


def _decode_np(model: Any, codes: Any) -> np.ndarray:
    import torch

    with torch.no_grad():
        out = model.decode(codes)
    return to_numpy(out, "decoded vertices")


class SamplesOutOfRangeError(ValueError):
    """A model's samples lie far outside the training data: DIV / SP of them would mislead."""


def samples_outside_box(samples: Any, lo: Any, hi: Any, margin: float = 0.25) -> np.ndarray:
    """Which samples have a vertex outside the box ``[lo, hi]`` grown by ``margin`` of its size.

    Args:
        samples: (S, V, 3) float meshes, mm.
        lo, hi: (3,) the corners of the training data's bounding box.
        margin: the box is grown by ``margin * (hi - lo)`` on every side.

    Returns:
        (S,) bool, True for a sample outside.
    """
    x = to_numpy(samples, "samples")
    if x.ndim != 3 or x.shape[-1] != 3:
        raise ValueError(f"expected samples of shape (S, V, 3), got {x.shape}")
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    pad = margin * (hi - lo)
    return ((x < lo - pad) | (x > hi + pad)).any(axis=(1, 2))


def check_samples_in_range(samples: Any, train_lo: Any, train_hi: Any, margin: float = 0.25,
                           max_fraction: float = 0.01) -> None:
    """Raise if more than ``max_fraction`` of ``samples`` leave the training box (see
    :func:`samples_outside_box`), naming how many and how far their centroids are.

    Raises:
        SamplesOutOfRangeError: too many samples outside.
    """
    x = to_numpy(samples, "samples")
    out = samples_outside_box(x, train_lo, train_hi, margin)
    if out.mean() > max_fraction:
        centre = (np.asarray(train_lo, dtype=np.float64) + np.asarray(train_hi, dtype=np.float64)) / 2
        far = float(np.linalg.norm(x[out].mean(axis=1) - centre, axis=1).max())
        raise SamplesOutOfRangeError(
            f"{int(out.sum())} of {len(x)} samples leave the training data's bounding box (grown by "
            f"{100 * margin:.0f}%), centroids up to {far:.0f} mm from its centre: DIV / SP not reported")


def _pair_stream(model: Any, n_pairs: int, gen: Any, batch: int, swap: str | None, bar: Any = None) -> float:
    total, count = 0.0, 0
    for s in range(0, n_pairs, batch):
        m = min(batch, n_pairs - s)
        c1 = model.sample(m, generator=gen)
        c2 = model.sample(m, generator=gen)
        if swap is None:
            other = c2
        elif swap == "identity":
            other = c1.with_(identity=c2.identity)
        else:
            other = c1.with_(expression=c2.expression)
        a, b = _decode_np(model, c1), _decode_np(model, other)
        check_finite(a, "decoded samples")
        check_finite(b, "decoded samples")
        total += float(np.linalg.norm(a - b, axis=-1).mean(axis=-1).sum())
        count += m
        if bar is not None:
            bar.update(m)
    return total / count


def generation_metrics(model: Any, train_verts: Any, train_identity: Any = None,
                       train_expression: Any = None, *, n_pairs: int = 10000,
                       n_specificity: int = 1000, seed: int = 0, candidates: int | None = 32,
                       reduction: str = "nearest", batch_size: int = 256,
                       range_margin: float | None = 0.25, progress: bool = True) -> GenerationResult:
    """DIV, DIV-ID, DIV-EXP (raw and normalised) and SP of a model that can sample.

    Uses ``model.sample(n, generator=torch.Generator)`` and ``model.decode(codes)`` (the
    ``facefactor.models.FaceModel`` interface); DIV-ID / DIV-EXP need ``model.supports(
    "disentangle")`` and codes with ``identity`` / ``expression``, and their normalisation needs
    the training labels. See the module docstring for the choices made.

    Args:
        model: a FaceModel with the "sample" capability.
        train_verts: (N, V, 3) float training meshes (memmap fine).
        train_identity, train_expression: (N,) labels of the training meshes, or None.
        n_pairs: pairs per diversity statistic (the paper: 10000), for the model and for the
            training data.
        n_specificity: generated samples for SP (the paper: 1000).
        seed: seeds the model's torch generator and the training pair draws.
        candidates, reduction: passed to :func:`specificity`.
        batch_size: meshes decoded at once.
        range_margin: the SP samples are checked first: if more than 1% of them leave the training
            meshes' bounding box grown by this fraction of its size, nothing is measured
            (:func:`check_samples_in_range`); None skips the check.
        progress: show progress (facefactor.progress).

    Returns:
        GenerationResult.

    Raises:
        facefactor.models.CapabilityError: the model cannot sample.
        SamplesOutOfRangeError: the samples lie far outside the training data.
        ValueError: bad arguments.
    """
    import torch

    if hasattr(model, "require"):
        model.require("sample")
    n_pairs = positive_int(n_pairs, "n_pairs")
    n_specificity = positive_int(n_specificity, "n_specificity")
    batch_size = positive_int(batch_size, "batch_size")
    train = _vertex_source(train_verts, "train_verts")
    gen = torch.Generator().manual_seed(int(seed))
    rng = np.random.default_rng(int(seed))
    disentangles = bool(getattr(model, "supports", lambda _c: False)("disentangle"))
    labelled = train_identity is not None and train_expression is not None

    from facefactor.progress import progress as _progress

    # The SP samples first, from their own generator (so the DIV draws are those of a run
    # without the check): far-off samples stop here, before any metric is computed.
    sp_gen = torch.Generator().manual_seed(int(seed) + 1)
    streams = 3 if disentangles else 1
    with _progress(n_specificity + streams * n_pairs, "eval DIV/SP", "pairs", enabled=progress) as bar:
        chunks = []
        for s in range(0, n_specificity, batch_size):
            m = min(batch_size, n_specificity - s)
            chunks.append(_decode_np(model, model.sample(m, generator=sp_gen)))
            bar.update(m)
        samples = np.concatenate(chunks)
        if range_margin is not None:
            lo = np.min([np.asarray(train[i:i + 256]).min(axis=(0, 1)) for i in range(0, len(train), 256)], axis=0)
            hi = np.max([np.asarray(train[i:i + 256]).max(axis=(0, 1)) for i in range(0, len(train), 256)], axis=0)
            check_samples_in_range(samples, lo, hi, margin=range_margin)
        div = _pair_stream(model, n_pairs, gen, batch_size, None, bar)
        div_id = _pair_stream(model, n_pairs, gen, batch_size, "identity", bar) if disentangles else None
        div_exp = _pair_stream(model, n_pairs, gen, batch_size, "expression", bar) if disentangles else None
        bar.set("training diversity and SP")
        t_div = training_diversity(train, mode="all", n_pairs=n_pairs, seed=rng)
        t_id = t_exp = None
        if labelled:
            t_id = training_diversity(train, train_identity, train_expression, mode="identity",
                                      n_pairs=n_pairs, seed=rng)
            t_exp = training_diversity(train, train_identity, train_expression, mode="expression",
                                       n_pairs=n_pairs, seed=rng)
        sp = specificity(samples, train, reduction=reduction, candidates=candidates)

    def ratio(x: float | None, y: float | None) -> float | None:
        return None if x is None or y is None or y == 0 else x / y

    return GenerationResult(
        div=div, div_id=div_id, div_exp=div_exp, div_norm=ratio(div, t_div),
        div_id_norm=ratio(div_id, t_id), div_exp_norm=ratio(div_exp, t_exp),
        train_div=t_div, train_div_id=t_id, train_div_exp=t_exp, sp=sp,
        n_pairs=n_pairs, n_specificity=n_specificity)
