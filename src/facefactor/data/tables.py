"""Tables over the samples of a store: each identity's reference neutral, and means of rows by group.

Every method, metric and app that needs "the neutral face of this sample's identity" or "the mean
face of each expression" takes it from here, so that one rule holds everywhere:

- the *reference neutral* of an identity is its neutral sample (``is_neutral``) with the lowest
  sample index among the samples considered (:func:`neutral_table`);
- a *group mean* is the float64 sum of the group's rows divided by their count, the rows read in
  increasing index order, a bounded chunk at a time, so that a store's memory map larger than
  memory works (:func:`group_means`).

Both are pure numpy on label arrays (a store's ``samples`` columns); :meth:`Store.neutral_table
<facefactor.data.store.Store.neutral_table>` and :meth:`Store.group_means
<facefactor.data.store.Store.group_means>` call them on a store.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from facefactor._batching import batches
from facefactor.data._checks import index_array

__all__ = ["NeutralTable", "neutral_table", "GroupMeans", "group_means"]


def _rows(indices: Any, n: int, what: str) -> np.ndarray:
    if indices is None:
        return np.arange(n, dtype=np.int64)
    idx = index_array(indices, what)
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        bad = idx[(idx < 0) | (idx >= n)][0]
        raise ValueError(f"{what}: sample index {bad} is out of range for {n} samples")
    return idx


@dataclass(frozen=True)
class NeutralTable:
    """Each identity's reference neutral among a set of samples (see the module docstring).

    Attributes:
        identities: (I,) the sorted distinct identity labels of the samples.
        neutral_index: (I,) int64 sample index of each identity's reference neutral; -1 where the
            identity has no neutral sample among them.
        indices: (n,) int64 the samples considered, in the order given.
        row_identity: (n,) int64 position in ``identities`` of each sample's identity.
    """

    identities: np.ndarray
    neutral_index: np.ndarray
    indices: np.ndarray
    row_identity: np.ndarray

    @property
    def has_neutral(self) -> np.ndarray:
        """(I,) bool: the identity has a neutral sample."""
        return self.neutral_index >= 0

    @property
    def row_neutral(self) -> np.ndarray:
        """(n,) int64: the reference neutral of each sample's identity (-1 where it has none)."""
        return self.neutral_index[self.row_identity]

    def gallery(self) -> np.ndarray:
        """(K,) int64 sorted sample indices: one reference neutral per identity that has one."""
        return np.sort(self.neutral_index[self.has_neutral])

    def of(self, names: Any) -> np.ndarray:
        """(k,) int64: the reference neutral of each identity in ``names`` (-1: none, or not in the table)."""
        names = np.asarray(names)
        if self.identities.size == 0 or names.size == 0:
            return np.full(names.shape, -1, dtype=np.int64)
        pos = np.clip(np.searchsorted(self.identities, names), 0, self.identities.size - 1)
        return np.where(self.identities[pos] == names, self.neutral_index[pos], -1).astype(np.int64)

    def missing(self) -> list[str]:
        """The identities without a neutral sample, in sorted order."""
        return [str(x) for x in self.identities[~self.has_neutral]]

    def require(self, where: str = "", need: str = "") -> NeutralTable:
        """This table, if every identity has a neutral sample.

        Args:
            where: where the samples come from, for the message (e.g. "in store /data/fw").
            need: why a neutral is needed, for the message (e.g. "the linear model needs one
                neutral per identity").

        Raises:
            ValueError: naming (up to ten of) the identities without a neutral sample.
        """
        missing = self.missing()
        if missing:
            names = ", ".join(map(repr, missing[:10])) + (" ..." if len(missing) > 10 else "")
            raise ValueError(f"{len(missing)} identit{'y has' if len(missing) == 1 else 'ies have'} no neutral "
                             f"sample (is_neutral){' ' + where if where else ''}: {names}"
                             f"{'; ' + need if need else ''}")
        return self


def neutral_table(identity: Any, is_neutral: Any, indices: Any = None) -> NeutralTable:
    """Each identity's reference neutral (its lowest-index neutral sample) among ``indices``.

    Args:
        identity: (N,) identity label of every sample.
        is_neutral: (N,) bool.
        indices: (n,) int sample indices to consider, in any order; None: all N samples.

    Returns:
        :class:`NeutralTable`; identities without a neutral sample have ``neutral_index`` -1
        (:meth:`NeutralTable.require` turns that into an error).

    Raises:
        ValueError: mismatched shapes or an index out of range.
        TypeError: indices that are not integers.
    """
    ident = np.asarray(identity)
    neutral = np.asarray(is_neutral, dtype=bool)
    if ident.ndim != 1 or neutral.shape != ident.shape:
        raise ValueError(f"identity and is_neutral: expected two arrays of shape (N,), got "
                         f"{ident.shape} and {neutral.shape}")
    idx = _rows(indices, ident.size, "indices")
    identities, row_identity = np.unique(ident[idx], return_inverse=True)
    row_identity = row_identity.astype(np.int64).ravel()
    neutral_index = np.full(identities.size, -1, dtype=np.int64)
    pos = np.flatnonzero(neutral[idx])
    if pos.size:
        pos = pos[np.argsort(idx[pos], kind="stable")]  # by sample index: the lowest comes first
        who, first = np.unique(row_identity[pos], return_index=True)
        neutral_index[who] = idx[pos[first]]
    return NeutralTable(identities, neutral_index, idx, row_identity)


@dataclass(frozen=True)
class GroupMeans:
    """The mean row of each group (see :func:`group_means`).

    Attributes:
        labels: (G,) the sorted distinct group keys.
        means: (G, ...) float64 mean row of each group.
        counts: (G,) int64 rows per group.
        group: (n,) int64 position in ``labels`` of each row's group.
    """

    labels: np.ndarray
    means: np.ndarray
    counts: np.ndarray
    group: np.ndarray

    @property
    def overall(self) -> np.ndarray:
        """(...) float64 the mean of all rows (every row counted once)."""
        weights = self.counts.astype(np.float64) / float(self.counts.sum())
        return np.tensordot(weights, self.means, axes=1)


def group_means(values: Any, keys: Any, indices: Any = None, *, chunk: int = 512) -> GroupMeans:
    """The mean of the rows ``values[indices]`` of each group of ``keys``, summed in float64.

    Args:
        values: (N, ...) float array (a store's ``vertices`` memory map works: the rows are read in
            increasing index order, ``chunk`` at a time).
        keys: (n,) hashable group of each row of ``indices`` (e.g. the expression labels).
        indices: (n,) int row indices, in any order (repeats count again); None: all N rows.
        chunk: rows read at a time.

    Returns:
        :class:`GroupMeans`.

    Raises:
        ValueError: no rows, ``keys`` not matching ``indices``, an index out of range.
        TypeError: indices that are not integers.
    """
    n_all = len(values)
    idx = _rows(indices, n_all, "indices")
    keys = np.asarray(keys)
    if keys.shape != idx.shape or idx.size == 0:
        raise ValueError(f"group_means: expected matching non-empty (n,) indices and keys, got "
                         f"{idx.shape} and {keys.shape}")
    if chunk < 1:
        raise ValueError(f"group_means: chunk must be >= 1, got {chunk}")
    labels, group = np.unique(keys, return_inverse=True)
    group = group.astype(np.int64).ravel()
    row_shape = tuple(np.shape(values)[1:])
    width = int(np.prod(row_shape, dtype=np.int64))
    sums = np.zeros((labels.size, width), dtype=np.float64)
    for sel in batches(np.argsort(idx, kind="stable"), chunk):
        block = np.asarray(values[idx[sel]], dtype=np.float64).reshape(sel.size, width)
        onehot = sp.csr_matrix((np.ones(sel.size), (group[sel], np.arange(sel.size))), shape=(labels.size, sel.size))
        sums += np.asarray(onehot @ block)
    counts = np.bincount(group, minlength=labels.size).astype(np.int64)
    means = (sums / counts[:, None]).reshape((labels.size, *row_shape))
    return GroupMeans(labels, means, counts, group)
