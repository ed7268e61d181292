"""facefactor.data.tables against naive loops: reference neutrals and group means."""

from __future__ import annotations

import numpy as np
import pytest

from facefactor.data import StoreWriter
from facefactor.data.tables import group_means, neutral_table


def _labels(seed: int = 0, n: int = 40):
    rng = np.random.default_rng(seed)
    identity = np.array([f"p{k}" for k in rng.integers(0, 6, n)])
    is_neutral = rng.random(n) < 0.3
    is_neutral[identity == "p5"] = False  # one identity without a neutral
    return identity, is_neutral, rng


def test_neutral_table_matches_a_naive_loop():
    identity, is_neutral, rng = _labels()
    idx = rng.permutation(len(identity))[:30]  # any order, a subset
    t = neutral_table(identity, is_neutral, idx)
    assert t.identities.tolist() == sorted(set(identity[idx]))
    for k, name in enumerate(t.identities):
        naive = sorted(i for i in idx if identity[i] == name and is_neutral[i])
        assert t.neutral_index[k] == (naive[0] if naive else -1), name
    assert t.indices.tolist() == idx.tolist()
    assert [t.identities[r] for r in t.row_identity] == identity[idx].tolist()
    assert t.row_neutral.tolist() == [t.neutral_index[r] for r in t.row_identity]
    assert t.gallery().tolist() == sorted(i for i in t.neutral_index if i >= 0)
    assert t.of(["p5", "nobody", t.identities[0]]).tolist() == [-1, -1, t.neutral_index[0]]
    missing = [str(n) for n in t.identities if not (is_neutral[idx] & (identity[idx] == n)).any()]
    assert t.missing() == missing and "p5" in missing and t.neutral_index.dtype == np.int64
    with pytest.raises(ValueError, match=rf"{len(missing)} identit(y has|ies have) no neutral sample \(is_neutral\) "
                                         rf"here: .*'p5'; why"):
        t.require("here", "why")
    full = neutral_table(identity, is_neutral)  # all samples
    assert full.indices.tolist() == list(range(len(identity)))
    keep = np.flatnonzero(np.isin(identity, [n for n in set(identity) if (is_neutral & (identity == n)).any()]))
    assert neutral_table(identity, is_neutral, keep).require().missing() == []


def test_neutral_table_edge_cases():
    t = neutral_table(np.array(["a", "b"]), np.array([False, False]), np.zeros(0, dtype=np.int64))
    assert t.identities.size == 0 and t.gallery().size == 0 and t.of(["a"]).tolist() == [-1]
    t = neutral_table(np.array(["a", "a", "b"]), np.array([True, True, True]), [2, 1, 0, 1])
    assert t.neutral_index.tolist() == [0, 2]  # the lowest index wins, repeats harmless
    with pytest.raises(ValueError, match="expected two arrays of shape"):
        neutral_table(np.array(["a"]), np.array([True, False]))
    with pytest.raises(ValueError, match="sample index 5 is out of range for 2 samples"):
        neutral_table(np.array(["a", "b"]), np.array([True, False]), [5])
    with pytest.raises(TypeError, match="integer indices"):
        neutral_table(np.array(["a", "b"]), np.array([True, False]), [0.5])


@pytest.mark.parametrize("chunk", [1, 3, 512])
def test_group_means_match_a_naive_loop(chunk):
    identity, _, rng = _labels(1)
    values = rng.normal(size=(len(identity), 5, 3)).astype(np.float32)
    idx = rng.permutation(len(identity))[:25]
    keys = identity[idx]
    g = group_means(values, keys, idx, chunk=chunk)
    assert g.labels.tolist() == sorted(set(keys)) and g.means.shape == (len(g.labels), 5, 3)
    assert g.means.dtype == np.float64 and g.counts.dtype == np.int64 and g.group.dtype == np.int64
    for k, name in enumerate(g.labels):
        rows = idx[keys == name]
        np.testing.assert_allclose(g.means[k], values[rows].astype(np.float64).mean(0), rtol=0, atol=1e-12)
        assert g.counts[k] == rows.size
    assert [g.labels[r] for r in g.group] == keys.tolist()
    np.testing.assert_allclose(g.overall, values[idx].astype(np.float64).mean(0), rtol=0, atol=1e-12)
    flat = group_means(values.reshape(len(values), -1), keys, idx, chunk=chunk)  # any row shape
    np.testing.assert_allclose(flat.means.reshape(g.means.shape), g.means, rtol=0, atol=1e-12)


def test_group_means_bad_input():
    values = np.zeros((4, 2))
    with pytest.raises(ValueError, match="matching non-empty"):
        group_means(values, ["a", "b"], [0, 1, 2])
    with pytest.raises(ValueError, match="matching non-empty"):
        group_means(values, [], [])
    with pytest.raises(ValueError, match="sample index 4 is out of range"):
        group_means(values, ["a"], [4])
    with pytest.raises(ValueError, match="chunk must be >= 1"):
        group_means(values, ["a"], [0], chunk=0)


def test_store_tables(tmp_path):
    rng = np.random.default_rng(2)
    faces = np.array([[0, 1, 2]], dtype=np.int64)
    rows = [("b", "smile", False), ("a", "neutral", True), ("b", "neutral", True), ("a", "smile", False),
            ("b", "neutral", True), ("c", "smile", False)]
    verts = rng.normal(size=(len(rows), 3, 3)).astype(np.float32)
    with StoreWriter(tmp_path / "s", name="t", faces=faces, num_vertices=3) as w:
        for v, (ident, expr, neu) in zip(verts, rows):
            w.add(v, ident, expr, is_neutral=neu)
    from facefactor.data import Store

    s = Store.open(tmp_path / "s")
    t = s.neutral_table()
    assert t is s.neutral_table()  # computed once
    assert t.identities.tolist() == ["a", "b", "c"] and t.neutral_index.tolist() == [1, 2, -1]
    assert s.neutral_table([4, 0]).neutral_index.tolist() == [4]
    assert s.neutral_index("b") == 2 and s.neutral_index("c") is None
    assert s.neutral_indices(["b", "a"]).tolist() == [2, 1]
    with pytest.raises(ValueError, match="1 identity has no neutral sample.*in store.*'c'"):
        s.neutral_indices()
    with pytest.raises(ValueError, match="unknown identity 'z'"):
        s.neutral_indices(["z"])
    g = s.group_means("expression", [0, 3, 5, 1])
    assert g.labels.tolist() == ["neutral", "smile"] and g.counts.tolist() == [1, 3]
    np.testing.assert_allclose(g.means[1], verts[[0, 3, 5]].astype(np.float64).mean(0), rtol=0, atol=1e-12)
    assert s.group_means("identity").labels.tolist() == ["a", "b", "c"]
    with pytest.raises(ValueError, match="by must be 'expression' or 'identity'"):
        s.group_means("source")
