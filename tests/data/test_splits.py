"""Splits: seeded identity splits, explicit splits, the CoMA interpolation/extrapolation protocol."""

from __future__ import annotations

import numpy as np
import pytest

from facefactor.data import (
    coma_extrapolation_splits,
    coma_interpolation_split,
    explicit_split,
    identity_split,
)


def _identities(n_ids=20, per=5, seed=0):
    rng = np.random.default_rng(seed)
    labels = np.repeat([f"s{i:02d}" for i in range(n_ids)], per)
    return labels[rng.permutation(labels.size)]


def test_identity_split_reproducible_and_disjoint():
    ids = _identities()
    a = identity_split(ids, n_test=4, seed=3)
    b = identity_split(ids, n_test=4, seed=3)
    np.testing.assert_array_equal(a.train, b.train)
    np.testing.assert_array_equal(a.test, b.test)
    c = identity_split(ids, n_test=4, seed=4)
    assert set(ids[c.test]) != set(ids[a.test])
    assert len(set(ids[a.test])) == 4
    assert not set(ids[a.train]) & set(ids[a.test])
    assert sorted(np.concatenate([a.train, a.test]).tolist()) == list(range(ids.size))
    assert a.val is None and a.train.dtype == np.int64
    assert np.all(np.diff(a.test) > 0)
    # depends on the set of identities and the seed, not on the order of the samples
    order = np.random.default_rng(1).permutation(ids.size)
    d = identity_split(ids[order], n_test=4, seed=3)
    assert set(ids[order][d.test]) == set(ids[a.test])


def test_identity_split_options():
    ids = _identities(n_ids=10)
    s = identity_split(ids, test_fraction=0.3, n_val=2, seed=0, name="x")
    test_ids, val_ids, train_ids = set(ids[s.test]), set(ids[s.val]), set(ids[s.train])
    assert len(test_ids) == 3 and len(val_ids) == 2 and len(train_ids) == 5 and s.name == "x"
    assert not (test_ids & val_ids) and not (train_ids & (test_ids | val_ids))
    e = identity_split(ids, test_identities=["s03", "s07"], val_identities=["s01"])
    assert set(ids[e.test]) == {"s03", "s07"} and set(ids[e.val]) == {"s01"}
    naive = [i for i, x in enumerate(ids) if x in ("s03", "s07")]
    assert e.test.tolist() == naive
    with pytest.raises(ValueError, match="exactly one of test_identities, n_test or test_fraction"):
        identity_split(ids, n_test=2, test_fraction=0.2)
    with pytest.raises(ValueError, match="exactly one"):
        identity_split(ids)
    with pytest.raises(ValueError, match="test identity 'zz' does not occur"):
        identity_split(ids, test_identities=["zz"])
    with pytest.raises(ValueError, match="no identity left for training"):
        identity_split(ids, n_test=10)
    with pytest.raises(ValueError, match="test_fraction must lie in"):
        identity_split(ids, test_fraction=1.5)
    with pytest.raises(ValueError, match="'s01' is in both val and test"):
        identity_split(ids, test_identities=["s01"], val_identities=["s01"])


def test_explicit_split():
    s = explicit_split(10, train=[3, 1, 2], test=[9, 0], val=[5])
    assert s.train.tolist() == [1, 2, 3] and s.test.tolist() == [0, 9] and s.val.tolist() == [5]
    with pytest.raises(ValueError, match="test index 10 is out of range for 10 samples"):
        explicit_split(10, [0], [10])
    with pytest.raises(ValueError, match="1 samples in both train and val"):
        explicit_split(10, [0, 1], [2], val=[1])
    with pytest.raises(ValueError, match="lists a sample more than once"):
        explicit_split(10, [0, 0], [2])
    with pytest.raises(TypeError, match="expected integer indices"):
        explicit_split(10, [0.5], [2])


def _naive_interpolation(keys, frames, block, n_test, per_sequence):
    test = set()
    if per_sequence:
        for key in set(keys):
            members = sorted((f, i) for i, (k, f) in enumerate(zip(keys, frames)) if k == key)
            for pos, (_, i) in enumerate(members):
                if pos % block < n_test:
                    test.add(i)
    else:
        members = sorted((k, f, i) for i, (k, f) in enumerate(zip(keys, frames)))
        for pos, (_, _, i) in enumerate(members):
            if pos % block < n_test:
                test.add(i)
    return sorted(test)


@pytest.mark.parametrize("per_sequence", [True, False])
def test_coma_interpolation_matches_naive(per_sequence):
    rng = np.random.default_rng(0)
    keys, frames = [], []
    for seq, length in enumerate([250, 37, 100, 5, 101]):
        for f in rng.choice(1000, size=length, replace=False):  # gaps and shuffled frame numbers
            keys.append(f"id{seq % 2}/expr{seq}")
            frames.append(int(f))
    order = rng.permutation(len(keys))
    keys = [keys[i] for i in order]
    frames = [frames[i] for i in order]
    s = coma_interpolation_split(keys, frames, per_sequence=per_sequence)
    assert s.test.tolist() == _naive_interpolation(keys, frames, 100, 10, per_sequence)
    assert sorted(s.train.tolist() + s.test.tolist()) == list(range(len(keys)))


def test_coma_interpolation_known_counts():
    # one sequence of 230 frames: test frames are positions 0-9, 100-109, 200-209
    frames = np.arange(230)[::-1].copy()
    s = coma_interpolation_split(["a"] * 230, frames)
    positions = sorted(int(frames[i]) for i in s.test)
    assert positions == list(range(10)) + list(range(100, 110)) + list(range(200, 210))
    with pytest.raises(ValueError, match="frame 3 occurs twice in sequence 'a'"):
        coma_interpolation_split(["a", "a"], [3, 3])
    with pytest.raises(ValueError, match="0 < n_test < block"):
        coma_interpolation_split(["a"], [1], n_test=0)


def test_coma_extrapolation_splits():
    exprs = np.array(["bareteeth", "cheeks in", "bareteeth", "eyebrow", "cheeks in"])
    splits = coma_extrapolation_splits(exprs)
    assert list(splits) == ["coma_extrapolation_bareteeth", "coma_extrapolation_cheeks_in",
                            "coma_extrapolation_eyebrow"]
    s = splits["coma_extrapolation_cheeks_in"]
    assert s.test.tolist() == [1, 4] and s.train.tolist() == [0, 2, 3]
    with pytest.raises(ValueError, match="at least two expressions"):
        coma_extrapolation_splits(["a", "a"])
