"""DR-VAE training (Jiang et al. 2019, §3.4, §4.1): the training data (DR features of the
real samples and the augmented identities, their normalisation, the identity and expression
targets) and the phases, run as stages of :func:`facefactor.train.run_stages`."""

from __future__ import annotations

import functools
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Sequence

import numpy as np
import torch
from torch import Tensor

from facefactor._batching import batch_slices, batches
from facefactor._atomic import atomic_path
from facefactor.models.dr_vae_losses import phase_loss
from facefactor.models._checks import as_index_array
from facefactor.train import Stage, run_stages

if TYPE_CHECKING:
    from facefactor.models.dr_vae import DRVAE, DRVAEConfig

__all__ = ["PartSwapFeatures", "TrainingData", "feature_normalization", "fit_linear_prior", "prepare_training_data",
           "train_dr_vae"]

_CHUNK = 256  # meshes per batched DR computation
#: DR-VAE's random stream of the validation hold-out (facefactor.train.holdout).
_HOLDOUT_STREAM = 0xD7AE
_NORMALIZATIONS = ("minmax", "standard")  # the choices of DRVAEConfig.normalize


def train_dr_vae(cls: Any, store: Any, train_indices: Any, config: DRVAEConfig, run_dir: Path) -> "DRVAE":
    """The training of :meth:`facefactor.models.dr_vae.DRVAE.train_model` (``cls`` the model class)."""
    from facefactor.train import holdout, seed_everything

    config.validate()
    run_dir = Path(run_dir)
    t0 = time.perf_counter()
    idx = as_index_array(train_indices, len(store), "train_indices")
    if idx.size == 0:
        raise ValueError("dr-vae: no training samples")
    groups = np.asarray(store.samples.identity)[idx] if config.val_by == "identity" else None
    fit_idx, val_idx = holdout(idx, config.val_fraction, config.seed, _HOLDOUT_STREAM, "dr-vae", groups=groups)
    if config.part_swap > 0 and store.regions is None:
        raise ValueError(f"dr-vae: part_swap={config.part_swap} needs part labels (regions.npy) in the store")
    data = prepare_training_data(store, fit_idx, config, val_indices=val_idx)
    prep_s = time.perf_counter() - t0
    seed_everything(config.seed)  # the initial weights are a function of the seed alone
    model = cls.build(data.ref_verts, store.faces, config, center=data.center, scale=data.scale,
                      exp_target=data.exp_target)
    if config.residual == "linear":
        # on every training identity, the held-out ones included (see fit_linear_prior)
        model.set_linear_prior(fit_linear_prior(store, idx, config))
    weights = config.loss_weights()
    phase_rows = {"id": np.arange(data.num_real + data.num_augmented), "exp": np.arange(data.num_real),
                  "fusion": np.arange(data.num_real), "joint": np.arange(data.num_real)}
    phase_params = {"id": lambda: model.id_branch.parameters(), "exp": lambda: model.exp_branch.parameters(),
                    "fusion": lambda: model.fusion_net.parameters(), "joint": lambda: model.parameters()}
    has_val = data.num_val > 0
    kwargs: dict[str, Any] = {}
    if has_val:
        kwargs["val_data"] = data.val_dataset()
        if config.residual == "linear":  # keep what the model is for: its faces, in mm
            kwargs["best_metric"] = "val/e_avd"
    swap_s: list[float] = []
    if config.part_swap > 0:
        kwargs["collate_fn"] = PartSwapFeatures(store, data, model.solver, config, seconds=swap_s)
    # residual="linear": the starting model of every phase (the linear one, at first) is a candidate
    stage_cfg = {"val_start": True} if config.residual == "linear" else {}
    stages = [Stage(f"phases/{k + 1}-{phase}", data.dataset(phase_rows[phase]),
                    (phase_params[phase], config.optimizer), loss_fn=phase_loss(phase, weights),
                    config={"epochs": epochs, **stage_cfg}, restore_best=has_val,
                    trainer_kwargs={**kwargs, **({"val_fn": _validation(phase_loss(phase, weights))}
                                                 if has_val else {})})
              for k, (phase, epochs) in enumerate(config.phase_epochs().items())]
    results = run_stages(model, config, run_dir, stages)
    timings = {s.name.split("-", 1)[1]: results[s.name].wall_time_s for s in stages if s.name in results}
    model = model.cpu().eval()
    # (residual="linear" takes each face's centroid from its linear mesh: no map to fit)
    regress = config.representation == "dr" and config.centroid == "regress" and config.residual != "linear"
    if regress or config.prior == "fitted":
        rows, zi, ze = model.training_codes(data, seed=config.seed)
        if config.prior == "fitted":  # first: the centroid fit reads the prior
            model.fit_prior(zi, ze)
        if regress:
            model.fit_centroids(data, rows, zi, ze)
    doc = {"prepare_s": round(prep_s, 3), "phase_wall_s": {k: round(v, 3) for k, v in timings.items()},
           "best_epoch": {s.name.split("-", 1)[1]: results[s.name].best_epoch for s in stages
                          if s.name in results and has_val},
           **({"part_swap_s": round(sum(swap_s), 3)} if config.part_swap > 0 else {}), **data.summary()}
    with atomic_path(run_dir / "dr_vae_data.json") as tmp:
        tmp.write_text(json.dumps(doc, indent=2) + "\n")
    return model


def _validation(loss_fn: Any) -> Any:
    """A phase's validation: its loss terms and ``e_avd``, the mean vertex distance (mm) of the
    whole model's reconstructions of the validation faces (``residual="none"``: DR inverse with
    each face's own centroid, as the centroid map is fitted after training; ``"linear"``: the
    model's own decode of its codes, whose centroid is the linear mesh's)."""

    def val_fn(model: Any, batch: dict[str, Any], info: Any) -> dict[str, Any]:
        from facefactor.models.base import Codes

        loss, logs = loss_fn(model, batch, info)
        x, verts = batch["x"], batch["verts"]
        mu_id = model.branch("id", x, verts).mu
        mu_exp = model.branch("exp", x, verts).mu
        if model.linear_prior is not None:
            rec = model.decode(Codes(identity=mu_id, expression=mu_exp))
        else:
            g_id, g_exp = model.id_branch.decode(mu_id), model.exp_branch.decode(mu_exp)
            rec = model.vertices_from_features(model.fuse(g_id, g_exp), verts.mean(dim=1))
        return {"loss": loss, **logs, "e_avd": (rec.to(verts.dtype) - verts).norm(dim=-1).mean()}

    return val_fn


def fit_linear_prior(store: Any, indices: Any, config: DRVAEConfig) -> Any:
    """The linear model of ``residual="linear"``: facefactor's Euclidean linear identity +
    expression model (:class:`facefactor.models.residual.LinearPrior` of the store's vertices, mm)
    of the samples ``indices`` with the model's code sizes.

    The DR-VAE trainer passes every training sample, those its validation hold-out keeps for early
    stopping included: the untrained model is then the linear model a user would fit on the same
    split, and the held-out identities are in-sample for it, so early stopping keeps a trained
    epoch only where it beats the linear model on faces the linear model has seen (a conservative
    choice).
    """
    from facefactor.models.residual import LinearPrior

    samples = store.samples
    idx = np.sort(as_index_array(indices, len(store), "train_indices"))
    return LinearPrior.fit(store.vertices, np.asarray(samples.identity), np.asarray(samples.is_neutral), idx,
                           config.latent_id, config.latent_exp, seed=config.seed)


class _FeatureDataset(torch.utils.data.Dataset):
    """Items ``{"x", "id", "exp", "row"}`` (features (V, C) float32; ``row`` the row of
    :attr:`TrainingData.features`) of the prepared rows."""

    def __init__(self, data: "TrainingData", rows: np.ndarray, verts: np.ndarray | None = None):
        self.rows = np.asarray(rows, dtype=np.int64)
        self.feats = torch.from_numpy(data.features)
        self.exp_feats = torch.from_numpy(data.exp_features)
        self.id_row, self.exp_row = data.id_row, data.exp_row
        self.verts = None if verts is None else torch.from_numpy(np.asarray(verts, dtype=np.float32))
        # every row's face (residual="linear": the encoders' linear codes are of vertices)
        self.row_verts = None if data.verts is None else torch.from_numpy(data.verts)

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, item: int) -> dict[str, Tensor]:
        r = int(self.rows[item])
        out = {"x": self.feats[r], "id": self.feats[int(self.id_row[r])],
               "exp": self.exp_feats[int(self.exp_row[r])], "row": r}
        if self.verts is not None:
            out["verts"] = self.verts[item]
        elif self.row_verts is not None:
            out["verts"] = self.row_verts[r]
        return out


class PartSwapFeatures:
    """``part_swap``: a DataLoader collate of the prepared rows that replaces real training faces
    by part-swapped composites (Gu 2024 §4.1.4), as new identities.

    For each real training row (``row < num_real``) drawn by
    :meth:`facefactor.data.PartSwapAugment.donors` (probability ``config.part_swap``; a donor of
    the same expression and another identity among the training faces; seeded per sample), on
    vertices: the composite ``c`` = the donor's nose, eyes and mouth on the face, Laplacian-
    blended; its identity mesh = the same composite of the donor's and the face's neutrals; its
    expression mesh: for ``exp_target="mean"`` the face's own (same expression label), for
    ``"residual"`` ``c``'s DR relative to the composite neutral. The rows' features ``x``, ``id``
    (and ``exp``) are then computed as in :func:`prepare_training_data` and normalised. Augmented
    and validation rows pass unchanged. A composite neutral depends only on the two identities, so
    it is kept (its features, and for ``"residual"`` its DR solver) in a cache of about 256 MiB.

    Args:
        store: the training store (vertices, part labels).
        data: the prepared rows.
        solver: the :class:`~facefactor.geometry.dr.DRSolver` of the DR reference.
        config: ``part_swap``, ``seed``, ``representation``, ``exp_target`` and the DR settings.
        seconds: optional list each call appends its wall time to.
    """

    def __init__(self, store: Any, data: "TrainingData", solver: Any, config: DRVAEConfig,
                 seconds: list[float] | None = None):
        from facefactor.data.swap import PartSwapAugment

        self.store, self.data, self.solver, self.config = store, data, solver, config
        self.dr = config.representation == "dr"
        self.augment = PartSwapAugment.from_store(store, data.sample_index, prob=config.part_swap,
                                                  seed=config.seed)
        self.expression_ids = np.asarray(store.expression_ids)
        self.identity_ids = np.asarray(store.identity_ids)
        self.seconds = seconds
        self.center = torch.from_numpy(data.center)
        self.scale = torch.from_numpy(data.scale)
        nv, c = data.features.shape[1:]
        self._neutral = functools.lru_cache(maxsize=int(np.clip((256 << 20) // (nv * (24 + 4 * c)), 16, 65536)))(
            self._neutral_composite)

    def _neutral_composite(self, donor_row: int, own_row: int) -> tuple[Tensor, Any]:
        """Features of the composite of two identities' neutral rows (and its DR solver when the
        expression targets are relative to it)."""
        vert = lambda row: np.asarray(self.store.vertices[self.data.sample_index[row]], dtype=np.float64)  # noqa: E731
        mesh = self.augment.swapper.swap(vert(donor_row), vert(own_row), self.augment.parts)
        own = None
        if self.data.exp_target == "residual":
            if self.dr:
                from facefactor.geometry.dr import DRSolver

                own = DRSolver(mesh, np.asarray(self.store.faces, dtype=np.int64), weights=self.config.dr_weights,
                               inverse=self.config.dr_inverse)
            else:
                own = mesh
        return self._features(mesh[None])[0], own

    def _features(self, verts: np.ndarray) -> Tensor:
        raw = torch.from_numpy(self.solver.features(verts) if self.dr else verts)
        return ((raw - self.center) / self.scale).float()

    def __call__(self, items: Sequence[dict[str, Any]]) -> dict[str, Any]:
        from torch.utils.data import default_collate

        t0 = time.perf_counter()
        batch = default_collate(list(items))
        rows = batch["row"].numpy()
        real = np.flatnonzero(rows < self.data.num_real)
        sample = self.data.sample_index[rows[real]]
        donors = self.augment.draw(real.size, indices=sample, expressions=self.expression_ids[sample],
                                     identities=self.identity_ids[sample])
        hit = donors >= 0
        if hit.any():
            k, d, s = real[hit], donors[hit], sample[hit]
            swap, parts = self.augment.swapper.swap, self.augment.parts
            faces = np.asarray(self.store.vertices[np.sort(s)], dtype=np.float64)[np.argsort(np.argsort(s))]
            comp = np.stack([swap(self.augment.pool[j], f, parts) for j, f in zip(d, faces)])
            neutral = [self._neutral(int(a), int(b)) for a, b in
                       zip(self.data.id_row[d], self.data.id_row[rows[k]])]
            batch["x"][k] = self._features(comp)
            if "verts" in batch:
                batch["verts"][k] = torch.from_numpy(comp).to(batch["verts"].dtype)
            batch["id"][k] = torch.stack([f for f, _ in neutral])
            if self.data.exp_target == "residual":
                raw = np.stack([own.features(c[None])[0] if self.dr else self.data.ref_verts + c - own
                                for c, (_, own) in zip(comp, neutral)])
                batch["exp"][k] = ((torch.from_numpy(raw) - self.center) / self.scale).float()
        if self.seconds is not None:
            self.seconds.append(time.perf_counter() - t0)
        return batch


@dataclass
class TrainingData:
    """The training triplets ``(M, M_id, M_exp)`` of §3.1 as normalised features.

    Attributes:
        ref_verts: (V, 3) float64 the DR reference, the mean neutral of the training identities.
        features: (N + A, V, C) float32 normalised features: the N training samples in index
            order, then the A augmented neutrals.
        id_row: (N + A,) int64 the row of ``features`` holding each row's identity mesh (its
            identity's neutral; an augmented face is its own).
        exp_features: (E, V, C) float32 normalised expression-mesh features; the last row is the
            mean face's ``G_bar``.
        exp_row: (N + A,) int64 each row's expression mesh in ``exp_features`` (augmented
            neutrals: the mean face).
        num_real: N.
        num_augmented: A.
        center, scale: (V, C) float64 the normalisation.
        centroids: ``{"full", "id", "exp"}`` -> (N, 3) float64 vertex centroids of each sample,
            of its identity mesh and of its expression mesh (targets of the centroid maps).
        exp_target: "mean" or "residual" as used.
        sample_index: (N,) int64 the store indices of the real rows.
        num_val: W, the validation rows after the augmented ones (:attr:`val_rows`).
        val_index: (W,) int64 the store indices of the validation rows.
        val_verts: (W, V, 3) float32 their faces, mm.
        verts: (N + A + W, V, 3) float32 the face of every row of :attr:`features`, mm (kept for
            ``residual="linear"``, whose encoders start from the linear model's codes of the
            vertices; else None).
    """

    ref_verts: np.ndarray
    features: np.ndarray
    id_row: np.ndarray
    exp_features: np.ndarray
    exp_row: np.ndarray
    num_real: int
    num_augmented: int
    center: np.ndarray
    scale: np.ndarray
    centroids: dict[str, np.ndarray]
    exp_target: str
    sample_index: np.ndarray
    num_val: int = 0
    val_index: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    val_verts: np.ndarray | None = None
    info: dict[str, Any] = field(default_factory=dict)
    verts: np.ndarray | None = None

    @property
    def val_rows(self) -> np.ndarray:
        """(W,) the rows of :attr:`features` of the validation samples."""
        start = self.num_real + self.num_augmented
        return np.arange(start, start + self.num_val)

    def dataset(self, rows: np.ndarray) -> _FeatureDataset:
        """A map-style dataset over ``rows`` of :attr:`features`."""
        return _FeatureDataset(self, rows)

    def val_dataset(self) -> _FeatureDataset:
        """The validation rows, each item also with its face's ``"verts"`` (V, 3) float32 mm."""
        return _FeatureDataset(self, self.val_rows, self.val_verts)

    def summary(self) -> dict[str, Any]:
        return {"num_real": self.num_real, "num_augmented": self.num_augmented, "num_val": self.num_val,
                "exp_target": self.exp_target,
                "num_expression_targets": int(len(self.exp_features) - 1),
                "channels_per_vertex": int(self.features.shape[2]), **self.info}


def _resolve_exp_target(mode: str, identity: np.ndarray, expression: np.ndarray) -> str:
    if mode != "auto":
        return mode
    pairs = np.unique(np.stack([identity.astype(str), expression.astype(str)], 1), axis=0)
    return "mean" if len(pairs) == len(identity) else "residual"


def prepare_training_data(store: Any, train_indices: Any, config: DRVAEConfig,
                          val_indices: Any = None) -> TrainingData:
    """Features of the training triplets (§3.1, §4.1) and the DR augmentation (§3.4).

    Args:
        store: a :class:`facefactor.data.Store` (vertices, faces, samples).
        train_indices: (N,) training sample indices.
        config: the representation, augmentation, targets and normalisation settings.
        val_indices: optional (W,) validation samples: their triplets are appended after the
            augmented rows (:attr:`TrainingData.val_rows`), with the training reference,
            normalisation and expression targets (nothing about them enters those).

    Returns:
        :class:`TrainingData`.

    Raises:
        ValueError: for no samples, a training (or validation) identity without a neutral
            sample, or (``exp_target="mean"``) a validation expression no training sample has.
    """
    from facefactor.geometry.dr import IDENTITY_FEATURE, DRSolver
    from facefactor.models.dr_augment import augment_identities
    from facefactor.models.linear import reference_neutrals

    t0 = time.perf_counter()
    idx = np.sort(as_index_array(train_indices, len(store), "train_indices"))
    if idx.size == 0:
        raise ValueError("dr-vae: no training samples")
    samples = store.samples
    identity = np.asarray(samples.identity)[idx]
    expression = np.asarray(samples.expression)[idx]
    train_ids, neutral_index, row_identity = reference_neutrals(np.asarray(samples.identity), samples.is_neutral, idx)
    faces = np.asarray(store.faces, dtype=np.int64)
    nv = int(store.vertices.shape[1])
    verts = np.empty((idx.size, nv, 3), dtype=np.float64)
    for sl in batch_slices(idx.size, _CHUNK):
        verts[sl] = store.vertices[idx[sl]]
    neutral_pos = np.searchsorted(idx, neutral_index)  # rows of each identity's neutral
    id_row = neutral_pos[row_identity]
    ref = verts[neutral_pos].mean(axis=0)
    dr = config.representation == "dr"
    c = 9 if dr else 3
    need_solver = dr or config.augment > 0
    solver = DRSolver(ref, faces, weights=config.dr_weights, inverse=config.dr_inverse,
                      gao_weight=config.dr_gao_weight) if need_solver else None

    def feats_of(v: np.ndarray) -> np.ndarray:
        out = np.empty(v.shape[:2] + (c,), dtype=np.float32)
        for sl in batch_slices(len(v), _CHUNK):
            out[sl] = solver.features(v[sl]) if dr else v[sl]
        return out

    n = idx.size
    real = feats_of(verts)
    mean_raw = np.broadcast_to(IDENTITY_FEATURE, (nv, 9)) if dr else ref
    centroid = verts.mean(axis=1)
    exp_target = _resolve_exp_target(config.exp_target, identity, expression)
    labels = None
    if exp_target == "mean":
        from facefactor.data.tables import group_means

        by_exp = group_means(verts, expression.astype(str))  # the mean face of each expression
        labels, exp_row, exp_meshes = by_exp.labels, by_exp.group, by_exp.means
        exp_raw = feats_of(exp_meshes)
        exp_centroid = group_means(centroid, expression.astype(str)).means[exp_row]
    else:
        exp_row = np.arange(n)
        if dr:
            exp_raw = _own_neutral_features(verts, row_identity, verts[neutral_pos], faces, config)
        else:
            exp_raw = (ref + verts - verts[id_row]).astype(np.float32)
        exp_centroid = ref.mean(axis=0) + centroid - centroid[id_row]
    exp_raw = np.concatenate([exp_raw, mean_raw[None].astype(np.float32)])
    mean_row = len(exp_raw) - 1

    val = _validation_rows(store, val_indices, train_ids, neutral_pos, verts, feats_of, exp_target, labels,
                           faces, ref, config)
    aug = np.zeros((0, nv, c), dtype=np.float32)
    if config.augment > 0:
        neutral_dr = real[neutral_pos].astype(np.float64) if dr else solver.features(verts[neutral_pos])
        made = augment_identities(solver, neutral_dr, config.augment, config.augment_m,
                                  r_range=config.augment_r, seed=config.seed)
        aug = feats_of(made.vertices)
    a = len(aug)
    w = len(val.index)
    row_verts = None
    if config.residual == "linear":
        row_verts = np.concatenate([verts.astype(np.float32),
                                    made.vertices.astype(np.float32) if a else np.zeros((0, nv, 3), np.float32),
                                    val.verts])
    features = np.concatenate([real, aug, val.features]) if a or w else real
    del real, aug
    center, scale = feature_normalization([features[:n + a], exp_raw], config.normalize, config.bound)
    for sl in batch_slices(len(features), _CHUNK):
        features[sl] = (features[sl] - center) / scale
    exp_raw = np.concatenate([exp_raw, val.exp_raw]) if len(val.exp_raw) else exp_raw
    exp_features = ((exp_raw - center) / scale).astype(np.float32)
    # validation rows: after the augmented ones; their identity meshes are training rows (an
    # identity of both parts) or their own rows; their expression meshes follow the mean face's row
    val_id_row = np.where(val.id_row < 0, n + a + val.own_row, neutral_pos[np.maximum(val.id_row, 0)])
    val_exp_row = np.where(val.exp_row < 0, mean_row + np.cumsum(val.exp_row < 0), val.exp_row)
    return TrainingData(
        ref_verts=ref, features=features,
        id_row=np.concatenate([id_row, n + np.arange(a), val_id_row]).astype(np.int64),
        exp_features=exp_features,
        exp_row=np.concatenate([exp_row, np.full(a, mean_row), val_exp_row]).astype(np.int64),
        num_real=n, num_augmented=a, center=center, scale=scale,
        centroids={"full": centroid, "id": centroid[id_row], "exp": exp_centroid},
        exp_target=exp_target, sample_index=idx, num_val=w, val_index=val.index, val_verts=val.verts,
        info={"num_identities": int(len(neutral_pos)), "features_s": round(time.perf_counter() - t0, 3)},
        verts=row_verts)


def _own_neutral_features(verts: np.ndarray, group: np.ndarray, neutrals: np.ndarray, faces: np.ndarray,
                          config: DRVAEConfig) -> np.ndarray:
    """DR features (m, V, 9) float32 of ``verts`` (m, V, 3), each relative to its own neutral
    ``neutrals[group]`` (the expression targets of ``exp_target="residual"``)."""
    from facefactor.geometry.dr import DRSolver

    out = np.empty(verts.shape[:2] + (9,), dtype=np.float32)
    for g in np.unique(group):
        rows = np.flatnonzero(group == g)
        own = DRSolver(neutrals[g], faces, weights=config.dr_weights, inverse=config.dr_inverse)
        for block in batches(rows, _CHUNK):
            out[block] = own.features(verts[block])
    return out


@dataclass
class _ValidationRows:
    """Raw features of the validation samples and where their targets are (see
    :func:`prepare_training_data`): ``id_row`` the training identity (-1: none, then ``own_row``
    is the validation row of its own neutral); ``exp_row`` the training expression target (-1:
    its own, in ``exp_raw``, in order)."""

    index: np.ndarray
    verts: np.ndarray
    features: np.ndarray
    id_row: np.ndarray
    own_row: np.ndarray
    exp_row: np.ndarray
    exp_raw: np.ndarray


def _validation_rows(store: Any, val_indices: Any, train_ids: np.ndarray, neutral_pos: np.ndarray,
                     verts: np.ndarray, feats_of: Callable[[np.ndarray], np.ndarray], exp_target: str,
                     labels: np.ndarray | None, faces: np.ndarray, ref: np.ndarray,
                     config: DRVAEConfig) -> _ValidationRows:
    from facefactor.models.linear import reference_neutrals

    nv, c = int(store.vertices.shape[1]), 9 if config.representation == "dr" else 3
    empty = np.zeros((0, nv, c), dtype=np.float32)
    none = np.zeros(0, dtype=np.int64)
    if val_indices is None or len(val_indices) == 0:
        return _ValidationRows(none, np.zeros((0, nv, 3), dtype=np.float32), empty, none, none, none, empty)
    vidx = np.sort(as_index_array(val_indices, len(store), "val_indices"))
    samples = store.samples
    identity = np.asarray(samples.identity)
    vverts = np.empty((vidx.size, nv, 3), dtype=np.float64)
    for sl in batch_slices(vidx.size, _CHUNK):
        vverts[sl] = store.vertices[vidx[sl]]
    known = {str(name): k for k, name in enumerate(train_ids)}
    id_row = np.array([known.get(str(i), -1) for i in identity[vidx]], dtype=np.int64)
    own_row = np.zeros(vidx.size, dtype=np.int64)
    neutral = np.empty_like(vverts)  # each validation sample's neutral (targets of "residual")
    neutral[id_row >= 0] = verts[neutral_pos[id_row[id_row >= 0]]]
    new = np.flatnonzero(id_row < 0)
    if new.size:
        _, new_neutral, new_group = reference_neutrals(identity, samples.is_neutral, vidx[new])
        own_row[new] = np.searchsorted(vidx, new_neutral)[new_group]
        neutral[new] = vverts[own_row[new]]
    if exp_target == "mean":
        names = np.asarray(samples.expression)[vidx].astype(str)
        pos = np.searchsorted(labels, names).clip(0, len(labels) - 1)
        unknown = labels[pos] != names
        if unknown.any():
            raise ValueError(f"dr-vae: validation sample {int(vidx[unknown][0])} has expression "
                             f"{names[unknown][0]!r}, which no training sample has (exp_target=mean needs "
                             f"its training mean); hold out whole identities (val_by=identity) or use "
                             f"exp_target=residual")
        exp_row, exp_raw = pos.astype(np.int64), empty
    else:
        exp_row = np.full(vidx.size, -1, dtype=np.int64)
        if config.representation == "dr":  # one DR solver per identity's neutral
            _, first, group = np.unique(identity[vidx], return_index=True, return_inverse=True)
            exp_raw = _own_neutral_features(vverts, group, neutral[first], faces, config)
        else:
            exp_raw = (ref + vverts - neutral).astype(np.float32)
    return _ValidationRows(vidx, vverts.astype(np.float32), feats_of(vverts), id_row, own_row, exp_row, exp_raw)


def feature_normalization(blocks: Sequence[np.ndarray], kind: str = "minmax", bound: float = 0.95,
                          floor: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Per-feature affine normalisation ``x_n = (x - center) / scale`` from training features.

    Args:
        blocks: arrays (N_k, V, C) of raw features (all of them define the statistics).
        kind: ``"minmax"``: ``center = (max + min) / 2``, ``scale = (max - min) / (2 bound)``, so the
            training range maps to [-bound, bound] (Jiang et al.'s release); ``"standard"``: the
            mean and the (population) standard deviation.
        bound: see ``kind``.
        floor: each scale is raised to at least ``floor`` times its channel's mean scale (and 1e-8).

    Returns:
        ``(center, scale)``, each (V, C) float64.

    Raises:
        ValueError: for no samples or an unknown kind.
    """
    if kind not in _NORMALIZATIONS:
        raise ValueError(f"expected normalize in {_NORMALIZATIONS}, got {kind!r}")
    blocks = [b for b in blocks if len(b)]
    if not blocks:
        raise ValueError("feature_normalization: no samples")
    shape = blocks[0].shape[1:]
    if kind == "minmax":
        lo = np.full(shape, np.inf)
        hi = np.full(shape, -np.inf)
        for b in blocks:
            lo = np.minimum(lo, b.min(axis=0))
            hi = np.maximum(hi, b.max(axis=0))
        center, scale = 0.5 * (hi + lo), (hi - lo) / (2.0 * bound)
    else:
        n = sum(len(b) for b in blocks)
        center = sum(b.sum(axis=0, dtype=np.float64) for b in blocks) / n
        var = sum(((b - center) ** 2).sum(axis=0) for b in blocks) / n
        scale = np.sqrt(var)
    lower = np.maximum(floor * scale.mean(axis=0, keepdims=True), 1e-8)
    return center.astype(np.float64), np.maximum(scale, lower).astype(np.float64)
