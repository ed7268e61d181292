"""Facial part swapping: composite faces {nose_a, eyes_a, mouth_a, rest_b} (Gu 2024, section 4.1.4).

Parts are the store's per-vertex labels (``regions.npy`` with ``meta["region_names"]``, e.g.
rest / nose / eyes / mouth, see :mod:`facefactor.data.face_parts`). All meshes share one
topology, so b's graft site for a part is the same vertex set.

Putting part ``P`` of face ``a`` onto face ``b``:

1. *Fit.* The least-squares affine map (or similarity, ``fit="similarity"``) ``T`` taking a's
   peripheral ring of ``P`` (the part's vertices with a neighbour outside it) onto b's ring.
2. *Transplant.* ``x = b`` outside ``P``, ``x = T(a)`` on ``P`` (``blend="affine"``: done; the
   ring keeps the fit's residual, a visible seam).
3. *Blend* (``blend="laplacian"``, the thesis' Laplacian deformation). Keep the Laplacian
   coordinates of the transplanted part, ``delta = (I - D^-1 A) T(a)``, while its border meets b:
   every vertex outside ``P`` is held at b's position and ``P``'s vertices solve
   ``min |L x - delta|^2`` (:class:`~facefactor.geometry.LaplacianEditor`, uniform Laplacian,
   factorised once per part and reused for every pair). A connected piece of the mesh lying
   wholly inside the part (an eyeball) has no border and keeps its fitted position ``T(a)``.

Several parts go on in the order nose, eyes, mouth (the thesis' network order), each onto the
result of the previous. :meth:`PartSwapper.sequential_targets` gives the four targets of the
parts networks (thesis Fig. 4.4 / 4.8): the composite, then with the template's nose, then also
the template's eyes, then also the template's mouth. :func:`seam_metrics` measures the seam, and
:class:`PartSwapAugment` mixes identities by parts as a training augmentation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph

from facefactor.geometry import (
    LaplacianEditor,
    affine_fit,
    apply_transform,
    check_faces,
    edges,
    similarity_fit,
)

__all__ = ["SWAP_PARTS", "BLENDS", "FITS", "PartSwapper", "PartSwapAugment", "SeamMetrics",
           "seam_metrics", "swap_parts", "part_ring", "random_pairs", "write_swap_store"]

#: Parts that can be swapped, in the order they are applied.
SWAP_PARTS = ("nose", "eyes", "mouth")
BLENDS = ("laplacian", "affine")
FITS = ("affine", "similarity")


def _regions(regions: Any, region_names: Any, num_vertices: int) -> tuple[np.ndarray, list[str]]:
    if regions is None or region_names is None:
        raise ValueError("part swapping needs per-vertex part labels: the store has no regions.npy "
                         "(region_names in meta.json); add them with facefactor.data.face_parts")
    r = np.asarray(regions)
    if r.shape != (num_vertices,) or not np.issubdtype(r.dtype, np.integer):
        raise ValueError(f"regions: expected ({num_vertices},) integer part labels, got "
                         f"{r.dtype} {r.shape}")
    names = [str(n) for n in region_names]
    if r.size and (r.min() < 0 or r.max() >= len(names)):
        raise ValueError(f"regions: labels must lie in [0, {len(names)}) for {names}")
    return r.astype(np.int64), names


def part_ring(faces: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The peripheral ring of a part: its vertices with a neighbour outside it, (R,) int64 sorted."""
    e = edges(faces)
    cross = mask[e[0]] != mask[e[1]]
    ends = e[:, cross].ravel()
    return np.unique(ends[mask[ends]])


def _check_parts(parts: Any, names: Sequence[str], region_names: Sequence[str] | None = None
                 ) -> tuple[str, ...]:
    if isinstance(parts, str):
        parts = [p for p in parts.split(",") if p.strip()]
    out = []
    for p in parts:
        p = str(p).strip()
        if p not in SWAP_PARTS or p not in names:
            known = [n for n in SWAP_PARTS if n in names]
            raise ValueError(f"unknown part {p!r}: expected some of {known} (the part labels "
                             f"are {list(region_names or names)})")
        if p in out:
            raise ValueError(f"part {p!r} is listed twice")
        out.append(p)
    if not out:
        raise ValueError("no part to swap (expected some of nose, eyes, mouth)")
    return tuple(sorted(out, key=SWAP_PARTS.index))


class PartSwapper:
    """Swap facial parts between faces of one topology, the Laplacian systems factorised once.

    Args:
        faces: (F, 3) int triangles.
        regions: (V,) int part label of every vertex (indices into ``region_names``).
        region_names: the label names; must contain the parts swapped.
        blend: "laplacian" (default) or "affine" (no seam removal; the ablation of Table 4.7).
        fit: "affine" (default, the thesis) or "similarity" (rotation, uniform scale, shift).

    Raises:
        ValueError: missing or malformed labels, unknown options, a part with no vertices or
            whose ring cannot determine the fit (fewer than 4 non-coplanar ring vertices).
    """

    def __init__(self, faces: Any, regions: Any, region_names: Any, *, blend: str = "laplacian",
                 fit: str = "affine"):
        if blend not in BLENDS:
            raise ValueError(f"blend: expected one of {BLENDS}, got {blend!r}")
        if fit not in FITS:
            raise ValueError(f"fit: expected one of {FITS}, got {fit!r}")
        r0 = None if regions is None else np.asarray(regions)
        nv = None if r0 is None else int(r0.shape[0])
        self.faces = check_faces(faces, nv)
        self.num_vertices = int(nv) if nv is not None else int(self.faces.max()) + 1
        self.regions, self.region_names = _regions(regions, region_names, self.num_vertices)
        self.blend = blend
        self.fit = fit
        self.masks: dict[str, np.ndarray] = {}
        self.rings: dict[str, np.ndarray] = {}
        for p in SWAP_PARTS:
            if p not in self.region_names:
                continue
            mask = self.regions == self.region_names.index(p)
            if mask.any():
                self.masks[p] = mask
                self.rings[p] = part_ring(self.faces, mask)
        self._editors: dict[str, LaplacianEditor] = {}

    def _editor(self, part: str, like: np.ndarray) -> LaplacianEditor:
        ed = self._editors.get(part)
        if ed is None:
            # the uniform Laplacian depends on the triangles only; ``like`` just fills the slot
            mask = self.masks[part]
            # a connected piece lying wholly inside the part (an eyeball, say) has no border to
            # meet b: it is held at its fitted position T(a) (the editor's fixed vertices)
            e = edges(self.faces)
            adj = sp.coo_matrix((np.ones(e.shape[1]), (e[0], e[1])),
                                shape=(self.num_vertices,) * 2)
            _, label = csgraph.connected_components(adj, directed=False)
            touches = np.zeros(label.max() + 1, dtype=bool)
            touches[label[~mask]] = True
            loose = mask & ~touches[label]
            ed = LaplacianEditor(like, self.faces, ~mask, fixed_idx=np.flatnonzero(loose),
                                 laplacian="uniform")
            self._editors[part] = ed
        return ed

    def _check_mesh(self, x: Any, name: str) -> np.ndarray:
        if hasattr(x, "detach"):
            x = x.detach().cpu().numpy()
        a = np.asarray(x, dtype=np.float64)
        if a.shape != (self.num_vertices, 3):
            raise ValueError(f"{name}: expected vertices of shape ({self.num_vertices}, 3), got "
                             f"{a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: contains NaN or inf")
        return a

    def transform(self, part: str, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The fit of ``a``'s ring of ``part`` onto ``b``'s: (A (3, 3), t (3,)), x -> A x + t."""
        ring = self.rings[part]
        if ring.size < 4:
            raise ValueError(f"part {part!r}: its ring has {ring.size} vertices, need at least 4 "
                             "to fit the transform")
        if self.fit == "affine":
            try:
                return affine_fit(a[ring], b[ring])
            except ValueError as exc:
                raise ValueError(f"part {part!r}: cannot fit an affine map to its ring ({exc}); "
                                 "use fit='similarity'") from exc
        s, rot, t = similarity_fit(a[ring], b[ring])
        return s * rot, t

    def put(self, part: str, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``b`` with ``part`` taken from ``a`` (fit, transplant, blend): (V, 3) float64."""
        mask = self.masks[part]
        lin, t = self.transform(part, a, b)
        ta = apply_transform(a, lin, t)
        if self.blend == "affine":
            out = b.copy()
            out[mask] = ta[mask]
            return out
        out = self._editor(part, b).solve(b[~mask], source=ta)
        out[~mask] = b[~mask]  # exactly b's (the solve returns them up to round-off)
        return out

    def swap(self, a: Any, b: Any, parts: Any = SWAP_PARTS) -> np.ndarray:
        """The composite with ``parts`` of ``a`` on ``b``: (V, 3) float64.

        Args:
            a: (V, 3) float, the face giving the parts.
            b: (V, 3) float, the face giving the rest.
            parts: names (or "nose,eyes") among :data:`SWAP_PARTS`; applied nose, eyes, mouth.

        Raises:
            ValueError: bad shapes, an unknown part or one the labels do not have.
        """
        av = self._check_mesh(a, "a")
        out = self._check_mesh(b, "b")
        for p in _check_parts(parts, list(self.masks), self.region_names):
            out = self.put(p, av, out)
        return out

    def sequential_targets(self, a: Any, b: Any, template: Any) -> np.ndarray:
        """The parts networks' targets (thesis Fig. 4.4 / 4.8): (4, V, 3) float64.

        Row 0: {nose_a, eyes_a, mouth_a, rest_b}; row 1: row 0 with the template's nose;
        row 2: also the template's eyes; row 3: also the template's mouth (rest of b only).
        """
        av = self._check_mesh(a, "a")
        bv = self._check_mesh(b, "b")
        tv = self._check_mesh(template, "template")
        parts = [p for p in SWAP_PARTS if p in self.masks]
        rows = [self.swap(av, bv, parts)]
        for p in parts:
            rows.append(self.put(p, tv, rows[-1]))
        return np.stack(rows)


def swap_parts(a: Any, b: Any, faces: Any, regions: Any, region_names: Any,
               parts: Any = SWAP_PARTS, *, blend: str = "laplacian", fit: str = "affine") -> np.ndarray:
    """One composite: ``parts`` of ``a`` on ``b`` (see :class:`PartSwapper`, which caches)."""
    return PartSwapper(faces, regions, region_names, blend=blend, fit=fit).swap(a, b, parts)


@dataclass(frozen=True)
class SeamMetrics:
    """The seam of a part border, against a reference mesh (mean over the border).

    Attributes:
        dihedral_deg: mean |dihedral angle - reference's| (degrees) over the interior edges of
            the triangles that straddle the border.
        edge_distortion: mean |length / reference length - 1| over the edges crossing it.
        dihedral_abs_deg: mean dihedral angle itself over those edges (degrees).
    """

    dihedral_deg: float
    edge_distortion: float
    dihedral_abs_deg: float


def _dihedral(v: np.ndarray, f: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    p = v[f]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    c = np.clip(np.einsum("ij,ij->i", n[pairs[:, 0]], n[pairs[:, 1]]), -1.0, 1.0)
    return np.degrees(np.arccos(c))


def _seam_sets(f: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(crossing edges (2, C), face pairs (K, 2) across the edges of straddling triangles)."""
    e = edges(f)
    cross = e[:, mask[e[0]] != mask[e[1]]]
    inside = mask[f]
    straddle = np.flatnonzero(inside.any(axis=1) & ~inside.all(axis=1))
    half = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])  # (3F, 2)
    owner = np.tile(np.arange(f.shape[0]), 3)
    key = np.sort(half, axis=1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    ks, ow = key[order], owner[order]
    same = np.all(ks[1:] == ks[:-1], axis=1)
    pairs = np.stack([ow[:-1][same], ow[1:][same]], axis=1)  # interior edges' two faces
    keep = np.isin(pairs, straddle).any(axis=1)
    return cross, pairs[keep]


def seam_metrics(verts: Any, faces: Any, mask: Any, reference: Any) -> SeamMetrics:
    """Seam of a part (``mask`` (V,) bool) on ``verts`` against ``reference`` (both (V, 3)).

    With ``reference`` the template (or mean face), an unswapped face gives the natural level of
    the numbers, a composite with a seam a higher one.
    """
    f = check_faces(faces)
    v = np.asarray(verts, dtype=np.float64)
    ref = np.asarray(reference, dtype=np.float64)
    m = np.asarray(mask, dtype=bool)
    if v.shape != ref.shape or m.shape != v.shape[:1]:
        raise ValueError(f"seam_metrics: verts {v.shape}, reference {ref.shape} and mask "
                         f"{m.shape} disagree")
    cross, pairs = _seam_sets(f, m)
    if cross.shape[1] == 0:
        raise ValueError("seam_metrics: the part has no border (mask empty or everything)")
    dv, dr = _dihedral(v, f, pairs), _dihedral(ref, f, pairs)
    lv = np.linalg.norm(v[cross[0]] - v[cross[1]], axis=1)
    lr = np.linalg.norm(ref[cross[0]] - ref[cross[1]], axis=1)
    return SeamMetrics(dihedral_deg=float(np.abs(dv - dr).mean()),
                       edge_distortion=float(np.abs(lv / lr - 1.0).mean()),
                       dihedral_abs_deg=float(dv.mean()))


class SampleStreams:
    """Reproducible random streams per training sample, for augmentations drawn in a collate.

    Called with a sample's store index ``i``, the ``k``-th call returns
    ``numpy.random.default_rng([*prefix, i, k])``: a run from scratch draws the same for every
    sample whatever the batch order (with ``num_workers=0``; each DataLoader worker keeps its own
    counts). Called with None it returns ``fallback`` (one stream in call order).
    """

    def __init__(self, prefix: Sequence[int], fallback: np.random.Generator):
        self.prefix = [int(p) for p in prefix]
        self.fallback = fallback
        self._counts: dict[int, int] = {}

    def __call__(self, index: Any) -> np.random.Generator:
        if index is None:
            return self.fallback
        i = int(index)
        k = self._counts.get(i, 0)
        self._counts[i] = k + 1
        return np.random.default_rng([*self.prefix, i, k])


class PartSwapAugment:
    """Identity mixing by parts, as an augmentation any method's training can use.

    Each face of a batch is replaced, with probability ``prob``, by a composite: the ``parts``
    of a donor face drawn from ``pool`` put onto it (with ``onto_pool=True``, its parts put onto
    the donor). With ``pool_expressions`` and per-sample ``expressions`` the donor has the same
    expression label (so a smile gets a smiling mouth), and with ``pool_identities`` and
    per-sample ``identities`` another identity, whenever the pool has such a face.

    Draws: called with ``indices`` (the store sample of each row), sample ``i``'s ``k``-th draw
    uses ``numpy.random.default_rng([seed, i, k])``, so a run from scratch is reproducible
    (with ``num_workers=0``; each DataLoader worker keeps its own counts); without ``indices``
    one generator seeded by ``seed`` is used in call order.

    As a DataLoader collate function (``Trainer(..., collate_fn=augment.collate)``) it collates
    the store's items with torch's ``default_collate`` and augments ``batch["vertices"]``.

    Args:
        faces, regions, region_names: the topology and part labels (a store's).
        pool: (P, V, 3) float faces to draw donors from.
        prob: chance that a face is replaced, in [0, 1].
        parts: the parts to swap (default all three).
        blend, fit: as :class:`PartSwapper`.
        onto_pool: put the sample's parts on the donor instead.
        pool_expressions: optional (P,) int expression ids of the pool faces.
        pool_identities: optional (P,) int identity ids of the pool faces.
        seed: int seed of the draws.

    Call with (B, V, 3) numpy or torch vertices; returns the same type, dtype and device. Cost:
    one composite of the three parts of the 6,706-vertex ICT face takes about 25 ms.
    """

    def __init__(self, faces: Any, regions: Any, region_names: Any, pool: Any, *,
                 prob: float = 0.5, parts: Any = SWAP_PARTS, blend: str = "laplacian",
                 fit: str = "affine", onto_pool: bool = False, pool_expressions: Any = None,
                 pool_identities: Any = None, seed: int = 0):
        if not (0.0 <= float(prob) <= 1.0):
            raise ValueError(f"prob: expected a probability in [0, 1], got {prob!r}")
        self.swapper = PartSwapper(faces, regions, region_names, blend=blend, fit=fit)
        self.parts = _check_parts(parts, list(self.swapper.masks), self.swapper.region_names)
        pool_arr = np.asarray(pool, dtype=np.float64)
        if pool_arr.ndim != 3 or pool_arr.shape[1:] != (self.swapper.num_vertices, 3) or not len(pool_arr):
            raise ValueError(f"pool: expected (P, {self.swapper.num_vertices}, 3) faces, got "
                             f"{pool_arr.shape}")
        self.pool = pool_arr
        self.pool_expressions = self.pool_identities = None
        for name, ids in (("pool_expressions", pool_expressions), ("pool_identities", pool_identities)):
            if ids is not None:
                arr = np.asarray(ids, dtype=np.int64).reshape(-1)
                if arr.shape != (len(pool_arr),):
                    raise ValueError(f"{name}: expected ({len(pool_arr)},), got {arr.shape}")
                setattr(self, name, arr)
        self.prob = float(prob)
        self.onto_pool = bool(onto_pool)
        self.seed = int(seed)
        self.rng = np.random.default_rng(seed)
        self._streams = SampleStreams([self.seed], self.rng)

    @classmethod
    def from_store(cls, store: Any, indices: Any = None, *, neutral_only: bool = False,
                   **kwargs: Any) -> "PartSwapAugment":
        """Pool = ``store``'s faces among ``indices`` (default all), expression-matched.

        With ``neutral_only`` the pool is the neutral faces only (no expression matching).
        """
        idx = np.arange(len(store)) if indices is None else np.asarray(indices, dtype=np.int64)
        idx = np.sort(idx)
        if neutral_only:
            neutral = idx[np.asarray(store.samples.is_neutral)[idx]]
            idx = neutral if neutral.size else idx
        else:
            kwargs.setdefault("pool_expressions", np.asarray(store.expression_ids)[idx])
        kwargs.setdefault("pool_identities", np.asarray(store.identity_ids)[idx])
        pool = np.asarray(store.vertices[idx], dtype=np.float64)
        return cls(store.faces, store.regions, store.region_names, pool, **kwargs)

    def _generator(self, index: Any) -> np.random.Generator:
        return self._streams(index)

    def draw(self, n: int, indices: Any = None, expressions: Any = None, identities: Any = None) -> np.ndarray:
        """The donors of a batch of ``n`` faces, without compositing anything.

        Args:
            n: batch size.
            indices, expressions, identities: optional (n,) store sample index, expression id
                and identity id of each face (see the class docstring).

        Returns:
            (n,) int64: the pool row of each face's donor, -1 where the face is kept.
        """
        idx, exp, ide = (None if a is None else np.asarray(a.cpu().numpy() if hasattr(a, "cpu") else a
                                                            ).reshape(-1)
                         for a in (indices, expressions, identities))
        for name, arr in (("indices", idx), ("expressions", exp), ("identities", ide)):
            if arr is not None and arr.shape != (n,):
                raise ValueError(f"PartSwapAugment: expected {n} {name}, got shape {arr.shape}")
        donors = np.full(n, -1, dtype=np.int64)
        if idx is None:  # one stream, in call order
            hit = self.rng.random(n) < self.prob
            drawn = self.rng.integers(0, self.pool.shape[0], size=n)
            donors[hit] = drawn[hit]
            return donors
        for r in range(n):
            g = self._generator(idx[r])
            if not g.random() < self.prob:
                continue
            ok = np.ones(self.pool.shape[0], dtype=bool)
            if exp is not None and self.pool_expressions is not None:
                ok &= self.pool_expressions == exp[r]
            if ide is not None and self.pool_identities is not None:
                other = ok & (self.pool_identities != ide[r])
                ok = other if other.any() else ok
            choices = np.flatnonzero(ok)
            donors[r] = (int(choices[g.integers(choices.size)]) if choices.size
                         else int(g.integers(self.pool.shape[0])))
        return donors

    def composite(self, face: Any, donor: Any) -> np.ndarray:
        """The composite of one ``face`` (V, 3) with a ``donor`` face (V, 3), as the augmentation
        makes it: the donor's parts on the face (with ``onto_pool``, the face's parts on the
        donor). (V, 3) float64."""
        return (self.swapper.swap(face, donor, self.parts) if self.onto_pool
                else self.swapper.swap(donor, face, self.parts))

    def apply(self, verts: Any, indices: Any = None, expressions: Any = None,
              identities: Any = None) -> tuple[Any, np.ndarray]:
        """:meth:`__call__` that also returns the donors of :meth:`draw` ((B,) int64 pool rows,
        -1 for faces kept), so that a method can give a composite the labels of a new identity."""
        is_torch = hasattr(verts, "detach")
        x = verts.detach().cpu().numpy() if is_torch else np.asarray(verts)
        if x.ndim != 3 or x.shape[1:] != (self.swapper.num_vertices, 3):
            raise ValueError(f"PartSwapAugment: expected (B, {self.swapper.num_vertices}, 3) "
                             f"vertices, got {tuple(x.shape)}")
        donors = self.draw(x.shape[0], indices, expressions, identities)
        out = np.array(x, dtype=np.float64)
        for r in np.flatnonzero(donors >= 0):
            out[r] = self.composite(out[r], self.pool[donors[r]])
        if is_torch:
            import torch

            return torch.as_tensor(out, dtype=verts.dtype, device=verts.device), donors
        return out.astype(x.dtype, copy=False), donors

    def __call__(self, verts: Any, indices: Any = None, expressions: Any = None,
                 identities: Any = None) -> Any:
        return self.apply(verts, indices, expressions, identities)[0]

    def collate(self, items: Sequence[dict[str, Any]]) -> dict[str, Any]:
        """Collate store items (``StoreDataset``) and augment their ``vertices``.

        The batch's labels (``identity``, ``expression``, ...) are left as they were: a composite
        is a new identity, so the batch also gets ``"part_donor"`` ((B,) int64 tensor, the pool
        row of each face's donor, -1 for faces kept) for a method to treat its labels.
        """
        from torch.utils.data import default_collate

        return self.augment(default_collate(list(items)))

    def augment(self, batch: dict[str, Any]) -> dict[str, Any]:
        """Augment a collated batch in place (``vertices``; ``index``, ``expression`` and
        ``identity`` where present) and add ``part_donor`` (see :meth:`collate`)."""
        import torch

        batch["vertices"], donors = self.apply(batch["vertices"], indices=batch.get("index"),
                                               expressions=batch.get("expression"),
                                               identities=batch.get("identity"))
        batch["part_donor"] = torch.from_numpy(donors)
        return batch


def random_pairs(store: Any, n: int, *, seed: int = 0, indices: Any = None) -> np.ndarray:
    """``n`` (a, b) pairs of neutral samples of different identities: (n, 2) int64.

    Args:
        store: the store.
        n: number of pairs.
        seed: seeds the draws.
        indices: the samples to draw from (e.g. a split's training part, so that composites made
            for training never carry a test identity's parts); all samples if None.

    Raises:
        ValueError: fewer than two identities with a neutral face among ``indices``.
    """
    pool = store.neutral_table(indices).gallery()  # one neutral per identity
    if pool.size < 2:
        raise ValueError(f"{store.path}: part swapping needs neutral faces of at least two "
                         f"identities, found {pool.size}")
    rng = np.random.default_rng(seed)
    out = np.empty((int(n), 2), dtype=np.int64)
    for k in range(int(n)):
        i, j = rng.choice(pool.size, size=2, replace=False)
        out[k] = pool[i], pool[j]
    return out


def write_swap_store(store: Any, out: Any, pairs: Any, *, parts: Any = SWAP_PARTS,
                     blend: str = "laplacian", fit: str = "affine", sequential: bool = False,
                     template_indices: Any = None, overwrite: bool = False) -> Any:
    """Write a store of composites (parts of ``a`` on ``b``) for each (a, b) of ``pairs``.

    Identity ``"<identity of a>+<identity of b>"``; expression ``"swap"`` (the composite, marked
    neutral) and with ``sequential`` also ``"seq_nose"``, ``"seq_eyes"``, ``"seq_mouth"`` (the
    template's parts put on one after the other; the template is the mean neutral face of the
    samples ``template_indices``, e.g. a split's training part, so that training targets carry no
    test identity; all the store's neutrals when None). Regions and landmarks are copied. Returns
    the new store's path.
    """
    from facefactor.data import StoreWriter

    sw = PartSwapper(store.faces, store.regions, store.region_names, blend=blend, fit=fit)
    chosen = _check_parts(parts, list(sw.masks), sw.region_names)
    p = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if p.size == 0:
        raise ValueError("no pair to swap")
    if p.min() < 0 or p.max() >= len(store):
        raise ValueError(f"pairs: sample index out of range 0..{len(store) - 1}")
    ident = np.asarray(store.samples.identity)
    template = None
    if sequential:
        neutral = np.flatnonzero(np.asarray(store.samples.is_neutral))
        if template_indices is not None:
            neutral = np.intersect1d(neutral, np.asarray(template_indices, dtype=np.int64))
            if not neutral.size:
                raise ValueError("template_indices: no neutral face among them to make the template")
        template = store.mean_face(neutral if neutral.size else None)
    names = ["swap"] + [f"seq_{q}" for q in SWAP_PARTS if q in sw.masks] if sequential else ["swap"]
    with StoreWriter(out, name=f"{store.name}-swap", faces=store.faces,
                     num_vertices=store.num_vertices, num_samples=len(p) * len(names),
                     overwrite=overwrite) as w:
        for a, b in p:
            va = np.asarray(store.vertices[a], dtype=np.float64)
            vb = np.asarray(store.vertices[b], dtype=np.float64)
            rows = (sw.sequential_targets(va, vb, template) if sequential
                    else sw.swap(va, vb, chosen)[None])
            w.add(rows, identity=f"{ident[a]}+{ident[b]}", expression=names,
                  is_neutral=[k == 0 for k in range(len(names))],
                  source=f"swap {','.join(chosen)} of sample {a} onto {b} ({blend})")
        if store.regions is not None:
            w.set_regions(store.regions, store.region_names)
        if store.landmarks is not None:
            w.set_landmarks(store.landmarks, store.landmark_names)
        w.meta["provenance"]["swap"] = {"store": str(store.path), "parts": list(chosen),
                                        "blend": blend, "fit": fit, "sequential": bool(sequential),
                                        "pairs": p.tolist()}
    return out
