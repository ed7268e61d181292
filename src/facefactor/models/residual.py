"""``residual="linear"``: a neural method built on top of the closed-form linear model.

Not in any of the seed papers (issue 17 of the project; ``residual="none"`` keeps each paper's
model as published). With 140 training identities no mesh network trained for minutes on a CPU
relearns what the linear identity + expression model gives in closed form (docs/benchmarks.md,
leaderboard); so instead of relearning it, a method with ``residual="linear"``:

- fits :class:`LinearPrior`, the linear model of :mod:`facefactor.models.linear` (identity PCA of
  the training neutrals, expression PCA of the offsets from each sample's own neutral), on the
  same training split, on vertices (DR-VAE adds its residuals in DR feature space to the DR
  features of the prior's meshes: :mod:`facefactor.models.dr_vae`);
- adds its encoders' outputs to the prior's standardised least-squares codes
  (``z = c_lin / sd + enc(x)``), and its decoders' outputs to the prior's mesh of the codes
  (``x = mean + B_id (sd_id z_id) + B_exp (sd_exp z_exp) + dec(z)``);
- starts every residual's last layer at zero, so the untrained model *is* the linear model;
  training, with early stopping on held-out identities, learns only what it misses.

Where a method's code is larger than the prior's rank (e.g. 40-mode synthetic identities and a
50-d identity code), the extra entries have no linear direction and are the networks' own; where
it is smaller, the prior keeps its leading components.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor, nn

from facefactor.train.trainer import TrainConfig

__all__ = ["RESIDUALS", "VAL_BY", "LinearPrior", "RecipeConfig", "check_residual_optimizer", "offset_rms",
           "recipe_collate", "zero_last_layer"]

#: The values of every method's ``residual`` config key.
RESIDUALS = ("none", "linear")
#: What ``val_fraction`` holds out.
VAL_BY = ("sample", "identity")


@dataclass
class RecipeConfig(TrainConfig):
    """The shared loop's settings (:class:`TrainConfig`) plus the switches of the training recipe
    that every neural method has (CoMA, DR-VAE, VAE-GAN, SAE-cGAN), validated once here.

    Attributes:
        residual: ``"none"`` (the paper's model) or ``"linear"`` (built on the closed-form linear
            model of the training split; see the module docstring and each method's).
        val_fraction: share of the training samples held out for validation (chosen by
            ``seed``); with validation the returned model is the best one on it.
        val_by: what ``val_fraction`` holds out: ``"sample"`` (random faces) or ``"identity"``
            (whole identities, so that early stopping measures generalisation to new faces).
        part_swap: probability that a training face is replaced, batch by batch, by a composite
            with the nose, eyes and mouth of another training identity's face of the same
            expression, Laplacian-blended (:class:`facefactor.data.PartSwapAugment`, Gu 2024
            §4.1.4); 0 for none; needs part labels.
        new_ids: probability that a training face is replaced, batch by batch, by its expression
            carried by deformation transfer onto one of 64 new identities drawn once from the
            training neutrals (:class:`facefactor.data.augment.IdentityAugment`; Jiang et al.
            2019 §3.4 augment the same way in DR space); 0 for none. Wired for the methods whose
            class sets ``new_ids_wired`` (CoMA, SAE-cGAN); the others refuse it.
        new_ids_kind: how the new identities are made: ``"linear"`` (samples of the linear
            identity model of the training neutrals) or ``"interpolate"`` (between two of them).
    """

    #: whether the method's training wires ``new_ids`` (a class attribute, not a config key)
    new_ids_wired: ClassVar[bool] = False

    residual: str = "none"
    val_fraction: float = 0.0
    val_by: str = "sample"
    part_swap: float = 0.0
    new_ids: float = 0.0
    new_ids_kind: str = "linear"

    def validate(self) -> None:
        super().validate()
        if self.residual not in RESIDUALS:
            raise ValueError(f"config residual: expected one of {list(RESIDUALS)}, got {self.residual!r}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"config val_fraction: expected a value in [0, 1), got {self.val_fraction}")
        if self.val_by not in VAL_BY:
            raise ValueError(f"config val_by: expected 'sample' or 'identity', got {self.val_by!r}")
        if not 0.0 <= self.part_swap <= 1.0:
            raise ValueError(f"config part_swap: expected a probability in [0, 1], got {self.part_swap}")
        if not 0.0 <= self.new_ids <= 1.0:
            raise ValueError(f"config new_ids: expected a probability in [0, 1], got {self.new_ids}")
        if self.new_ids > 0 and not self.new_ids_wired:
            raise ValueError(f"config new_ids: {type(self).__name__}'s training has no new-identity augmentation "
                             f"(CoMA and SAE-cGAN have it); use new_ids=0")
        from facefactor.data.augment import IDENTITY_KINDS

        if self.new_ids_kind not in IDENTITY_KINDS:
            raise ValueError(f"config new_ids_kind: expected one of {list(IDENTITY_KINDS)}, got {self.new_ids_kind!r}")
        if self.residual == "linear":
            check_residual_optimizer(self.optimizer)


def recipe_collate(store: Any, indices: Any, config: RecipeConfig, method: str) -> Any:
    """The training collate function of a recipe's augmentations, or None (the DataLoader's).

    ``config.part_swap`` (:class:`facefactor.data.PartSwapAugment` of the faces ``indices``, same
    expression) and then ``config.new_ids`` (:class:`facefactor.data.augment.IdentityAugment` of
    their identities; composites are left alone), each seeded by ``config.seed``. Batches get
    ``part_donor`` / ``new_identity`` (-1 for faces kept) for the method's labels.

    Raises:
        ValueError: ``part_swap`` on a store without part labels (names ``method``).
    """
    from facefactor.data.augment import IdentityAugment, chain_collate

    swap = ids = None
    if config.part_swap > 0:
        from facefactor.data.swap import PartSwapAugment

        if store.regions is None:
            raise ValueError(f"{method}: part_swap={config.part_swap} needs part labels (regions.npy) in the store")
        swap = PartSwapAugment.from_store(store, indices, prob=config.part_swap, seed=config.seed)
    if config.new_ids > 0:
        ids = IdentityAugment.from_store(store, indices, kind=config.new_ids_kind, prob=config.new_ids,
                                         seed=config.seed)
    return chain_collate(swap, ids)


def check_residual_optimizer(optimizer: Any) -> None:
    """Refuse Adam with coupled L2 weight decay for a residual model.

    Every layer upstream of a zero-initialised last layer gets no gradient from the data until
    that layer has grown; under Adam an L2 term is normalised like any gradient, so each such
    weight moves by about ``lr`` per step towards zero and the whole branch is gone after a few
    hundred steps (measured: CoMA ``residual=linear``, Adam 1e-3 with CoMA's weight decay 5e-4,
    every decoder weight below 1e-24 after 8 epochs, the training loss flat). Decoupled decay
    (``adamw``) shrinks weights by ``lr * weight_decay`` of themselves per step instead.

    Args:
        optimizer: an :class:`facefactor.train.trainer.OptimizerConfig` (the one of the
            networks the residual is; a GAN's discriminator optimizer is not checked).
    """
    if optimizer.name == "adam" and optimizer.weight_decay > 0:
        raise ValueError(f"config optimizer: residual=linear with optimizer.name=adam and weight_decay="
                         f"{optimizer.weight_decay} decays the zero-started residual to nothing; use "
                         f"optimizer.name=adamw (decoupled decay) or optimizer.weight_decay=0")


def offset_rms(vertices: Any, indices: Any, mean: Any, chunk: int = 256) -> float:
    """The root mean square of the offsets of ``vertices[indices]`` from ``mean``, over samples,
    vertices and coordinates, read in chunks (memmap friendly).

    Args:
        vertices: (N, V, 3) float array (e.g. a store's memory-mapped vertices).
        indices: (n,) sample indices, n >= 1 (in the order given; sort them for a memmap).
        mean: (V, 3) float, e.g. the training mean face.
        chunk: samples read at once.

    Returns:
        ``sqrt(mean (x - mean)^2)`` in the unit of ``vertices`` (float64 sums).
    """
    from facefactor._batching import batches

    idx = np.asarray(indices, dtype=np.int64)
    mean = np.asarray(mean, dtype=np.float64)
    if idx.size == 0:
        raise ValueError("offset_rms: no samples")
    sq = sum(float(((np.asarray(vertices[block], dtype=np.float64) - mean) ** 2).sum())
             for block in batches(idx, chunk))
    return float(np.sqrt(sq / (idx.size * mean.size)))


def zero_last_layer(module: nn.Module) -> None:
    """Zero the weights and biases of the last parameterised submodule of ``module`` (in
    registration order), so a residual branch starts as the zero function."""
    last = None
    for sub in module.modules():
        if any(True for _ in sub.parameters(recurse=False)):
            last = sub
    if last is None:
        raise ValueError(f"zero_last_layer: {type(module).__name__} has no parameters")
    for p in last.parameters(recurse=False):
        nn.init.zeros_(p)


class LinearPrior(nn.Module):
    """The linear identity + expression model on flat features, as buffers (float32).

    Buffers: ``mean`` (D,), ``basis_id`` (D, L_id), ``basis_exp`` (D, L_exp), ``pinv``
    (L_id + L_exp, D) the pseudo-inverse of the stacked basis, ``sd_id`` (L_id,), ``sd_exp``
    (L_exp,) the standard deviations of the training codes (1 on padded entries, whose basis
    columns are zero). Codes are in units of ``sd``: ``z = 0`` is the mean neutral face.
    """

    def __init__(self, dim: int, latent_id: int, latent_exp: int):
        super().__init__()
        if dim < 1 or latent_id < 1 or latent_exp < 1:
            raise ValueError(f"LinearPrior: expected dim, latent_id, latent_exp >= 1, got {dim}, {latent_id}, "
                             f"{latent_exp}")
        self.dim, self.latent_id, self.latent_exp = int(dim), int(latent_id), int(latent_exp)
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("basis_id", torch.zeros(dim, latent_id))
        self.register_buffer("basis_exp", torch.zeros(dim, latent_exp))
        self.register_buffer("pinv", torch.zeros(latent_id + latent_exp, dim))
        self.register_buffer("sd_id", torch.ones(latent_id))
        self.register_buffer("sd_exp", torch.ones(latent_exp))

    @classmethod
    def fit(cls, features: Any, identity: Any, is_neutral: Any, indices: Any, latent_id: int,
            latent_exp: int, seed: int = 0) -> "LinearPrior":
        """The linear model of ``features[indices]`` with the method's code sizes.

        Args:
            features: (N, D) or (N, V, 3) float array or memmap (vertices in mm, or any flat
                per-sample feature such as DR features); D must be a multiple of 3.
            identity: (N,) identity label per sample.
            is_neutral: (N,) bool; every training identity needs a neutral.
            indices: (n,) training sample indices.
            latent_id, latent_exp: the method's code sizes; the prior is padded or truncated to them.
            seed: seeds the randomized PCA solver.
        """
        import warnings

        from facefactor.models.linear import LinearConfig, LinearModel

        shape = tuple(features.shape)
        if len(shape) == 2:
            if shape[1] % 3:
                raise ValueError(f"LinearPrior.fit: feature size {shape[1]} is not a multiple of 3")
            view = features.reshape(shape[0], shape[1] // 3, 3)
        elif len(shape) == 3 and shape[2] == 3:
            view = features
        else:
            raise ValueError(f"LinearPrior.fit: expected features of shape (N, D) or (N, V, 3), got {shape}")
        dim = int(np.prod(view.shape[1:]))
        n_ids = len(np.unique(np.asarray(identity)[np.asarray(indices)]))
        config = LinearConfig(latent_id=max(1, min(latent_id, n_ids - 1)), latent_exp=latent_exp, seed=seed)
        with warnings.catch_warnings():  # a rank below latent_id is expected here: the extra entries are padded
            warnings.simplefilter("ignore", UserWarning)
            lin = LinearModel.fit(view, np.zeros((1, 3), dtype=np.int64), identity, is_neutral, config, indices,
                                  truncate_exp=True)
        return cls.from_linear(lin, latent_id, latent_exp)

    @classmethod
    def from_linear(cls, lin: Any, latent_id: int, latent_exp: int) -> "LinearPrior":
        """The prior of a fitted :class:`facefactor.models.linear.LinearModel`, padded or
        truncated to ``latent_id`` / ``latent_exp`` entries."""
        dim = int(lin.mean.numel())
        prior = cls(dim, latent_id, latent_exp)
        ki, ke = min(latent_id, lin.latent_id), min(latent_exp, lin.latent_exp)
        bi = np.zeros((dim, latent_id))
        be = np.zeros((dim, latent_exp))
        bi[:, :ki] = lin.basis_id.double().numpy()[:, :ki]
        be[:, :ke] = lin.basis_exp.double().numpy()[:, :ke]
        si, se = np.ones(latent_id), np.ones(latent_exp)
        si[:ki] = np.sqrt(np.maximum(lin.id_variances.double().numpy()[:ki], 1e-12))
        se[:ke] = np.sqrt(np.maximum(lin.exp_variances.double().numpy()[:ke], 1e-12))
        # the least-squares codes of the kept columns (padded columns are zero: zero rows of pinv)
        stacked = np.concatenate([bi[:, :ki], be[:, :ke]], axis=1)
        p = np.linalg.pinv(stacked)
        pinv = np.zeros((latent_id + latent_exp, dim))
        pinv[:ki] = p[:ki]
        pinv[latent_id:latent_id + ke] = p[ki:]
        for name, value in (("mean", lin.mean.double().numpy().reshape(-1)), ("basis_id", bi),
                            ("basis_exp", be), ("pinv", pinv), ("sd_id", si), ("sd_exp", se)):
            getattr(prior, name).copy_(torch.from_numpy(np.ascontiguousarray(value)))
        return prior

    def codes(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Standardised least-squares codes ``(z_id (B, L_id), z_exp (B, L_exp))`` of ``x``
        (B, D) or (B, V, 3)."""
        flat = x.reshape(x.shape[0], -1)
        c = (flat - self.mean.to(flat.dtype)) @ self.pinv.to(flat.dtype).T
        return (c[:, :self.latent_id] / self.sd_id.to(c.dtype),
                c[:, self.latent_id:] / self.sd_exp.to(c.dtype))

    def identity(self, z_id: Tensor) -> Tensor:
        """``mean + B_id (sd_id z_id)``, (B, D)."""
        return self.mean.to(z_id.dtype) + (z_id * self.sd_id.to(z_id.dtype)) @ self.basis_id.to(z_id.dtype).T

    def expression(self, z_exp: Tensor) -> Tensor:
        """The expression offset ``B_exp (sd_exp z_exp)``, (B, D) (zero at ``z_exp = 0``)."""
        return (z_exp * self.sd_exp.to(z_exp.dtype)) @ self.basis_exp.to(z_exp.dtype).T

    def forward(self, z_id: Tensor, z_exp: Tensor) -> Tensor:
        """The linear model's face of the codes, (B, D)."""
        return self.identity(z_id) + self.expression(z_exp)
