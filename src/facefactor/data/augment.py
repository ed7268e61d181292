"""New identities for training: every training expression carried onto identities nobody captured.

Jiang et al. 2019 (§3.4) augment DR-VAE's training set with identities interpolated in DR feature
space; :class:`IdentityAugment` does the same for any method, in vertex space. A bank of ``bank``
new neutral faces is drawn once from the training neutrals (one per identity):

- ``kind="linear"``: samples of the linear identity model, ``mean + U (s * g) / sqrt(I - 1)`` with
  ``U s`` the SVD of the centred training neutrals (all ``I - 1`` components) and ``g ~ N(0, 1)``:
  new faces with the training identities' covariance;
- ``kind="interpolate"``: ``a + t (b - a)`` of two training neutrals ``a != b``, ``t ~ U(0, 1)``.

Then each face of a batch is, with probability ``prob``, replaced by the same expression on a bank
identity: its deformation from its own identity's neutral carried onto the bank neutral by
deformation transfer (Sumner & Popovic 2004; :class:`facefactor.geometry.DeformationTransfer`,
factorised once per bank identity, on first use), or with ``transfer="offset"`` by adding the
offset ``face - neutral`` (cheaper; the same in the linear model's terms). A neutral face comes out
as the bank neutral itself.

Draws follow :class:`facefactor.data.swap.PartSwapAugment`: with the store sample index of each
row, sample ``i``'s ``k``-th draw uses ``numpy.random.default_rng([seed, i, k])``, so a run from
scratch is reproducible; the bank is a function of ``seed`` and the training neutrals.

As a DataLoader collate function it collates with torch's ``default_collate`` and augments
``batch["vertices"]``; ``batch["new_identity"]`` ((B,) int64) holds the bank row of every replaced
face and -1 for the faces kept, so a method can treat their identity labels (a new identity is of
no training class).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from facefactor.data.swap import SampleStreams

__all__ = ["IDENTITY_KINDS", "TRANSFERS", "IdentityAugment", "chain_collate"]

#: How the bank's new neutrals are made.
IDENTITY_KINDS = ("linear", "interpolate")
#: How an expression is carried onto a new neutral.
TRANSFERS = ("deformation", "offset")


def _numpy(a: Any) -> np.ndarray:
    return np.asarray(a.detach().cpu().numpy() if hasattr(a, "detach") else a)


class IdentityAugment:
    """Replace training faces by their expression on new identities (see the module docstring).

    Args:
        faces: (F, 3) int, the store's topology.
        neutrals: (I, V, 3) float, one neutral per training identity (I >= 2).
        neutral_ids: (I,) int, the identity id (a store's ``identity_ids``) of each neutral.
        kind: ``"linear"`` or ``"interpolate"``.
        bank: number of new identities.
        prob: chance that a face is replaced, in [0, 1].
        transfer: ``"deformation"`` or ``"offset"``.
        seed: seeds the bank and the draws.
    """

    def __init__(self, faces: Any, neutrals: Any, neutral_ids: Any, *, kind: str = "linear", bank: int = 64,
                 prob: float = 0.5, transfer: str = "deformation", seed: int = 0):
        if kind not in IDENTITY_KINDS:
            raise ValueError(f"IdentityAugment: kind expected one of {list(IDENTITY_KINDS)}, got {kind!r}")
        if transfer not in TRANSFERS:
            raise ValueError(f"IdentityAugment: transfer expected one of {list(TRANSFERS)}, got {transfer!r}")
        if not 0.0 <= float(prob) <= 1.0:
            raise ValueError(f"IdentityAugment: prob expected a probability in [0, 1], got {prob!r}")
        if int(bank) < 1:
            raise ValueError(f"IdentityAugment: bank expected >= 1 new identities, got {bank!r}")
        x = np.asarray(neutrals, dtype=np.float64)
        if x.ndim != 3 or x.shape[2] != 3 or x.shape[0] < 2:
            raise ValueError(f"IdentityAugment: expected (I >= 2, V, 3) training neutrals, got {x.shape}")
        if not np.isfinite(x).all():
            raise ValueError("IdentityAugment: the training neutrals are not finite")
        ids = np.asarray(neutral_ids, dtype=np.int64).reshape(-1)
        if ids.shape != (x.shape[0],) or np.unique(ids).size != ids.size:
            raise ValueError(f"IdentityAugment: expected {x.shape[0]} distinct identity ids, got {ids.shape}")
        self.faces = np.asarray(faces, dtype=np.int64)
        self.neutrals, self.kind, self.transfer = x, kind, transfer
        self.prob, self.seed = float(prob), int(seed)
        self.row_of = {int(i): r for r, i in enumerate(ids)}
        self.bank, self.bank_source, self.bank_t = self._draw_bank(int(bank))
        self.rng = np.random.default_rng([self.seed, 1])
        self._streams = SampleStreams([self.seed, 2], self.rng)
        self._transfer: dict[int, Any] = {}

    @classmethod
    def from_store(cls, store: Any, indices: Any, **kwargs: Any) -> "IdentityAugment":
        """The augmentation of the identities of ``store``'s samples ``indices`` (their
        reference neutrals, :meth:`facefactor.data.Store.neutral_table`)."""
        table = store.neutral_table(np.asarray(indices, dtype=np.int64))
        have = table.neutral_index >= 0
        if have.sum() < 2:
            raise ValueError(f"IdentityAugment: {store.path} has {int(have.sum())} training identities with a "
                             f"neutral face; new identities need at least 2")
        rows = table.neutral_index[have]
        order = np.argsort(rows)
        neutrals = np.asarray(store.vertices[rows[order]], dtype=np.float64)
        return cls(store.faces, neutrals, np.asarray(store.identity_ids)[rows[order]], **kwargs)

    def _draw_bank(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        g = np.random.default_rng([self.seed, 0])
        x = self.neutrals.reshape(len(self.neutrals), -1)
        i = len(x)
        if self.kind == "linear":
            mean = x.mean(0)
            u, s, vt = np.linalg.svd(x - mean, full_matrices=False)
            codes = g.standard_normal((n, s.size)) * s / np.sqrt(i - 1)
            bank = mean + codes @ vt
            source, t = np.full((n, 2), -1, dtype=np.int64), np.full(n, np.nan)
        else:
            a = g.integers(0, i, size=n)
            b = (a + g.integers(1, i, size=n)) % i  # another identity
            t = g.random(n)
            bank = x[a] + t[:, None] * (x[b] - x[a])
            source = np.stack([a, b], axis=1)
        return bank.reshape(n, *self.neutrals.shape[1:]), source, t

    def _generator(self, index: Any) -> np.random.Generator:
        return self._streams(index)

    def draw(self, n: int, indices: Any = None) -> np.ndarray:
        """The bank row of each of ``n`` faces ((n,) int64, -1 where the face is kept)."""
        idx = None if indices is None else _numpy(indices).reshape(-1)
        if idx is not None and idx.shape != (n,):
            raise ValueError(f"IdentityAugment: expected {n} indices, got shape {idx.shape}")
        rows = np.full(n, -1, dtype=np.int64)
        for r in range(n):
            g = self._generator(None if idx is None else idx[r])
            hit = g.random() < self.prob
            k = int(g.integers(len(self.bank)))
            if hit:
                rows[r] = k
        return rows

    def carry(self, face: Any, identity: int, row: int) -> np.ndarray:
        """``face`` (V, 3) of the training identity ``identity`` with its expression carried onto
        bank identity ``row``: (V, 3) float64."""
        if int(identity) not in self.row_of:
            raise ValueError(f"IdentityAugment: identity {identity} is not among the training identities")
        src = self.neutrals[self.row_of[int(identity)]]
        face = np.asarray(face, dtype=np.float64)
        if self.transfer == "offset":
            return self.bank[row] + (face - src)
        if row not in self._transfer:
            from facefactor.geometry.transfer import DeformationTransfer

            self._transfer[row] = DeformationTransfer(self.bank[row], self.faces)
        return self._transfer[row](src, face)

    def apply(self, verts: Any, identities: Any, indices: Any = None, keep: Any = None) -> tuple[Any, np.ndarray]:
        """Augment a batch: ``verts`` (B, V, 3) numpy or torch, ``identities`` (B,) identity ids,
        ``keep`` (B,) bool rows left alone (e.g. part-swapped composites, whose identity is no
        training identity); returns the batch (same type, dtype and device) and the bank rows of
        :meth:`draw` (-1 where kept)."""
        is_torch = hasattr(verts, "detach")
        x = _numpy(verts)
        if x.ndim != 3 or x.shape[1:] != self.neutrals.shape[1:]:
            raise ValueError(f"IdentityAugment: expected (B, {self.neutrals.shape[1]}, 3) vertices, "
                             f"got {tuple(x.shape)}")
        ide = _numpy(identities).reshape(-1)
        if ide.shape != (x.shape[0],):
            raise ValueError(f"IdentityAugment: expected {x.shape[0]} identities, got shape {ide.shape}")
        rows = self.draw(x.shape[0], indices)
        if keep is not None:
            rows[_numpy(keep).reshape(-1).astype(bool)] = -1
        out = np.array(x, dtype=np.float64)
        for r in np.flatnonzero(rows >= 0):
            out[r] = self.carry(out[r], int(ide[r]), int(rows[r]))
        if is_torch:
            import torch

            return torch.as_tensor(out, dtype=verts.dtype, device=verts.device), rows
        return out.astype(x.dtype, copy=False), rows

    def augment(self, batch: dict[str, Any]) -> dict[str, Any]:
        """Augment a collated batch in place (``vertices``, ``identity``, optional ``index``) and
        add ``new_identity``."""
        import torch

        keep = batch["part_donor"] >= 0 if "part_donor" in batch else None  # composites: no own neutral
        batch["vertices"], rows = self.apply(batch["vertices"], batch["identity"], batch.get("index"), keep)
        batch["new_identity"] = torch.from_numpy(rows)
        return batch

    def collate(self, items: Sequence[dict[str, Any]]) -> dict[str, Any]:
        """Collate store items (``StoreDataset``) with ``default_collate`` and :meth:`augment`."""
        from torch.utils.data import default_collate

        return self.augment(default_collate(list(items)))


def chain_collate(*augments: Any) -> Any:
    """A DataLoader collate function: torch's ``default_collate``, then each augmentation's
    ``augment(batch)`` in order (e.g. a :class:`facefactor.data.PartSwapAugment`, then an
    :class:`IdentityAugment`, which leaves the composites alone). None entries are skipped; with
    none left, None (the DataLoader's default collate)."""
    chain = [a for a in augments if a is not None]
    if not chain:
        return None

    def collate(items: Sequence[dict[str, Any]]) -> dict[str, Any]:
        from torch.utils.data import default_collate

        batch = default_collate(list(items))
        for a in chain:
            batch = a.augment(batch)
        return batch

    return collate
