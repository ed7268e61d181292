"""CoMA training (Ranjan et al. 2018, §4): the per-vertex normalisation statistics of the training
meshes, an optional validation hold-out and one :class:`facefactor.train.Trainer` stage."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from torch import Tensor

from facefactor._batching import batches
from facefactor.models.coma_losses import coma_loss
from facefactor.models.residual import recipe_collate

if TYPE_CHECKING:
    from facefactor.models.coma import Coma, ComaConfig

__all__ = ["normalization_stats", "train_coma"]

#: CoMA's random stream of the validation hold-out (facefactor.train.holdout).
_HOLDOUT_STREAM = 0xC0FA

def train_coma(cls: Any, store: Any, train_indices: Any, config: ComaConfig, run_dir: Path) -> "Coma":
    """The training of :meth:`facefactor.models.coma.Coma.train_model` (``cls`` the model class)."""
    from facefactor.models._checks import as_index_array
    from facefactor.train import Stage, holdout, restore_best, run_stages, seed_everything

    config.validate()
    seed_everything(config.seed)  # the initial weights are a function of the seed alone
    idx = as_index_array(train_indices, len(store), "train_indices")
    if idx.size < 1:
        raise ValueError("coma: no training samples")
    groups = store.samples.identity[idx] if config.val_by == "identity" else None
    fit_idx, val_idx = holdout(idx, config.val_fraction, config.seed, _HOLDOUT_STREAM, "coma", groups=groups)
    # residual="linear": PCA-L (and the normalisation it is expressed in) of ALL the training meshes,
    # as facefactor's PCA model of the same split; the networks learn on fit_idx and are stopped
    # on val_idx. The held-out identities are then in-sample for PCA, so a trained epoch is chosen
    # only where it beats PCA on them (conservative: the selection can only favour the prior).
    prior_idx = idx if config.residual == "linear" else fit_idx
    mean, std = normalization_stats(store.vertices, prior_idx)
    model = cls.build(mean, store.faces, config, mean=mean, std=std)
    if config.residual == "linear":
        from facefactor.models.pca import RowSource, principal_components

        # where the data's rank is below the latent size, the extra code entries are the networks' own
        pca = principal_components(RowSource(store.vertices, prior_idx), config.latent, truncate=True)
        k = pca.basis.shape[1]
        basis = np.zeros((pca.basis.shape[0], config.latent))
        basis[:, :k] = pca.basis
        sd = np.ones(config.latent)
        sd[:k] = np.sqrt(pca.sq_singular / max(pca.n - 1, 1))
        model.set_linear_basis(basis, sd)
    loss_kind = config.loss

    def loss_fn(m: "Coma", batch: dict[str, Any], info: Any) -> tuple[Tensor, dict[str, Tensor]]:
        return coma_loss(m, batch["vertices"], loss_kind)

    has_val = val_idx.size > 0
    kwargs: dict[str, Any] = {"val_data": store.torch_dataset(val_idx) if has_val else None}
    collate = recipe_collate(store, fit_idx, config, "coma")  # part_swap, new_ids
    if collate is not None:
        kwargs["collate_fn"] = collate
    # residual="linear": the untrained model is PCA-L, a candidate of the early stopping (epoch 0)
    stage = Stage("", store.torch_dataset(fit_idx), (model.parameters, config.optimizer), loss_fn=loss_fn,
                  trainer_kwargs=kwargs, config={"val_start": has_val and config.residual == "linear"})
    result = run_stages(model, config, run_dir, [stage])[""]
    restore_best(model, run_dir, result, has_val and config.keep_best)
    return model.cpu().eval()


def normalization_stats(vertices: Any, indices: Any, chunk: int = 1024) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex mean and standard deviation over samples, read in chunks (memmap friendly).

    Args:
        vertices: (N, V, 3) float array (e.g. a store's memory-mapped vertices).
        indices: (n,) sample indices, n >= 1.
        chunk: samples read at once.

    Returns:
        ``(mean, std)``: (V, 3) float64 each; ``std`` is the population standard deviation.
    """
    idx = np.asarray(indices, dtype=np.int64)
    if idx.size == 0:
        raise ValueError("normalization_stats: no samples")
    total = np.zeros(vertices.shape[1:], dtype=np.float64)
    for block in batches(idx, chunk):
        total += np.asarray(vertices[np.sort(block)], dtype=np.float64).sum(0)
    mean = total / idx.size
    sq = np.zeros_like(total)
    for block in batches(idx, chunk):
        block = np.asarray(vertices[np.sort(block)], dtype=np.float64) - mean
        sq += (block * block).sum(0)
    return mean, np.sqrt(sq / idx.size)
