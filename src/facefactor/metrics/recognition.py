"""Rank-1 face identification from identity codes (Gu 2024, §3.2.7, after Kacem et al.).

"The neutral faces from the test set act as references and expressive face shapes serve as
probes": the gallery holds one neutral per test identity, every expressive sample is a probe, and
a probe is identified as the gallery identity whose identity code has the highest cosine
similarity with the probe's. Rank-1 accuracy is the share of probes identified correctly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from facefactor.data.tables import neutral_table
from facefactor.metrics._common import as_labels, check_finite, to_numpy

__all__ = ["RankOneResult", "cosine_similarity", "rank1_identification", "gallery_and_probes"]


@dataclass(frozen=True)
class RankOneResult:
    """Rank-1 identification.

    Attributes:
        accuracy: share of probes whose best gallery match has their identity, in [0, 1].
        predicted: (P,) gallery label of each probe's best match.
        correct: (P,) bool.
        similarity: (P, G) float64 cosine similarities (probes x gallery).
    """

    accuracy: float
    predicted: np.ndarray
    correct: np.ndarray
    similarity: np.ndarray


def _codes(x: Any, name: str) -> np.ndarray:
    arr = to_numpy(x, name)
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"{name}: expected shape (N, L) with N, L >= 1, got {tuple(arr.shape)}")
    check_finite(arr, name)
    norm = np.linalg.norm(arr, axis=1)
    if np.any(norm == 0):
        raise ValueError(f"{name}: code {int(np.flatnonzero(norm == 0)[0])} is all zeros; "
                         "its cosine similarity is undefined")
    return arr / norm[:, None]


def cosine_similarity(a: Any, b: Any) -> np.ndarray:
    """Pairwise cosine similarity ``<a_i, b_j> / (|a_i| |b_j|)``.

    Args:
        a: (N, L) float codes.
        b: (M, L) float codes.

    Returns:
        (N, M) float64.

    Raises:
        ValueError: bad shapes, different L, a zero code.
    """
    x, y = _codes(a, "a"), _codes(b, "b")
    if x.shape[1] != y.shape[1]:
        raise ValueError(f"a and b: code sizes differ, {x.shape[1]} and {y.shape[1]}")
    return x @ y.T


def rank1_identification(gallery_codes: Any, gallery_labels: Any, probe_codes: Any,
                         probe_labels: Any) -> RankOneResult:
    """Rank-1 identification accuracy by cosine similarity of identity codes.

    Ties go to the first gallery entry with the highest similarity.

    Args:
        gallery_codes: (G, L) float identity codes, one per identity (its neutral).
        gallery_labels: (G,) distinct identity labels.
        probe_codes: (P, L) float identity codes of the probes (expressive samples).
        probe_labels: (P,) identity labels, each present in the gallery.

    Returns:
        RankOneResult.

    Raises:
        ValueError: bad shapes, repeated gallery labels, a probe identity missing from the gallery.
    """
    g = _codes(gallery_codes, "gallery_codes")
    p = _codes(probe_codes, "probe_codes")
    if g.shape[1] != p.shape[1]:
        raise ValueError(f"gallery_codes and probe_codes: code sizes differ, {g.shape[1]} and {p.shape[1]}")
    gl = as_labels(gallery_labels, g.shape[0], "gallery_labels")
    pl = as_labels(probe_labels, p.shape[0], "probe_labels")
    uniq, counts = np.unique(gl, return_counts=True)
    if np.any(counts > 1):
        raise ValueError(f"gallery_labels: identity {uniq[counts > 1][0]!r} appears "
                         f"{int(counts[counts > 1][0])} times; the gallery holds one entry per identity")
    missing = ~np.isin(pl, gl)
    if missing.any():
        first = int(np.flatnonzero(missing)[0])
        raise ValueError(f"probe_labels: identity {pl[first]!r} (probe {first}) is not in the gallery")
    sim = p @ g.T
    predicted = gl[np.argmax(sim, axis=1)]
    correct = predicted == pl
    return RankOneResult(float(correct.mean()), predicted, correct, sim)


def gallery_and_probes(identity: Any, is_neutral: Any) -> tuple[np.ndarray, np.ndarray]:
    """Split sample indices into a gallery (the first neutral of each identity) and probes.

    Args:
        identity: (N,) identity label of each sample.
        is_neutral: (N,) bool, True for neutral samples.

    Returns:
        ``(gallery, probes)``: int64 indices; gallery in order of first appearance, probes are the
        non-neutral samples of identities that have a neutral, in index order.

    Raises:
        ValueError: bad shapes, or no identity with both a neutral and an expressive sample.
    """
    ids = to_numpy(identity, "identity", dtype=None)
    if ids.ndim != 1:
        raise ValueError(f"identity: expected shape (N,), got {tuple(ids.shape)}")
    neu = to_numpy(is_neutral, "is_neutral", dtype=None)
    if neu.shape != ids.shape or neu.dtype != np.bool_:
        raise ValueError(f"is_neutral: expected a bool array of shape {ids.shape}, got "
                         f"{neu.dtype} {tuple(neu.shape)}")
    table = neutral_table(ids, neu)
    gallery = table.gallery()
    probes = np.flatnonzero(~neu & table.has_neutral[table.row_identity])
    if gallery.size == 0 or probes.size == 0:
        raise ValueError("gallery_and_probes: need at least one identity with a neutral and an "
                         f"expressive sample (got {gallery.size} neutrals, {probes.size} probes)")
    return gallery.astype(np.int64), probes.astype(np.int64)
