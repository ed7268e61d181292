"""DR-VAE training (Jiang et al. 2019, §3.4, §4.1): the training data (DR features of the
real samples and the augmented identities, their normalisation, the identity and expression
targets) and the phases, run as stages of :func:`facefactor.train.run_stages`."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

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

__all__ = ["TrainingData", "feature_normalization", "prepare_training_data", "train_dr_vae"]

_CHUNK = 256  # meshes per batched DR computation
_NORMALIZATIONS = ("minmax", "standard")  # the choices of DRVAEConfig.normalize


def train_dr_vae(cls: Any, store: Any, train_indices: Any, config: DRVAEConfig, run_dir: Path) -> "DRVAE":
    """The training of :meth:`facefactor.models.dr_vae.DRVAE.train_model` (``cls`` the model class)."""
    config.validate()
    run_dir = Path(run_dir)
    t0 = time.perf_counter()
    data = prepare_training_data(store, train_indices, config)
    prep_s = time.perf_counter() - t0
    model = cls.build(data.ref_verts, store.faces, config, center=data.center, scale=data.scale,
                      exp_target=data.exp_target)
    weights = config.loss_weights()
    phase_rows = {"id": np.arange(data.num_real + data.num_augmented), "exp": np.arange(data.num_real),
                  "fusion": np.arange(data.num_real), "joint": np.arange(data.num_real)}
    phase_params = {"id": lambda: model.id_branch.parameters(), "exp": lambda: model.exp_branch.parameters(),
                    "fusion": lambda: model.fusion_net.parameters(), "joint": lambda: model.parameters()}
    stages = [Stage(f"phases/{k + 1}-{phase}", data.dataset(phase_rows[phase]),
                    (phase_params[phase], config.optimizer), loss_fn=phase_loss(phase, weights),
                    config={"epochs": epochs})
              for k, (phase, epochs) in enumerate(config.phase_epochs().items())]
    results = run_stages(model, config, run_dir, stages)
    timings = {s.name.split("-", 1)[1]: results[s.name].wall_time_s for s in stages if s.name in results}
    model = model.cpu().eval()
    regress = config.representation == "dr" and config.centroid == "regress"
    if regress or config.prior == "fitted":
        rows, zi, ze = model.training_codes(data, seed=config.seed)
        if config.prior == "fitted":  # first: the centroid fit reads the prior
            model.fit_prior(zi, ze)
        if regress:
            model.fit_centroids(data, rows, zi, ze)
    doc = {"prepare_s": round(prep_s, 3), "phase_wall_s": {k: round(v, 3) for k, v in timings.items()},
           **data.summary()}
    with atomic_path(run_dir / "dr_vae_data.json") as tmp:
        tmp.write_text(json.dumps(doc, indent=2) + "\n")
    return model


class _FeatureDataset(torch.utils.data.Dataset):
    """Items ``{"x", "id", "exp"}`` (each (V, C) float32) of the prepared training rows."""

    def __init__(self, data: "TrainingData", rows: np.ndarray):
        self.rows = np.asarray(rows, dtype=np.int64)
        self.feats = torch.from_numpy(data.features)
        self.exp_feats = torch.from_numpy(data.exp_features)
        self.id_row, self.exp_row = data.id_row, data.exp_row

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, item: int) -> dict[str, Tensor]:
        r = int(self.rows[item])
        return {"x": self.feats[r], "id": self.feats[int(self.id_row[r])],
                "exp": self.exp_feats[int(self.exp_row[r])]}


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
    info: dict[str, Any] = field(default_factory=dict)

    def dataset(self, rows: np.ndarray) -> _FeatureDataset:
        """A map-style dataset over ``rows`` of :attr:`features`."""
        return _FeatureDataset(self, rows)

    def summary(self) -> dict[str, Any]:
        return {"num_real": self.num_real, "num_augmented": self.num_augmented, "exp_target": self.exp_target,
                "num_expression_targets": int(len(self.exp_features) - 1),
                "channels_per_vertex": int(self.features.shape[2]), **self.info}


def _resolve_exp_target(mode: str, identity: np.ndarray, expression: np.ndarray) -> str:
    if mode != "auto":
        return mode
    pairs = np.unique(np.stack([identity.astype(str), expression.astype(str)], 1), axis=0)
    return "mean" if len(pairs) == len(identity) else "residual"


def prepare_training_data(store: Any, train_indices: Any, config: DRVAEConfig) -> TrainingData:
    """Features of the training triplets (§3.1, §4.1) and the DR augmentation (§3.4).

    Args:
        store: a :class:`facefactor.data.Store` (vertices, faces, samples).
        train_indices: (N,) training sample indices.
        config: the representation, augmentation, targets and normalisation settings.

    Returns:
        :class:`TrainingData`.

    Raises:
        ValueError: for no samples or a training identity without a neutral sample.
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
    _, neutral_index, row_identity = reference_neutrals(np.asarray(samples.identity), samples.is_neutral, idx)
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
    if exp_target == "mean":
        labels, exp_row = np.unique(expression.astype(str), return_inverse=True)
        sums = np.zeros((len(labels), nv, 3))
        np.add.at(sums, exp_row, verts)
        counts = np.bincount(exp_row, minlength=len(labels)).astype(np.float64)
        exp_meshes = sums / counts[:, None, None]
        exp_raw = feats_of(exp_meshes)
        exp_centroid = (np.stack([np.bincount(exp_row, weights=centroid[:, k]) for k in range(3)], 1)
                        / counts[:, None])[exp_row]
    else:
        exp_row = np.arange(n)
        if dr:
            exp_raw = np.empty((n, nv, 9), dtype=np.float32)
            for i, pos in enumerate(neutral_pos):
                rows = np.flatnonzero(row_identity == i)
                own = DRSolver(verts[pos], faces, weights=config.dr_weights, inverse=config.dr_inverse)
                for block in batches(rows, _CHUNK):
                    exp_raw[block] = own.features(verts[block])
        else:
            exp_raw = (ref + verts - verts[id_row]).astype(np.float32)
        exp_centroid = ref.mean(axis=0) + centroid - centroid[id_row]
    exp_raw = np.concatenate([exp_raw, mean_raw[None].astype(np.float32)])
    mean_row = len(exp_raw) - 1

    aug = np.zeros((0, nv, c), dtype=np.float32)
    if config.augment > 0:
        neutral_dr = real[neutral_pos].astype(np.float64) if dr else solver.features(verts[neutral_pos])
        made = augment_identities(solver, neutral_dr, config.augment, config.augment_m,
                                  r_range=config.augment_r, seed=config.seed)
        aug = feats_of(made.vertices)
    a = len(aug)
    features = np.concatenate([real, aug]) if a else real
    del real, aug
    center, scale = feature_normalization([features, exp_raw], config.normalize, config.bound)
    for sl in batch_slices(len(features), _CHUNK):
        features[sl] = (features[sl] - center) / scale
    exp_features = ((exp_raw - center) / scale).astype(np.float32)
    return TrainingData(
        ref_verts=ref, features=features, id_row=np.concatenate([id_row, n + np.arange(a)]).astype(np.int64),
        exp_features=exp_features, exp_row=np.concatenate([exp_row, np.full(a, mean_row)]).astype(np.int64),
        num_real=n, num_augmented=a, center=center, scale=scale,
        centroids={"full": centroid, "id": centroid[id_row], "exp": exp_centroid},
        exp_target=exp_target, sample_index=idx,
        info={"num_identities": int(len(neutral_pos)), "features_s": round(time.perf_counter() - t0, 3)})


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
