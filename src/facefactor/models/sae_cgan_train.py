"""SAE-cGAN's training (Taherkhani et al., WACV 2023, §3.1, §4.2): the SAE, then the cGAN on its
codes, each a stage of :func:`facefactor.train.run_stages`; the datasets and the GAN step."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from facefactor._batching import batches
from facefactor.models.residual import offset_rms
from facefactor.models.sae_cgan_losses import NO_CLASS, discriminator_loss, generator_loss, sae_loss
from facefactor.train import Stage, holdout, run_stages
from facefactor.train.trainer import StepContext

if TYPE_CHECKING:
    from facefactor.models.sae_cgan import SaeCgan, SaeCganConfig

__all__ = ["train_sae_cgan"]

#: SAE-cGAN's random stream of the validation hold-out (facefactor.train.holdout).
_HOLDOUT_STREAM = 0x5AE


def train_sae_cgan(cls: Any, store: Any, train_indices: Any, config: SaeCganConfig, run_dir: Path) -> "SaeCgan":
    """The training of :meth:`facefactor.models.sae_cgan.SaeCgan.train_model` (``cls`` the model class)."""
    from facefactor.models._checks import as_index_array
    from facefactor.train import seed_everything

    config.validate()
    seed_everything(config.seed)  # the initial weights are a function of the seed alone
    run_dir = Path(run_dir)
    idx = np.sort(as_index_array(train_indices, len(store), "train_indices"))
    if idx.size < 1:
        raise ValueError("sae-cgan: no training samples")
    samples = store.samples
    groups = np.asarray(samples.identity)[idx] if config.val_by == "identity" else None
    all_idx = idx
    idx, val_idx = holdout(idx, config.val_fraction, config.seed, _HOLDOUT_STREAM, "sae-cgan", groups=groups)
    identity = np.asarray(samples.identity).astype(str)[idx]
    expression = np.asarray(samples.expression).astype(str)[idx]
    id_names, id_class = np.unique(identity, return_inverse=True)
    exp_names, exp_class = np.unique(expression, return_inverse=True)
    au_columns: list[str] = []
    au_aliases: dict[str, list[str]] = {}
    au = np.zeros((idx.size, 0), dtype=np.float32)
    if "au" in store.label_names:
        au_columns = store.label_columns("au")
        au_aliases = store.label_aliases("au")
        au = np.asarray(store.labels("au")[idx], dtype=np.float32)
    if config.condition == "au" and not au_columns:
        raise ValueError(f"sae-cgan: condition=au but store {store.path} has no 'au' label "
                         f"(it has: {store.label_names})")
    mean_face = store.mean_face(idx)
    rms = offset_rms(store.vertices, idx, mean_face)
    model = cls.build(mean_face, store.faces, rms if rms > 0 else 1.0, id_names.tolist(), exp_names.tolist(),
                      config, au_columns, au_aliases)
    if config.residual == "linear":
        from facefactor.models.residual import LinearPrior

        # the linear model of ALL the training faces (facefactor's linear model of the same split);
        # the held-out identities of the early stopping are in-sample for it, so a trained epoch is
        # chosen only where it beats the prior on them (conservative)
        model.set_prior(LinearPrior.fit(store.vertices, samples.identity, samples.is_neutral, all_idx,
                                        config.latent_id, config.latent_exp, seed=config.seed))
    if au_columns:
        from facefactor.data.tables import group_means

        table = np.zeros((len(exp_names), len(au_columns)), dtype=np.float64)
        by_class = group_means(au, exp_class)  # the mean AU vector of each expression class
        table[by_class.labels] = by_class.means
        model.au_class_mean.copy_(torch.from_numpy(table))
        au64 = au.astype(np.float64)
        sd = au64.std(0)
        model.au_mean.copy_(torch.from_numpy(au64.mean(0)))
        model.au_std.copy_(torch.from_numpy(np.where(sd > 1e-6, sd, 1.0)))

    use_au = config.condition == "au"
    data = _SaeDataset(store.torch_dataset(idx), id_class, exp_class, au if use_au else None)
    weights = (config.recon_weight, config.id_weight, config.exp_weight)
    heads_only = config.class_grad == "heads"

    def sae_step(m: SaeCgan, batch: dict[str, Any], info: Any) -> tuple[Tensor, dict[str, Tensor]]:
        x = m.offsets(batch["vertices"])
        zi, ze = m.encode_offsets(x)
        target = m.standardize_au(batch["au"]) if use_au else batch["exp_class"]
        id_class = batch["id_class"]
        for key in ("part_donor", "new_identity"):  # a composite or a new identity: of no training class
            if key in batch:
                id_class = torch.where(batch[key] >= 0, torch.full_like(id_class, NO_CLASS), id_class)
        ci, ce = (zi.detach(), ze.detach()) if heads_only else (zi, ze)  # class_grad=heads: the heads alone
        loss, logs = sae_loss(m.decode_offsets(zi, ze), x, m.id_head(ci), id_class, m.exp_head(ce),
                              target, weights)
        with torch.no_grad():
            known = id_class != NO_CLASS
            hits = (m.id_head(zi).argmax(1) == id_class) & known
            logs["id_acc"] = hits.float().sum() / known.sum().clamp_min(1)
        return loss, logs

    @torch.no_grad()
    def sae_validate(m: SaeCgan, batch: dict[str, Any], info: Any) -> dict[str, Tensor]:
        # held-out faces may be of identities (and expressions) without a class: reconstruction only
        x = m.offsets(batch["vertices"])
        recon = m.decode_offsets(*m.encode_offsets(x))
        v2v = (recon - x).view(x.shape[0], -1, 3).norm(dim=-1).mean() * m.offset_scale
        return {"l1": (recon - x).abs().mean(), "v2v_mm": v2v}

    def gan_data() -> _CodeDataset:
        # the codes of the training set, the neutral code and the GAN's standardisation
        z_std = _fit_code_statistics(model, store, idx)
        exp_target = torch.from_numpy(au) if use_au else torch.from_numpy(exp_class.astype(np.int64))
        return _CodeDataset(z_std, torch.from_numpy(id_class.astype(np.int64)), exp_target,
                            torch.from_numpy(exp_class.astype(np.int64)))

    has_val = val_idx.size > 0
    sae_kwargs: dict[str, Any] = {}
    if has_val:
        # the untrained residual SAE is the linear model: a candidate of the early stopping
        sae_kwargs.update(val_data=store.torch_dataset(val_idx), val_fn=sae_validate, best_metric="val/v2v_mm")
    from facefactor.models.residual import recipe_collate

    collate = recipe_collate(store, idx, config, "sae-cgan")  # part_swap, new_ids
    if collate is not None:
        sae_kwargs["collate_fn"] = collate
    # the SAE, restored to its best epoch on the held-out faces, before the cGAN learns its codes
    # (the cGAN's data, the SAE's codes, is made when its stage starts)
    run_stages(model, config, run_dir, [
        Stage("sae", data, (model.sae_parameters, config.optimizer), loss_fn=sae_step, trainer_kwargs=sae_kwargs,
              config={"val_start": has_val and config.residual == "linear"}, restore_best=has_val),
        Stage("gan", gan_data, {"dis": (model.discriminator_parameters, config.dis_optimizer),
                                "gen": (model.generator_parameters, config.gen_optimizer)},
              step=_GanStep(config.gan_class_weight, config.au_weight),
              config={"epochs": config.gan_epochs, "batch_size": config.gan_batch_size, "val_every": 0,
                      "keep_best": False}),
    ])
    return model.cpu().eval()


def _fit_code_statistics(model: SaeCgan, store: Any, idx: np.ndarray) -> Tensor:
    """Set the model's neutral code, mean identity code and code standardisation from the codes of
    the training samples ``idx``; returns their standardised codes (n, L_id + L_exp) on the CPU."""
    samples = store.samples
    model.eval()
    device = next(model.parameters()).device
    with torch.no_grad():
        zi, ze = [], []
        for block in batches(idx, 256):
            v = torch.as_tensor(np.asarray(store.vertices[block]), dtype=torch.float32, device=device)
            c = model.encode(v)
            zi.append(c.identity)
            ze.append(c.expression)
        zi, ze = torch.cat(zi), torch.cat(ze)
        neutral = torch.as_tensor(np.asarray(samples.is_neutral)[idx], dtype=torch.bool, device=device)
        if bool(neutral.any()):
            model.neutral_code.copy_(ze[neutral].mean(0))
        else:
            model.neutral_code.copy_(ze.mean(0))
            model.config["neutral_from"] = "all"
        model.mean_identity_code.copy_(zi.mean(0))
        z = torch.cat([zi, ze], dim=1)
        model.code_mean.copy_(z.mean(0))
        model.code_std.copy_(z.std(0, unbiased=False).clamp_min(1e-6))
        return model.standardize(zi, ze).cpu()


class _SaeDataset(torch.utils.data.Dataset):
    """Store items plus the training class of each sample ("id_class", "exp_class") and, for
    ``condition=au``, its AU vector ("au")."""

    def __init__(self, base: Any, id_class: np.ndarray, exp_class: np.ndarray, au: np.ndarray | None):
        self.base, self.id_class, self.exp_class, self.au = base, id_class, exp_class, au

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, k: int) -> dict[str, Any]:
        item = dict(self.base[k])
        item["id_class"] = int(self.id_class[k])
        item["exp_class"] = int(self.exp_class[k])
        if self.au is not None:
            item["au"] = torch.from_numpy(np.array(self.au[k], dtype=np.float32))
        return item


class _CodeDataset(torch.utils.data.Dataset):
    """Standardised SAE codes with their identity class, expression target and expression class."""

    def __init__(self, codes: Tensor, id_class: Tensor, exp_target: Tensor, exp_class: Tensor):
        self.codes, self.id_class, self.exp_target, self.exp_class = codes, id_class, exp_target, exp_class

    def __len__(self) -> int:
        return int(self.codes.shape[0])

    def __getitem__(self, k: int) -> dict[str, Tensor]:
        return {"codes": self.codes[k], "id_class": self.id_class[k], "exp_target": self.exp_target[k],
                "exp_class": self.exp_class[k]}


class _GanStep:
    """One cGAN step: the discriminator on the batch's real codes and fakes generated for the
    same conditions, then the generators. AU targets arrive in the store's units; the losses get
    them standardised, the generator standardises its c_exp input itself."""

    def __init__(self, class_weight: float = 1.0, au_weight: float = 1.0):
        self.class_weight, self.au_weight = float(class_weight), float(au_weight)

    def __call__(self, ctx: StepContext, batch: dict[str, Tensor]) -> dict[str, Any]:
        model: SaeCgan = ctx.model
        real = batch["codes"]
        idc, target = batch["id_class"], batch["exp_target"]
        c_id = model.id_table[idc]
        if model.condition == "au":
            c_exp = target.to(real.dtype)
            target = model.standardize_au(c_exp)
        else:
            c_exp = model.exp_condition(batch["exp_class"])
        noise = torch.randn(real.shape[0], model.noise_dim, device=real.device, dtype=real.dtype)
        fake = model.generate_std(noise, c_id, c_exp)
        d_real, d_fake = model.discriminate(real), model.discriminate(fake.detach())
        d_loss = discriminator_loss(d_real, d_fake, idc, target, self.class_weight, self.au_weight)
        ctx.optimize("dis", d_loss)
        g_loss = generator_loss(model.discriminate(fake), idc, target, self.class_weight, self.au_weight)
        ctx.optimize("gen", g_loss)
        with torch.no_grad():
            acc = 0.5 * ((d_real[0] > 0).float().mean() + (d_fake[0] < 0).float().mean())
            fake_id_acc = (d_fake[1].argmax(1) == idc).float().mean()
        return {"loss": g_loss.detach(), "dis/loss": d_loss.detach(), "dis/acc": acc, "gen/fake_id_acc": fake_id_acc}
