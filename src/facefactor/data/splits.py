"""Train/test splits of store samples: by identity (seeded), explicit, and the CoMA protocol.

Every function takes per-sample label arrays (e.g. ``store.samples.identity``) and returns
:class:`~facefactor.data.store.Split` objects of sorted int64 sample indices, which
``StoreWriter.add_split`` records in ``splits.json``.

The CoMA protocol (Ranjan et al. 2018, as used in Gu's thesis §3.2.1):

- *interpolation*: "These sequences are organised in alphabetical order, and we select 10 frames
  from every 100 frames as test samples" (a 9:1 ratio). Our reading, in
  :func:`coma_interpolation_split`: the frames of each (identity, expression) sequence, in
  numerical frame order, are cut into consecutive blocks of 100; the first 10 frames of every block
  are test, the other 90 train (a short last block gives up to 10 test frames). Blocks restart in
  every sequence (``per_sequence=True``) so that no block straddles two sequences and every
  sequence contributes test frames; ``per_sequence=False`` instead counts positions over all
  samples concatenated in alphabetical (identity, expression) then frame order, the other literal
  reading of the sentence above. Widely used re-implementations count over the concatenated file
  list with ``idx % 100 <= 10`` (11 of 100); we take the stated "10 of 100".
- *extrapolation*: leave one expression out: for each expression, its samples are test and all
  other samples train (12 splits on CoMA), see :func:`coma_extrapolation_splits`.
"""

from __future__ import annotations

import re
from typing import Sequence

import numpy as np

from facefactor.data._checks import index_array, check_split_parts
from facefactor.data.store import Split

__all__ = [
    "identity_split",
    "explicit_split",
    "coma_interpolation_split",
    "coma_extrapolation_splits",
]


def _labels(values: Sequence[str] | np.ndarray, what: str) -> np.ndarray:
    arr = np.asarray(values)
    if arr.ndim != 1:
        raise ValueError(f"{what}: expected one label per sample (shape (N,)), got shape {arr.shape}")
    return arr.astype(str)


def _count(n: int | None, fraction: float | None, total: int, what: str) -> int:
    if n is not None and fraction is not None:
        raise ValueError(f"give n_{what} or {what}_fraction, not both")
    if fraction is not None:
        if not 0.0 < float(fraction) < 1.0:
            raise ValueError(f"{what}_fraction must lie in (0, 1), got {fraction}")
        return max(1, int(round(float(fraction) * total)))
    if n is None:
        return 0
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"n_{what} must be a non-negative integer, got {n!r}")
    return int(n)


def identity_split(identities: Sequence[str] | np.ndarray, *, test_identities: Sequence[str] | None = None,
                   n_test: int | None = None, test_fraction: float | None = None,
                   val_identities: Sequence[str] | None = None, n_val: int | None = None,
                   val_fraction: float | None = None, seed: int = 0, name: str = "identity") -> Split:
    """Split samples by identity, so that no test (or val) identity is ever seen in training.

    Give the test identities either explicitly (``test_identities``) or by number (``n_test``) or
    fraction (``test_fraction``, rounded, at least one) of the distinct identities, which are then
    drawn at random with ``seed`` from the identities in sorted order (so the result depends only on
    the set of identities and the seed, not on sample order). An optional validation part is chosen
    the same way from the remaining identities.

    Args:
        identities: (N,) identity label of each sample (e.g. ``store.samples.identity``).
        test_identities / n_test / test_fraction: exactly one of these.
        val_identities / n_val / val_fraction: at most one of these (default: no val part).
        seed: seed of the random draw.
        name: the split's name.

    Returns:
        A :class:`Split` with sorted int64 sample indices; ``val`` is None without a val part.

    Raises:
        ValueError: none or several test options; unknown identities; nothing left to train on.
    """
    labels = _labels(identities, "identities")
    unique = np.unique(labels)  # sorted
    given = [x is not None for x in (test_identities, n_test, test_fraction)]
    if sum(given) != 1:
        raise ValueError("give exactly one of test_identities, n_test or test_fraction")
    if val_identities is not None and (n_val is not None or val_fraction is not None):
        raise ValueError("give val_identities or n_val / val_fraction, not both")
    rng = np.random.default_rng(seed)
    order = unique[rng.permutation(unique.size)]

    def explicit(names: Sequence[str], what: str) -> np.ndarray:
        names = np.asarray([str(x) for x in ([names] if isinstance(names, str) else names)], dtype=str)
        unknown = np.setdiff1d(names, unique)
        if unknown.size:
            raise ValueError(f"{what} identity {str(unknown[0])!r} does not occur in the samples")
        return np.unique(names)

    if test_identities is not None:
        test_ids = explicit(test_identities, "test")
    else:
        k = _count(n_test, test_fraction, unique.size, "test")
        if k < 1:
            raise ValueError("the test part needs at least one identity")
        test_ids = order[:k]
    rest = order[~np.isin(order, test_ids)]
    if val_identities is not None:
        val_ids = explicit(val_identities, "val")
        if np.intersect1d(val_ids, test_ids).size:
            raise ValueError(f"identity {str(np.intersect1d(val_ids, test_ids)[0])!r} is in both val and test")
    else:
        k_val = _count(n_val, val_fraction, unique.size, "val")
        val_ids = rest[:k_val]
    has_val = val_identities is not None or n_val is not None or val_fraction is not None
    train_ids = np.setdiff1d(unique, np.concatenate([test_ids, val_ids]))
    if train_ids.size == 0:
        raise ValueError(f"no identity left for training ({unique.size} identities, {test_ids.size} test, "
                         f"{val_ids.size} val)")
    idx = np.arange(labels.size, dtype=np.int64)
    return Split(name=name, train=idx[np.isin(labels, train_ids)], test=idx[np.isin(labels, test_ids)],
                 val=idx[np.isin(labels, val_ids)] if has_val else None)


def explicit_split(num_samples: int, train: Sequence[int] | np.ndarray, test: Sequence[int] | np.ndarray,
                   val: Sequence[int] | np.ndarray | None = None, *, name: str = "explicit") -> Split:
    """A split from given sample index lists, checked for range, duplicates and overlap.

    Args:
        num_samples: N, the number of samples in the store.
        train, test, val: sample indices in [0, N); ``val`` is optional.

    Returns:
        A :class:`Split` with the indices sorted.

    Raises:
        ValueError: an index out of range, repeated, or in two parts.
        TypeError: non-integer indices.
    """
    parts = {"train": index_array(train, f"split {name!r} train"),
             "test": index_array(test, f"split {name!r} test")}
    if val is not None:
        parts["val"] = index_array(val, f"split {name!r} val")
    check_split_parts(name, parts, int(num_samples), "explicit_split")
    parts = {k: np.sort(v) for k, v in parts.items()}
    return Split(name=name, train=parts["train"], test=parts["test"], val=parts.get("val"))


def coma_interpolation_split(sequences: Sequence[str] | np.ndarray, frames: Sequence[int] | np.ndarray, *,
                             block: int = 100, n_test: int = 10, per_sequence: bool = True,
                             name: str = "coma_interpolation") -> Split:
    """The CoMA interpolation split: the first ``n_test`` frames of every ``block`` frames are test.

    See the module docstring for how we read the protocol.

    Args:
        sequences: (N,) sequence key of each sample, e.g. ``identity + "/" + expression``.
        frames: (N,) integer frame number of each sample within its sequence (unique per sequence).
        block: block length in frames (100 in CoMA).
        n_test: test frames at the start of each block (10 in CoMA).
        per_sequence: restart the blocks in every sequence (default), or count positions over all
            samples ordered by (sequence key, frame).
        name: the split's name.

    Returns:
        A :class:`Split` (train, test; no val).

    Raises:
        ValueError: lengths differ, a frame number repeats within a sequence, bad block sizes.
    """
    keys = _labels(sequences, "sequences")
    fr = np.asarray(frames)
    if fr.shape != keys.shape:
        raise ValueError(f"frames has shape {fr.shape}, sequences has {keys.shape}")
    if fr.size and (fr.dtype == bool or not np.issubdtype(fr.dtype, np.integer)):
        raise TypeError(f"frames must be integers, got dtype {fr.dtype}")
    if not (isinstance(block, int) and isinstance(n_test, int) and 0 < n_test < block):
        raise ValueError(f"need integers 0 < n_test < block, got n_test={n_test!r}, block={block!r}")
    fr = fr.astype(np.int64)
    order = np.lexsort((fr, keys))  # by sequence key, then frame
    sk, sf = keys[order], fr[order]
    same_seq = np.concatenate([[False], sk[1:] == sk[:-1]])
    dup = same_seq & np.concatenate([[False], sf[1:] == sf[:-1]])
    if dup.any():
        j = int(np.flatnonzero(dup)[0])
        raise ValueError(f"frame {int(sf[j])} occurs twice in sequence {str(sk[j])!r}")
    if per_sequence:
        starts = np.flatnonzero(~same_seq)
        seq_start = starts[np.cumsum(~same_seq) - 1]
        position = np.arange(sk.size) - seq_start
    else:
        position = np.arange(sk.size)
    is_test = np.zeros(keys.size, dtype=bool)
    is_test[order] = (position % block) < n_test
    idx = np.arange(keys.size, dtype=np.int64)
    return Split(name=name, train=idx[~is_test], test=idx[is_test])


def coma_extrapolation_splits(expressions: Sequence[str] | np.ndarray, *,
                              prefix: str = "coma_extrapolation") -> dict[str, Split]:
    """The CoMA extrapolation splits: leave one expression out, one split per expression.

    Args:
        expressions: (N,) expression label of each sample.
        prefix: split names are ``f"{prefix}_{expression}"`` (characters outside ``[A-Za-z0-9._-]``
            become ``_``).

    Returns:
        ``{name: Split}`` in order of first appearance of each expression; in each, that expression's
        samples are test and every other sample is train.

    Raises:
        ValueError: fewer than two expressions.
    """
    labels = _labels(expressions, "expressions")
    vocab = list(dict.fromkeys(labels.tolist()))
    if len(vocab) < 2:
        raise ValueError(f"leave-one-expression-out needs at least two expressions, got {vocab}")
    idx = np.arange(labels.size, dtype=np.int64)
    out: dict[str, Split] = {}
    for expr in vocab:
        name = f"{prefix}_{re.sub(r'[^A-Za-z0-9._-]', '_', expr)}"
        if name in out:
            raise ValueError(f"expressions {expr!r} and another map to the same split name {name!r}")
        test = labels == expr
        out[name] = Split(name=name, train=idx[~test], test=idx[test])
    return out

