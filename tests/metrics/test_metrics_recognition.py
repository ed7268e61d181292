"""Rank-1 identification by cosine similarity."""

from __future__ import annotations

import math

import numpy as np
import pytest

from facefactor.metrics import cosine_similarity, gallery_and_probes, rank1_identification


def _naive_rank1(gcodes, glabels, pcodes, plabels):
    hits = 0
    for code, label in zip(pcodes, plabels):
        best, best_label = -2.0, None
        for g, gl in zip(gcodes, glabels):
            c = sum(a * b for a, b in zip(code, g)) / (math.hypot(*code) * math.hypot(*g))
            if c > best:
                best, best_label = c, gl
        hits += best_label == label
    return hits / len(pcodes)


def test_perfect_codes_give_full_accuracy(rng):
    g = rng.standard_normal((20, 8))
    labels = np.arange(20)
    probe_labels = np.repeat(labels, 3)
    probes = 2.5 * g[probe_labels] + 1e-3 * rng.standard_normal((60, 8))  # scale does not matter
    r = rank1_identification(g, labels, probes, probe_labels)
    assert r.accuracy == 1.0 and r.correct.all()
    assert r.similarity.shape == (60, 20)


def test_random_codes_of_many_identities_are_near_chance(rng):
    g = rng.standard_normal((300, 16))
    probes = rng.standard_normal((600, 16))
    labels = np.repeat(np.arange(300), 2)
    r = rank1_identification(g, np.arange(300), probes, labels)
    assert r.accuracy < 0.03  # chance is 1/300


def test_against_naive_loop(rng):
    g = rng.standard_normal((6, 4))
    glab = np.array(["a", "b", "c", "d", "e", "f"])
    plab = glab[rng.integers(0, 6, 40)]
    probes = g[np.searchsorted(glab, plab)] + 0.9 * rng.standard_normal((40, 4))
    r = rank1_identification(g, glab, probes, plab)
    assert r.accuracy == pytest.approx(_naive_rank1(g, glab, probes, plab))
    assert 0 < r.accuracy < 1


def test_cosine_similarity():
    s = cosine_similarity([[1.0, 0], [1, 1]], [[2.0, 0], [0, 3]])
    np.testing.assert_allclose(s, [[1, 0], [1 / math.sqrt(2), 1 / math.sqrt(2)]])


def test_gallery_and_probes():
    ids = np.array(["a", "a", "b", "b", "b", "c"])
    neutral = np.array([False, True, True, False, True, False])
    gallery, probes = gallery_and_probes(ids, neutral)
    assert gallery.tolist() == [1, 2] and probes.tolist() == [0, 3]


def test_bad_input(rng):
    g = rng.standard_normal((3, 4))
    with pytest.raises(ValueError, match="appears 2 times"):
        rank1_identification(g, [0, 0, 1], g, [0, 0, 1])
    with pytest.raises(ValueError, match="not in the gallery"):
        rank1_identification(g, [0, 1, 2], g, [0, 1, 5])
    with pytest.raises(ValueError, match="all zeros"):
        rank1_identification(np.zeros((3, 4)), [0, 1, 2], g, [0, 1, 2])
    with pytest.raises(ValueError, match="code sizes differ"):
        rank1_identification(g, [0, 1, 2], g[:, :2], [0, 1, 2])
