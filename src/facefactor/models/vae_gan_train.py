"""VAE-GAN training (Gu 2024, §3.1.4, §3.2): the expression targets, the pair dataset, and the
discriminator pre-training and joint training steps, run as stages of
:func:`facefactor.train.run_stages`."""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator

import numpy as np
import torch
from torch import Tensor, nn

from facefactor.models.vae_gan_losses import (LossWeights, discriminator_accuracy, discriminator_loss,
                                              generator_adversarial_loss, kl_divergence, laplacian_loss,
                                              mean_face_expression_targets, neutral_code_loss,
                                              reconstruction_loss, smoothness_laplacian)
from facefactor.train import Stage, holdout, restore_best, run_stages
from facefactor.train.trainer import StepContext

if TYPE_CHECKING:
    from facefactor.models.vae_gan import GeneratorOutput, VaeGan, VaeGanConfig

__all__ = ["DiscriminatorPretrainStep", "EpochSample", "PairDataset", "PairSwapCollate", "VaeGanStep", "train_vae_gan"]

#: VAE-GAN's random stream of the validation hold-out (facefactor.train.holdout).
_HOLDOUT_STREAM = 0x6A9


def train_vae_gan(cls: Any, store: Any, train_indices: Any, config: VaeGanConfig, run_dir: Path) -> "VaeGan":
    """The training of :meth:`facefactor.models.vae_gan.VaeGan.train_model` (``cls`` the model class)."""
    from facefactor.models._checks import as_index_array
    from facefactor.nn.pool import FixedSparseMatrix

    config.validate()
    run_dir = Path(run_dir)
    idx = as_index_array(train_indices, len(store), "train_indices")
    if idx.size < 1:
        raise ValueError("vae-gan: no training samples")
    samples = store.samples
    identity = np.asarray(samples.identity)
    groups = identity[idx] if config.val_by == "identity" else None
    fit_idx, val_idx = holdout(idx, config.val_fraction, config.seed, _HOLDOUT_STREAM, "vae-gan", groups=groups)
    n_val = val_idx.size
    if config.id_dis and np.unique(identity[fit_idx]).size < 2:
        raise ValueError("vae-gan: the identity discriminator (id_dis=true) needs at least two training "
                         f"identities, got {np.unique(identity[fit_idx]).size}")
    # residual="linear": the linear model (and the normalisation it is expressed in) of ALL the
    # training faces, as facefactor's linear model of the same split; the networks learn on fit_idx
    # and are stopped on val_idx. The held-out identities are then in-sample for the prior, so a
    # trained epoch is chosen only where it beats the prior on them (conservative).
    prior_idx = idx if config.residual == "linear" else fit_idx
    mean_face = store.mean_face(prior_idx)
    model = cls.build(mean_face, store.faces, config)
    if config.residual == "linear":
        from facefactor.models.residual import LinearPrior, offset_rms

        model.set_prior(LinearPrior.fit(store.vertices, identity, samples.is_neutral, prior_idx, config.latent_id,
                                        config.latent_exp, seed=config.seed),
                        offset_rms(store.vertices, prior_idx, mean_face) or 1.0)
    targets = _expression_targets(store, fit_idx, config)
    joint_kwargs: dict[str, Any] = {}
    if config.part_swap > 0:
        if store.regions is None:
            raise ValueError(f"vae-gan: part_swap={config.part_swap} needs part labels (regions.npy) in the store")
        joint_kwargs["collate_fn"] = PairSwapCollate(store, fit_idx, targets, config.part_swap, config.seed)
    val_targets = _expression_targets(store, val_idx, config, like=(fit_idx, targets)) if n_val else None

    def dataset(indices: np.ndarray, tg: dict[str, Any], same: bool, other: bool, per_epoch: int = 0) -> Any:
        data = PairDataset(store.path, indices, identity, tg, same=same, other=other)
        return EpochSample(data, per_epoch) if per_epoch else data

    stages = []
    if config.id_dis:  # Gu §3.2: D_ID is pre-trained on real pairs before the joint training
        stages.append(Stage("pretrain_dis", dataset(fit_idx, targets, True, True, config.dis_pretrain_faces_per_epoch),
                            {"dis": (model.discriminator.parameters, config.dis_optimizer)},
                            step=DiscriminatorPretrainStep(),
                            config={"epochs": config.dis_pretrain_epochs,
                                    "batch_size": config.dis_pretrain_batch_size, "val_every": 0,
                                    "keep_best": False}))
    optimizers = {"gen": (model.generator_parameters, config.optimizer)}
    if config.id_dis:
        optimizers["dis"] = (model.discriminator.parameters, config.dis_optimizer)
    lap = FixedSparseMatrix(smoothness_laplacian(store.faces, store.num_vertices), dtype=torch.float32)
    step = VaeGanStep(config.loss_weights(), lap, id_dis=config.id_dis)
    stages.append(Stage("", dataset(fit_idx, targets, config.id_dis, False, config.faces_per_epoch), optimizers,
                        step=step,
                        trainer_kwargs={"val_data": dataset(val_idx, val_targets, False, False) if n_val else None,
                                        "val_fn": step.validate if n_val else None,
                                        "best_metric": "val/v2v_mm" if n_val else "train/gen/v2v_mm",
                                        **joint_kwargs},
                        # the untrained residual model is the linear one: a candidate of the best
                        config={"val_start": bool(n_val) and config.residual == "linear"}))
    result = run_stages(model, config, run_dir, stages)[""]
    restore_best(model, run_dir, result, bool(n_val) and config.keep_best)
    return model.cpu().eval()


def _expression_targets(store: Any, indices: np.ndarray, config: VaeGanConfig,
                        like: tuple[np.ndarray, dict[str, Any]] | None = None) -> dict[str, Any]:
    """What :class:`PairDataset` needs to build each sample's expression target.

    With ``neutral_gt``: ``{"neutral": (N,) store row of each sample's identity's neutral}``.
    Without: ``{"table": (G, V, 3) mean-face expressions, "group": (N,) group of each sample
    (-1 for samples outside ``indices``)}``; ``like`` = (training indices, their targets) makes
    validation samples reuse the training table (a group unseen in training raises).
    """
    samples = store.samples
    n = len(store)
    if config.neutral_gt:
        identity = np.asarray(samples.identity)
        neutral = np.full(n, -1, dtype=np.int64)
        for name in np.unique(identity[indices]):
            row = store.neutral_index(str(name))
            if row is None:
                raise ValueError(f"vae-gan: neutral_gt=true but identity {str(name)!r} has no neutral scan in "
                                 f"store {store.path} (train with neutral_gt=false)")
            neutral[identity == name] = row
        return {"neutral": neutral}
    keys = _target_keys(samples, config.exp_target_key)
    group = np.full(n, -1, dtype=np.int64)
    if like is None:
        table, g = mean_face_expression_targets(store.vertices, indices, keys[indices])
        group[indices] = g
        return {"table": table, "group": group, "keys": np.unique(keys[indices])}
    fit_idx, fit = like
    known = {k: i for i, k in enumerate(fit["keys"].tolist())}
    for i in indices:
        key = keys[i].item() if hasattr(keys[i], "item") else keys[i]
        if key not in known:
            raise ValueError(f"vae-gan: validation sample {int(i)} has expression group {key!r} not seen in training")
        group[i] = known[key]
    return {"table": fit["table"], "group": group, "keys": fit["keys"]}


def _target_keys(samples: Any, key: str) -> np.ndarray:
    expr = np.asarray(samples.expression).astype(str)
    if key == "expression":
        return expr
    inten = np.asarray(samples.intensity, dtype=np.float64)
    return np.array([f"{e}@{i:.6g}" for e, i in zip(expr, inten)])


class PairDataset(torch.utils.data.Dataset):
    """Training samples of the VAE-GAN with their expression targets and discriminator partners.

    Item ``k`` (store row ``i = indices[k]``) is a dict of float32 tensors in mm:
    ``"vertices"`` (V, 3), ``"exp_target"`` (V, 3) (``X - X_neutral`` or the mean-face
    expression), and, when asked, ``"same"`` (V, 3) a uniformly drawn sample of the same identity
    among ``indices`` (possibly ``i`` itself: Gu allows j1 = j2; its store row ``"same_index"``)
    and ``"other"`` (V, 3) one of
    another identity; plus ``"index"`` and ``"identity"`` (int). Partners are drawn with torch's
    global generator (seeded and checkpointed by the Trainer; per worker by its init function).

    Args:
        store_path: the store directory (its ``vertices.npy`` is memory-mapped on first use, in
            each process).
        indices: (n,) store rows of the samples.
        identity: (N,) identity of every store row.
        targets: from :func:`_expression_targets`.
        same, other: include the partners.
    """

    def __init__(self, store_path: Any, indices: np.ndarray, identity: np.ndarray, targets: dict[str, Any],
                 same: bool = True, other: bool = True):
        self.path = Path(store_path)
        self.indices = np.asarray(indices, dtype=np.int64)
        names, ids = np.unique(np.asarray(identity)[self.indices], return_inverse=True)
        self.ids = ids.astype(np.int64).ravel()
        self.order = np.argsort(self.ids, kind="stable")  # positions grouped by identity
        counts = np.bincount(self.ids, minlength=len(names))
        self.starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        self.counts = counts.astype(np.int64)
        self.targets = targets
        self.same, self.other = bool(same), bool(other)
        if self.other and len(names) < 2 and len(self.indices):
            raise ValueError("PairDataset: pairs of different identities need at least two identities")
        self._vertices: np.ndarray | None = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_vertices"] = None
        return state

    def _memmap(self) -> np.ndarray:
        if self._vertices is None:
            self._vertices = np.load(self.path / "vertices.npy", mmap_mode="r")
        return self._vertices

    def __len__(self) -> int:
        return len(self.indices)

    def _row(self, i: int) -> np.ndarray:
        return np.array(self._memmap()[i], dtype=np.float32)

    def __getitem__(self, k: int) -> dict[str, Any]:
        i = int(self.indices[k])
        x = self._row(i)
        if "neutral" in self.targets:
            target = x - self._row(int(self.targets["neutral"][i]))
        else:
            target = self.targets["table"][int(self.targets["group"][i])]
        item: dict[str, Any] = {"vertices": torch.from_numpy(x), "exp_target": torch.from_numpy(np.array(target)),
                                "index": i, "identity": int(self.ids[k])}
        g = int(self.ids[k])
        if self.same:
            pos = self.order[self.starts[g] + int(torch.randint(int(self.counts[g]), ()))]
            item["same"] = torch.from_numpy(self._row(int(self.indices[pos])))
            item["same_index"] = int(self.indices[pos])
        if self.other:
            r = int(torch.randint(len(self.indices) - int(self.counts[g]), ()))
            r = r + int(self.counts[g]) if r >= self.starts[g] else r
            item["other"] = torch.from_numpy(self._row(int(self.indices[self.order[r]])))
        return item


class EpochSample(torch.utils.data.Dataset):
    """``n`` items per epoch, each an item of ``data`` drawn uniformly with replacement by torch's
    global generator (seeded and checkpointed by the Trainer, as :class:`PairDataset`'s partners):
    shorter epochs of the same distribution of faces (``faces_per_epoch``).

    Args:
        data: a map-style dataset.
        n: items per epoch (>= 1).
    """

    def __init__(self, data: Any, n: int):
        if n < 1 or len(data) < 1:
            raise ValueError(f"EpochSample: expected n >= 1 items of a non-empty dataset, got n={n} of {len(data)}")
        self.data, self.n = data, int(n)

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, k: int) -> Any:
        if not 0 <= k < self.n:
            raise IndexError(f"EpochSample: item {k} of {self.n}")
        return self.data[int(torch.randint(len(self.data), ()))]


class PairSwapCollate:
    """``part_swap`` for the VAE-GAN's pairs: a DataLoader collate function of :class:`PairDataset`
    items that replaces faces by part-swapped composites (:class:`facefactor.data.PartSwapAugment`,
    Gu 2024 §4.1.4: the nose, eyes and mouth of a training face of another identity and the same
    expression, Laplacian-blended) and gives each composite the labels of the new identity it is.

    For a composite C of donor identity d's parts on face X of identity i:

    - ``same`` (D_ID's real partner, a scan of the same identity) becomes d's face of the
      partner's expression put on the partner the same way: a second scan of the composite
      identity. When d has no face of that expression the partner is C itself (Gu allows j1 = j2).
    - ``exp_target`` with neutral ground truth becomes ``C - N_C``, ``N_C`` the composite of d's
      neutral onto i's neutral (the composite identity's neutral); the mean-face targets
      (``neutral_gt=false``) depend on the expression label only, which the donor shares.
    - ``identity`` (the dataset's identity index, informative) becomes -1; ``part_donor`` holds
      the donor's pool row (-1 for faces kept).

    Args:
        store: the training store (with part labels).
        fit_idx: (n,) the training faces: the donors' pool.
        targets: :func:`_expression_targets` of ``fit_idx``.
        prob, seed: as :class:`PartSwapAugment`.
    """

    def __init__(self, store: Any, fit_idx: np.ndarray, targets: dict[str, Any], prob: float, seed: int):
        from facefactor.data.swap import PartSwapAugment

        self.augment = PartSwapAugment.from_store(store, fit_idx, prob=prob, seed=seed)
        self.pool_rows = np.sort(np.asarray(fit_idx, dtype=np.int64))  # from_store's pool order
        self.identity_ids = np.asarray(store.identity_ids)
        self.expression_ids = np.asarray(store.expression_ids)
        self.neutral = targets.get("neutral")
        self.path = Path(store.path)
        self._vertices: np.ndarray | None = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_vertices"] = None
        return state

    def _row(self, i: int) -> np.ndarray:
        if self._vertices is None:
            self._vertices = np.load(self.path / "vertices.npy", mmap_mode="r")
        return np.array(self._vertices[i], dtype=np.float64)

    def _donor_face(self, donor: int, expression: int) -> np.ndarray | None:
        """The pool face of the donor's identity with ``expression``, or None."""
        pool = self.augment
        rows = np.flatnonzero((pool.pool_identities == pool.pool_identities[donor])
                              & (pool.pool_expressions == expression))
        return pool.pool[rows[0]] if rows.size else None

    def __call__(self, items: list[dict[str, Any]]) -> dict[str, Any]:
        from torch.utils.data import default_collate

        batch = default_collate(list(items))
        index = batch["index"].numpy()
        x, donors = self.augment.apply(batch["vertices"], indices=index, expressions=self.expression_ids[index],
                                       identities=self.identity_ids[index])
        batch["vertices"] = x
        for r in np.flatnonzero(donors >= 0):
            d = int(donors[r])
            if "same" in batch:
                j = int(batch["same_index"][r])
                face = self._donor_face(d, int(self.expression_ids[j]))
                batch["same"][r] = (x[r] if face is None else
                                    torch.as_tensor(self.augment.composite(self._row(j), face), dtype=x.dtype))
            if self.neutral is not None:
                n_d = self._row(int(self.neutral[self.pool_rows[d]]))
                n_c = self.augment.composite(self._row(int(self.neutral[index[r]])), n_d)
                batch["exp_target"][r] = x[r] - torch.as_tensor(n_c, dtype=x.dtype)
        batch["identity"][donors >= 0] = -1
        batch["part_donor"] = torch.from_numpy(donors)
        return batch


@contextlib.contextmanager
def _eval_mode(module: nn.Module) -> Iterator[None]:
    """Run ``module`` in eval mode (batch norm on running statistics, none updated), then restore."""
    was = module.training
    module.eval()
    try:
        yield
    finally:
        module.train(was)


@contextlib.contextmanager
def _frozen(module: nn.Module) -> Iterator[None]:
    """Build the graph of ``module``'s forward without its parameters (no gradient for them),
    then restore their ``requires_grad``."""
    params = [p for p in module.parameters() if p.requires_grad]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in params:
            p.requires_grad_(True)


class DiscriminatorPretrainStep:
    """D_ID pretraining (§3.2.2): real (same identity, input) vs fake (other identity, input), 1:1."""

    def __call__(self, ctx: StepContext, batch: dict[str, Any]) -> dict[str, Any]:
        model: VaeGan = ctx.model
        x = model.normalize(batch["vertices"])
        b = x.shape[0]
        pairs = torch.cat([model.normalize(batch["same"]), model.normalize(batch["other"])])
        logits = model.discriminate_normalized(pairs, torch.cat([x, x]))  # one batch: shared norm statistics
        real, fake = logits[:b], logits[b:]
        loss = discriminator_loss(real, fake)
        ctx.optimize("dis", loss)
        return {"loss": loss.detach(), **{f"dis/{k}": v for k, v in discriminator_accuracy(real, fake).items()}}


class VaeGanStep:
    """One joint step: update D_ID on (real, fake) pairs, then the generator on eq. 3.5.

    One generator forward per batch serves both updates: D_ID sees the predicted identities
    detached; the generator's adversarial term is computed with D_ID after its update. With
    batch norm, D_ID's update sees real and fake pairs in one batch (so one set of statistics
    serves both), while the generator's adversarial term and the re-encoding of X_hat_id for
    L_neu run the discriminator and the encoder in eval mode (running statistics, not updated),
    so neither a batch of only fakes nor of only predicted shapes sets the normalisation.

    Args:
        weights: the loss weights.
        laplacian: the (V, V) smoothing operator as a FixedSparseMatrix (moved with the batch).
        id_dis: train with D_ID (``weights.lambda3`` is then the adversarial weight).
    """

    def __init__(self, weights: LossWeights, laplacian: Any, id_dis: bool = True):
        self.weights = weights
        self.laplacian = laplacian
        self.id_dis = bool(id_dis)

    def generator_terms(self, model: VaeGan, x: Tensor, target: Tensor, sample: bool = True
                        ) -> tuple[GeneratorOutput, dict[str, Tensor]]:
        """The generator's pass on normalised faces and its non-adversarial loss terms."""
        w = self.weights
        out = model.generate(x, sample=sample)
        recon, full, exp = reconstruction_loss(out.face, x, out.deformation, target, w.alpha1, w.alpha2)
        kl = kl_divergence(out.posterior.mu_id, out.posterior.logvar_id) + \
            kl_divergence(out.posterior.mu_exp, out.posterior.logvar_exp)
        terms = {"recon": recon, "full": full, "exp": exp, "kl": kl}
        if w.lambda4 > 0:
            with _eval_mode(model.encoder):  # batch norm: running statistics, not the predicted shapes'
                mu_hat = model.encode_normalized(out.identity).mu_id
            terms["neu"] = neutral_code_loss(out.posterior.mu_id, mu_hat)
        if w.lambda5 > 0:
            self.laplacian.to(x.device)
            terms["lap"] = laplacian_loss(self.laplacian, out.identity)
        return out, terms

    def total(self, terms: dict[str, Tensor]) -> Tensor:
        w = self.weights
        total = w.lambda1 * terms["recon"] + w.lambda2 * terms["kl"]
        for name, weight in (("adv", w.lambda3), ("neu", w.lambda4), ("lap", w.lambda5)):
            if name in terms:
                total = total + weight * terms[name]
        return total

    def __call__(self, ctx: StepContext, batch: dict[str, Any]) -> dict[str, Any]:
        model: VaeGan = ctx.model
        x = model.normalize(batch["vertices"])
        target = batch["exp_target"] / model.scale.to(x.dtype)
        out, terms = self.generator_terms(model, x, target)
        logs: dict[str, Any] = {}
        if self.id_dis:
            b = x.shape[0]
            pairs = torch.cat([model.normalize(batch["same"]), out.identity.detach()])
            logits = model.discriminate_normalized(pairs, torch.cat([x, x]))  # real and fake in one batch
            real, fake = logits[:b], logits[b:]
            d_loss = discriminator_loss(real, fake)
            ctx.optimize("dis", d_loss)
            logs["dis/loss"] = d_loss.detach()
            logs.update({f"dis/{k}": v for k, v in discriminator_accuracy(real, fake).items()})
            # D_ID's parameters out of the graph: the generator's update needs the gradient through
            # D_ID to X_hat_id, not D_ID's own (its optimizer zeroes them before its next step), so
            # the weight gradients of its backward are not computed at all (the same update)
            with _eval_mode(model.discriminator), _frozen(model.discriminator):
                terms["adv"] = generator_adversarial_loss(model.discriminate_normalized(out.identity, x))
        loss = self.total(terms)
        ctx.optimize("gen", loss)
        with torch.no_grad():
            v2v = ((out.face - x) * model.scale.to(x.dtype)).norm(dim=-1).mean()
        logs["loss"] = loss.detach()
        logs.update({f"gen/{k}": v.detach() for k, v in terms.items()})
        logs["gen/v2v_mm"] = v2v
        return logs

    @torch.no_grad()
    def validate(self, model: VaeGan, batch: dict[str, Any], info: Any) -> dict[str, Any]:
        """Validation logs (posterior means, no adversarial term): loss, v2v_mm, terms."""
        x = model.normalize(batch["vertices"])
        target = batch["exp_target"] / model.scale.to(x.dtype)
        out, terms = self.generator_terms(model, x, target, sample=False)
        v2v = ((out.face - x) * model.scale.to(x.dtype)).norm(dim=-1).mean()
        return {"loss": self.total(terms), "v2v_mm": v2v, **terms}
