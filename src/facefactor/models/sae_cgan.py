"""The supervised autoencoder and conditional GAN of Taherkhani et al. (3DFaceCAM), shape part, ``sae-cgan``.

Taherkhani et al., "Controllable 3D Generative Adversarial Face Model via Disentangling Shape and
Appearance" (WACV 2023), §3.1 and §4.2-4.4. Two stages:

1. A supervised autoencoder (SAE, eq. 1). An identity encoder E_i and an expression encoder E_e,
   fully connected nets that share no parameters, map the flattened vertex offsets from the
   training mean face to mu_id (L_id) and mu_exp (L_exp); one shared decoder D maps the
   concatenation (mu_id, mu_exp) back to the offsets. Loss::

       |x - D(mu)|_1 + CE(w_i mu_id, y_id) + CE(w_e mu_exp, y_exp)

   with linear classification heads w_i, w_e on the codes. Offsets are divided by one scalar
   (``offset_scale``, the RMS offset of the training data) so the L1 and the cross-entropies are
   of comparable size whatever the unit; the model's inputs and outputs are millimetres. With
   ``condition=au`` the expression head regresses the store's "au" weight vector (mean squared
   error) instead of classifying the expression label (our choice; the paper does not say how the
   SAE of its BP4D experiment was supervised).

2. A conditional GAN in the SAE's code space (eq. 2-4), AC-GAN style. With one noise vector
   z_noise shared by both generators::

       mu'_id = G_id(z_noise, c_id),   mu'_exp = G_exp(z_noise, c_id, c_exp)

   c_id is the identity class's row of ``id_table``: one-hot (``z_id=onehot``) or a fixed
   Gaussian draw per class (``z_id=gaussian``, drawn once at build and stored); c_exp is the
   expression class one-hot (``condition=class``) or the action-unit weight vector
   (``condition=au``). One discriminator on (mu_id, mu_exp) with a shared trunk and three heads:
   real/fake, identity class, expression class (or, with ``condition=au``, the AU vector by
   regression). D minimises BCE(real, fake) + CE(id | real, fake) + CE(exp | real, fake); the
   generators minimise the non-saturating BCE(fake -> real) + CE(id | fake) + CE(exp | fake).
   The GAN works on codes standardised per dimension by the training codes' mean and std.

``residual="linear"`` (not in the paper; ``"none"``, the default, is its SAE) builds the SAE on
top of the closed-form linear identity + expression model fitted on the same training faces
(:class:`facefactor.models.residual.LinearPrior`, mm, with the SAE's code sizes): with
``c_id(X)``, ``c_exp(X)`` its standardised least-squares codes and ``P(z_id, z_exp)`` its face::

    mu_id = c_id(X) + E_i(x),   mu_exp = c_exp(X) + E_e(x),
    D(mu) = (P(mu_id, mu_exp) - mean_face) / offset_scale + D_res(mu),

where the last layers of E_i, E_e and D_res start at zero, so the untrained SAE is the linear
model (the residuals output in ``offset_scale`` units, the data's RMS spread, like the offsets).
The classification heads, the code statistics and the cGAN work on these codes unchanged.
``class_grad="heads"`` (not in the paper) detaches the codes from the class terms of eq. 1: the
heads still learn to classify them, the encoders learn from the reconstruction alone. With
``residual="linear"`` and the paper's ``"codes"`` the untrained heads' cross-entropies (about
log of the class counts, 4-5, against a reconstruction term of 0.02) move the codes off the prior's within the first
epoch, and early stopping keeps the untrained model.

With ``condition=au`` the AU vectors are standardised per column by the training samples' mean
and std (buffers ``au_mean``/``au_std``; a column constant in training gets std 1) wherever they
enter a loss or a network: the SAE's AU regression target, the discriminator's AU target and the
generator's c_exp input. The public methods take and give AU weights in the store's units. The
AU terms of both GAN losses are weighted by ``au_weight`` instead of ``gan_class_weight``. (Raw
ICT weights lie in [0, 1] and are mostly 0, std 0.14-0.25 per column, so an unstandardised MSE is
~30x smaller than a standardised one and negligible beside the adversarial and identity terms;
the discriminator's AU head then learnt little and G_exp barely followed c_exp.)

Interface: ``encode`` gives Codes(identity=mu_id, expression=mu_exp); ``decode`` runs the shared
decoder. The neutral expression code ``neutral_code`` is the mean SAE expression code of the
training samples marked neutral (of all training samples if there are none); ``identity_mesh``
decodes a face's identity code with it. ``expression_mesh`` decodes the mean training identity
code with the face's expression code. ``scale_expression`` sets an expression's intensity as
``neutral + x (exp - neutral)``. ``sample`` draws a uniformly random training identity class and
expression class (with ``condition=au``: the class's mean training AU vector) and runs the
generators; ``generate`` does the same for chosen classes, AU vectors and intensity;
``condition_au`` gives an encoded face a generated expression for given action units;
``mix_expressions`` superimposes two expressions; ``generate(..., style_identity=j)`` swaps the
identity condition inside G_exp (style transfer). With ``id_weight=0 exp_weight=0`` the first
stage is the plain autoencoder of the paper's Fig. 3 comparison.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from facefactor.models._checks import check_template
from facefactor.models.base import Codes, FaceModel, register_model
from facefactor.models.residual import RESIDUALS, LinearPrior, RecipeConfig, zero_last_layer
from facefactor.nn import MLP
from facefactor.train.trainer import OptimizerConfig

__all__ = [
    "SaeCganConfig",
    "SaeCgan",
    "Z_ID_MODES",
    "CONDITIONS",
    "CLASS_GRADS",
]

Z_ID_MODES = ("onehot", "gaussian")
CONDITIONS = ("class", "au")
#: Where the class terms of the SAE loss send their gradient (``SaeCganConfig.class_grad``).
CLASS_GRADS = ("codes", "heads")
_ACTIVATIONS = {"relu": nn.ReLU, "leaky_relu": lambda: nn.LeakyReLU(0.2), "elu": nn.ELU}


def _gan_optimizer() -> OptimizerConfig:
    # the usual GAN settings (Radford et al.); the paper gives none for the shape cGAN
    return OptimizerConfig(name="adam", lr=2e-4, betas=[0.5, 0.999])


@dataclass
class SaeCganConfig(RecipeConfig):
    """Training config of ``sae-cgan``: the shared loop's settings (for the SAE stage) and the
    recipe switches (:class:`facefactor.models.residual.RecipeConfig`) plus these.

    Attributes:
        latent_id: size of mu_id (paper: 100).
        latent_exp: size of mu_exp (paper: 30).
        encoder_hidden: hidden widths of each encoder.
        decoder_hidden: hidden widths of the shared decoder.
        activation: "relu", "leaky_relu" or "elu".
        recon_weight, id_weight, exp_weight: weights of the three terms of eq. 1 (paper: 1 each).
        class_grad: where the identity and expression terms of eq. 1 send their gradient:
            ``"codes"`` (the paper: the heads and, through the codes, the encoders) or ``"heads"``
            (not in the paper: the heads alone, on detached codes; the encoders learn from the
            reconstruction only). For ``residual="linear"``: the prior's codes already separate
            identity from expression, and with ``"codes"`` the untrained heads' cross-entropies
            (log of the class counts, ~300x the prior's reconstruction term) move the codes off
            the prior in the first epoch (held-out E_avd 0.19 -> 2.6 mm on ``corrective``).
        z_id: "onehot" or "gaussian" identity condition (Table 1's two variants).
        id_code_dim: size of the Gaussian identity condition (``z_id=gaussian``).
        condition: "class" (expression class one-hot) or "au" (the store's "au" label vector).
        noise_dim: size of z_noise.
        gen_hidden: hidden widths of G_id and of G_exp.
        dis_hidden: hidden widths of the discriminator's shared trunk.
        gan_epochs: epochs of the GAN stage.
        gan_batch_size: its batch.
        gan_class_weight: weight of the auxiliary class terms in both GAN losses.
        residual: ``"none"`` (the paper's SAE) or ``"linear"`` (the linear identity + expression
            model of the training faces plus the networks' residual; see the module docstring).
            Needs a neutral face of every training identity.
        val_fraction: share of the training samples held out from the SAE's training for
            validation (by ``seed``); with it the SAE is the best one on the held-out faces'
            E_avd (``keep_best``) before the cGAN trains on its codes. Held-out identities get
            no identity class.
        val_by: what ``val_fraction`` holds out: ``"sample"`` (random faces) or ``"identity"``
            (whole identities, so that early stopping measures generalisation to new faces).
        part_swap: probability that a face of the SAE's training is replaced, batch by batch, by
            a composite with the nose, eyes and mouth of another training identity's face of the
            same expression, Laplacian-blended (:class:`facefactor.data.PartSwapAugment`, Gu 2024
            §4.1.4). A composite is a new identity, of no training class: it is left out of the
            identity cross-entropy (and of ``id_acc``) and keeps the reconstruction and expression
            terms (the donor has its expression label). The cGAN trains on real faces' codes
            only. 0 (default) for none; needs part labels.
        au_weight: with ``condition=au``, weight of the AU regression terms (mean squared error of
            the standardised AU vectors) in both GAN losses, in place of ``gan_class_weight``.
            Default 1: a standardised MSE is 1 for an uninformed prediction, the size of the
            adversarial BCE (log 4 ~ 1.4 for D at equilibrium, ~0.7-1 for G), so the AU signal
            to G_exp weighs as much as the real/fake one.
        optimizer: the SAE's optimizer and schedule.
        gen_optimizer, dis_optimizer: the generators' and the discriminator's.
    """

    new_ids_wired = True  # the training wires RecipeConfig.new_ids (facefactor.data.augment)

    epochs: int = 200
    batch_size: int = 32
    latent_id: int = 100
    latent_exp: int = 30
    encoder_hidden: list[int] = field(default_factory=lambda: [512, 256])
    decoder_hidden: list[int] = field(default_factory=lambda: [256, 512])
    activation: str = "leaky_relu"
    recon_weight: float = 1.0
    id_weight: float = 1.0
    exp_weight: float = 1.0
    class_grad: str = "codes"
    z_id: str = "onehot"
    id_code_dim: int = 64
    condition: str = "class"
    noise_dim: int = 64
    gen_hidden: list[int] = field(default_factory=lambda: [256, 256])
    dis_hidden: list[int] = field(default_factory=lambda: [256, 256])
    gan_epochs: int = 300
    gan_batch_size: int = 64
    gan_class_weight: float = 1.0
    au_weight: float = 1.0
    optimizer: OptimizerConfig = field(default_factory=OptimizerConfig)
    gen_optimizer: OptimizerConfig = field(default_factory=_gan_optimizer)
    dis_optimizer: OptimizerConfig = field(default_factory=_gan_optimizer)

    def validate(self) -> None:
        super().validate()
        for name in ("latent_id", "latent_exp", "id_code_dim", "noise_dim", "gan_epochs", "gan_batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"config {name}: expected >= 1, got {getattr(self, name)}")
        for name in ("encoder_hidden", "decoder_hidden", "gen_hidden", "dis_hidden"):
            if any(int(c) < 1 for c in getattr(self, name)):
                raise ValueError(f"config {name}: expected positive widths, got {getattr(self, name)}")
        if self.activation not in _ACTIVATIONS:
            raise ValueError(f"config activation: expected one of {sorted(_ACTIVATIONS)}, got {self.activation!r}")
        if self.z_id not in Z_ID_MODES:
            raise ValueError(f"config z_id: expected one of {list(Z_ID_MODES)}, got {self.z_id!r}")
        if self.condition not in CONDITIONS:
            raise ValueError(f"config condition: expected one of {list(CONDITIONS)}, got {self.condition!r}")
        if self.class_grad not in CLASS_GRADS:
            raise ValueError(f"config class_grad: expected one of {list(CLASS_GRADS)}, got {self.class_grad!r}")
        for name in ("recon_weight", "id_weight", "exp_weight", "gan_class_weight", "au_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"config {name}: expected >= 0, got {getattr(self, name)}")
        for opt in (self.optimizer, self.gen_optimizer, self.dis_optimizer):
            opt.validate()


# -- the model -----------------------------------------------------------------------------------
@register_model("sae-cgan")
class SaeCgan(FaceModel):
    """The SAE + conditional GAN of Taherkhani et al. (2023), shape part; see the module docstring.

    Buffers: ``faces_buf`` (F, 3) int64; ``mean_face`` (V, 3) mm; ``offset_scale`` () mm;
    ``id_table`` (C_id, D_id) identity conditions; ``code_mean``/``code_std`` (L_id + L_exp,)
    the GAN's standardisation; ``neutral_code`` (L_exp,); ``mean_identity_code`` (L_id,);
    ``au_class_mean`` (C_exp, K) the mean training AU vector of each expression class (K = 0
    without AU labels); ``au_mean``/``au_std`` (K,) the per-column standardisation of AU vectors
    (models saved before it existed load with 0 / 1, i.e. unstandardised, as they were trained).

    Config keys (``model.json``): num_vertices, num_faces, latent_id, latent_exp,
    encoder_hidden, decoder_hidden, gen_hidden, dis_hidden, activation, noise_dim, z_id,
    id_code_dim, condition, identity_names (the identity classes, in order), expression_names,
    au_columns (the store's "au" columns, [] without), neutral_from ("neutral" or "all"), residual
    ("none" when absent: models saved before the switch; with "linear" also the buffers of
    ``prior``, :class:`LinearPrior`, mm).
    """

    capabilities = frozenset({"reconstruct", "disentangle", "sample"})
    Config = SaeCganConfig

    def __init__(self, config: dict[str, Any]):
        super().__init__(config)
        cfg = self.config
        v, f = int(cfg["num_vertices"]), int(cfg["num_faces"])
        self.latent_id, self.latent_exp = int(cfg["latent_id"]), int(cfg["latent_exp"])
        self.identity_names = [str(s) for s in cfg["identity_names"]]
        self.expression_names = [str(s) for s in cfg["expression_names"]]
        self.au_columns = [str(s) for s in cfg.get("au_columns", [])]
        self.condition = str(cfg.get("condition", "class"))
        self.z_id = str(cfg.get("z_id", "onehot"))
        self.noise_dim = int(cfg["noise_dim"])
        n_id, n_exp, k = len(self.identity_names), len(self.expression_names), len(self.au_columns)
        if self.condition == "au" and k < 1:
            raise ValueError("sae-cgan: condition=au needs au_columns")
        id_dim = n_id if self.z_id == "onehot" else int(cfg["id_code_dim"])
        exp_dim = k if self.condition == "au" else n_exp
        act = cfg.get("activation", "leaky_relu")
        lat = self.latent_id + self.latent_exp
        self.register_buffer("faces_buf", torch.zeros(f, 3, dtype=torch.int64))
        self.register_buffer("mean_face", torch.zeros(v, 3))
        self.register_buffer("offset_scale", torch.ones(()))
        self.register_buffer("id_table", torch.eye(n_id, id_dim))
        self.register_buffer("code_mean", torch.zeros(lat))
        self.register_buffer("code_std", torch.ones(lat))
        self.register_buffer("neutral_code", torch.zeros(self.latent_exp))
        self.register_buffer("mean_identity_code", torch.zeros(self.latent_id))
        self.register_buffer("au_class_mean", torch.zeros(n_exp, k))
        self.register_buffer("au_mean", torch.zeros(k))
        self.register_buffer("au_std", torch.ones(k))
        self.id_encoder = MLP(3 * v, cfg["encoder_hidden"], self.latent_id, act)
        self.exp_encoder = MLP(3 * v, cfg["encoder_hidden"], self.latent_exp, act)
        self.decoder = MLP(lat, cfg["decoder_hidden"], 3 * v, act)
        self.id_head = nn.Linear(self.latent_id, n_id)
        self.exp_head = nn.Linear(self.latent_exp, exp_dim)
        self.gen_id = MLP(self.noise_dim + id_dim, cfg["gen_hidden"], self.latent_id, act)
        self.gen_exp = MLP(self.noise_dim + id_dim + exp_dim, cfg["gen_hidden"], self.latent_exp, act)
        self.dis_trunk = MLP(lat, list(cfg["dis_hidden"])[:-1], list(cfg["dis_hidden"])[-1], act) \
            if cfg["dis_hidden"] else nn.Identity()
        trunk_out = int(cfg["dis_hidden"][-1]) if cfg["dis_hidden"] else lat
        self.dis_act = _ACTIVATIONS[act]() if cfg["dis_hidden"] else nn.Identity()
        self.dis_src = nn.Linear(trunk_out, 1)
        self.dis_id = nn.Linear(trunk_out, n_id)
        self.dis_exp = nn.Linear(trunk_out, exp_dim)
        self.residual = str(cfg.get("residual", "none"))
        if self.residual not in RESIDUALS:
            raise ValueError(f"sae-cgan config: residual expected one of {list(RESIDUALS)}, got {self.residual!r}")
        self.prior = LinearPrior(3 * v, self.latent_id, self.latent_exp) if self.residual == "linear" else None

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                              error_msgs):
        # models saved before the AU standardisation existed: identity standardisation (as trained)
        for name in ("au_mean", "au_std"):
            state_dict.setdefault(prefix + name, getattr(self, name).detach().clone())
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                                      error_msgs)

    # -- construction ---------------------------------------------------------------------------
    @classmethod
    def build(cls, mean_face: Any, faces: Any, offset_scale: float, identity_names: Sequence[str],
              expression_names: Sequence[str], config: SaeCganConfig | None = None,
              au_columns: Sequence[str] = (), au_aliases: Mapping[str, Sequence[str]] | None = None) -> "SaeCgan":
        """A fresh model; the decoder's output layer starts at zero (an untrained model gives the
        mean face; with ``residual="linear"`` the encoders' output layers too, and the untrained
        SAE is the linear model once :meth:`set_prior` has set it). With ``z_id=gaussian`` the
        identity conditions are drawn from N(0, I) with a generator seeded by ``config.seed``.

        Args:
            mean_face: (V, 3) float mm, the training mean face.
            faces: (F, 3) int triangles.
            offset_scale: mm, the divisor of the offsets (> 0).
            identity_names, expression_names: the class vocabularies (>= 1 each).
            config: architecture (defaults if None).
            au_columns: the store's "au" columns (needed for ``condition=au``).
            au_aliases: the store's names of groups of "au" columns (``Store.label_aliases``,
                e.g. FACS "AU12" for both smile shapes), kept for :meth:`au_vector`.
        """
        config = config or SaeCganConfig()
        config.validate()
        mean_face, faces = check_template(mean_face, faces, "sae-cgan")
        if not offset_scale > 0:
            raise ValueError(f"sae-cgan: expected offset_scale > 0, got {offset_scale}")
        if len(identity_names) < 1 or len(expression_names) < 1:
            raise ValueError("sae-cgan: needs at least one identity class and one expression class")
        if config.condition == "au" and len(au_columns) < 1:
            raise ValueError("sae-cgan: condition=au needs a store with an 'au' label array")
        model = cls({
            "num_vertices": int(mean_face.shape[0]), "num_faces": int(faces.shape[0]),
            "latent_id": int(config.latent_id), "latent_exp": int(config.latent_exp),
            "encoder_hidden": [int(c) for c in config.encoder_hidden],
            "decoder_hidden": [int(c) for c in config.decoder_hidden],
            "gen_hidden": [int(c) for c in config.gen_hidden], "dis_hidden": [int(c) for c in config.dis_hidden],
            "activation": config.activation, "noise_dim": int(config.noise_dim), "z_id": config.z_id,
            "id_code_dim": int(config.id_code_dim), "condition": config.condition,
            "identity_names": [str(s) for s in identity_names],
            "expression_names": [str(s) for s in expression_names],
            "au_columns": [str(s) for s in au_columns], "neutral_from": "neutral",
            "au_aliases": {str(k): [str(c) for c in v] for k, v in (au_aliases or {}).items()},
            "residual": config.residual,
        })
        model.faces_buf.copy_(torch.from_numpy(np.array(faces)))
        model.mean_face.copy_(torch.from_numpy(mean_face))
        model.offset_scale.fill_(float(offset_scale))
        if config.z_id == "gaussian":
            gen = torch.Generator().manual_seed(int(config.seed) + 0x51D)
            model.id_table.copy_(torch.randn(model.id_table.shape, generator=gen))
        with torch.no_grad():
            model.decoder.out.weight.zero_()
            model.decoder.out.bias.zero_()
            if model.prior is not None:
                zero_last_layer(model.id_encoder)
                zero_last_layer(model.exp_encoder)
        return model

    def set_prior(self, prior: LinearPrior) -> None:
        """Copy a fitted :class:`LinearPrior` (mm, this model's vertex count and code sizes) into
        the model (``residual="linear"``)."""
        if self.prior is None:
            raise ValueError("sae-cgan: set_prior needs residual='linear'")
        if (prior.dim, prior.latent_id, prior.latent_exp) != (self.prior.dim, self.latent_id, self.latent_exp):
            raise ValueError(f"sae-cgan: expected a prior of (dim, latent_id, latent_exp) = "
                             f"{(self.prior.dim, self.latent_id, self.latent_exp)}, got "
                             f"{(prior.dim, prior.latent_id, prior.latent_exp)}")
        self.prior.load_state_dict(prior.state_dict())

    # -- checks ---------------------------------------------------------------------------------
    def _check_faces(self, verts: Any, who: str) -> Tensor:
        from facefactor.models._checks import check_vertex_batch

        return check_vertex_batch(verts, self.num_vertices, who)

    def _code(self, codes: Codes, name: str, who: str) -> Tensor:
        from facefactor.models._checks import check_code

        return check_code(getattr(codes, name), name, self.latent_id if name == "identity" else self.latent_exp, who)

    # -- SAE --------------------------------------------------------------------------------------
    def offsets(self, verts: Tensor) -> Tensor:
        """Normalised flattened offsets (B, 3V) of faces (B, V, 3) mm."""
        return ((verts - self.mean_face.to(verts.dtype)) / self.offset_scale.to(verts.dtype)).flatten(1)

    def encode_offsets(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(mu_id (B, L_id), mu_exp (B, L_exp)) of normalised offsets x (B, 3V): E_i(x), E_e(x),
        plus the linear model's codes with ``residual="linear"``."""
        zi, ze = self.id_encoder(x), self.exp_encoder(x)
        if self.prior is not None:
            c_id, c_exp = self.prior.codes(self.mean_face.to(x.dtype).reshape(1, -1) + x * self.offset_scale)
            zi, ze = zi + c_id, ze + c_exp
        return zi, ze

    def encode(self, verts: Tensor) -> Codes:
        """Codes.identity = mu_id (B, L_id), Codes.expression = mu_exp (B, L_exp) of faces (B, V, 3) mm."""
        zi, ze = self.encode_offsets(self.offsets(self._check_faces(verts, "sae-cgan.encode")))
        return Codes(identity=zi, expression=ze)

    def decode_offsets(self, z_id: Tensor, z_exp: Tensor) -> Tensor:
        """The decoder's normalised offsets (B, 3V) of codes (B, L_id), (B, L_exp)."""
        out = self.decoder(torch.cat([z_id, z_exp], dim=1))
        if self.prior is not None:  # the linear face (mm) as normalised offsets
            lin = self.prior(z_id, z_exp) - self.mean_face.to(out.dtype).reshape(1, -1)
            out = out + lin / self.offset_scale.to(out.dtype)
        return out

    def _to_mesh(self, offsets: Tensor) -> Tensor:
        return self.mean_face.to(offsets.dtype) + offsets.view(offsets.shape[0], -1, 3) * self.offset_scale

    def decode(self, codes: Codes) -> Tensor:
        """Faces (B, V, 3) mm from the concatenated identity and expression codes."""
        zi, ze = self._code(codes, "identity", "sae-cgan.decode"), self._code(codes, "expression", "sae-cgan.decode")
        if zi.shape[0] != ze.shape[0]:
            raise ValueError(f"sae-cgan.decode: {zi.shape[0]} identity codes but {ze.shape[0]} expression codes")
        return self._to_mesh(self.decode_offsets(zi, ze))

    def identity_mesh(self, codes: Codes) -> Tensor:
        """The identity code decoded with the neutral expression code (B, V, 3) mm."""
        zi = self._code(codes, "identity", "sae-cgan.identity_mesh")
        return self._to_mesh(self.decode_offsets(zi, self.neutral_code.to(zi.dtype).expand(zi.shape[0], -1)))

    def expression_mesh(self, codes: Codes) -> Tensor:
        """The mean training identity code decoded with the expression code (B, V, 3) mm."""
        ze = self._code(codes, "expression", "sae-cgan.expression_mesh")
        return self._to_mesh(self.decode_offsets(self.mean_identity_code.to(ze.dtype).expand(ze.shape[0], -1), ze))

    def classify(self, codes: Codes) -> tuple[Tensor, Tensor]:
        """The SAE heads: identity logits (B, C_id) and expression logits (B, C_exp) (or, with
        ``condition=au``, AU predictions (B, K) in the store's units)."""
        exp = self.exp_head(self._code(codes, "expression", "sae-cgan.classify"))
        if self.condition == "au":
            exp = self.unstandardize_au(exp)
        return self.id_head(self._code(codes, "identity", "sae-cgan.classify")), exp

    def standardize_au(self, au: Tensor) -> Tensor:
        """AU vectors (B, K) in the store's units -> standardised ``(au - au_mean) / au_std``."""
        return (au - self.au_mean.to(au.dtype)) / self.au_std.to(au.dtype)

    def unstandardize_au(self, au_std: Tensor) -> Tensor:
        """The inverse of :meth:`standardize_au`."""
        return au_std * self.au_std.to(au_std.dtype) + self.au_mean.to(au_std.dtype)

    def scale_expression(self, codes: Codes, x: float | Tensor) -> Codes:
        """Codes with the expression's intensity scaled: ``neutral + x (expression - neutral)``.

        Args:
            codes: with an expression code (B, L_exp).
            x: a number or (B,) per face (0: neutral, 1: unchanged, > 1 extrapolates).
        """
        ze = self._code(codes, "expression", "sae-cgan.scale_expression")
        x = torch.as_tensor(x, dtype=ze.dtype, device=ze.device)
        if x.ndim > 1 or (x.ndim == 1 and x.shape[0] != ze.shape[0]):
            raise ValueError(f"sae-cgan.scale_expression: expected a number or ({ze.shape[0]},) intensities, "
                             f"got shape {tuple(x.shape)}")
        x = x.reshape(-1, 1) if x.ndim == 1 else x
        n = self.neutral_code.to(ze.dtype)
        return codes.with_(expression=n + x * (ze - n))

    # -- GAN --------------------------------------------------------------------------------------
    def discriminate(self, codes_std: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Discriminator heads of standardised codes (B, L_id + L_exp): source logit (B,),
        identity logits (B, C_id), expression logits (B, C_exp) or AU predictions (B, K)."""
        h = self.dis_act(self.dis_trunk(codes_std))
        return self.dis_src(h).squeeze(-1), self.dis_id(h), self.dis_exp(h)

    def generate_std(self, noise: Tensor, c_id: Tensor, c_exp: Tensor, c_id_exp: Tensor | None = None) -> Tensor:
        """Standardised fake codes (B, L_id + L_exp) = (G_id(z, c_id), G_exp(z, c_id', c_exp)).

        ``c_id_exp`` (default ``c_id``) is the identity condition given to G_exp: another
        identity's transfers its identity-specific expression details (style transfer). With
        ``condition=au``, ``c_exp`` (B, K) is in the store's AU units and is standardised here.
        """
        if self.condition == "au":
            c_exp = self.standardize_au(c_exp)
        gi = self.gen_id(torch.cat([noise, c_id], dim=1))
        ge = self.gen_exp(torch.cat([noise, c_id if c_id_exp is None else c_id_exp, c_exp], dim=1))
        return torch.cat([gi, ge], dim=1)

    def standardize(self, z_id: Tensor, z_exp: Tensor) -> Tensor:
        return (torch.cat([z_id, z_exp], dim=1) - self.code_mean) / self.code_std

    def destandardize(self, codes_std: Tensor) -> Codes:
        z = codes_std * self.code_std + self.code_mean
        return Codes(identity=z[:, :self.latent_id], expression=z[:, self.latent_id:])

    def exp_condition(self, expression_class: Tensor) -> Tensor:
        """c_exp (B, D_exp) of expression classes (B,): one-hot, or the class's mean AU vector."""
        if self.condition == "au":
            return self.au_class_mean[expression_class]
        return F.one_hot(expression_class, len(self.expression_names)).to(self.mean_face.dtype)

    def _class_index(self, value: Any, names: list[str], what: str, n: int, who: str) -> Tensor:
        if isinstance(value, Tensor):
            idx = value.to(torch.int64).reshape(-1)
        elif isinstance(value, str):
            if value not in names:
                raise ValueError(f"{who}: unknown {what} {value!r} (classes: {names[:10]})")
            idx = torch.tensor([names.index(value)])
        elif isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            idx = torch.tensor([int(value)])
        else:
            raise TypeError(f"{who}: expected a {what} class as int, name or tensor, got {type(value).__name__}")
        if idx.numel() and (idx.min() < 0 or idx.max() >= len(names)):
            raise ValueError(f"{who}: {what} class out of range [0, {len(names)}): {idx.tolist()[:5]}")
        if idx.numel() == 1:
            idx = idx.expand(n)
        if idx.numel() != n:
            raise ValueError(f"{who}: expected 1 or {n} {what} classes, got {idx.numel()}")
        return idx.to(self.mean_face.device)

    def au_vector(self, aus: Mapping[str, float]) -> Tensor:
        """The "au" label vector (K,) of action-unit intensities, e.g. ``{"AU6": 1, "AU12": 1}``.

        Keys are the store's column names or the names the store gave groups of them (its "au"
        label aliases, e.g. FACS action units for ICT shapes: ``AU12`` sets both smile columns);
        unnamed columns are 0.
        """
        aliases = self.config.get("au_aliases", {})
        if not self.au_columns:
            raise ValueError("sae-cgan.au_vector: this model has no AU columns (trained on a store without 'au')")
        out = torch.zeros(len(self.au_columns), dtype=self.mean_face.dtype)
        for name, value in aus.items():
            cols = aliases.get(str(name).upper(), (name,)) if str(name) not in self.au_columns else (name,)
            missing = [c for c in cols if c not in self.au_columns]
            if missing:
                raise ValueError(f"sae-cgan.au_vector: action unit {name!r} maps to {missing} not in the "
                                 f"model's AU columns")
            for c in cols:
                out[self.au_columns.index(c)] = float(value)
        return out.to(self.mean_face.device)

    def generate_codes(self, identity_class: Any, expression: Any = None, intensity: float | Tensor = 1.0,
                       n: int = 1, generator: torch.Generator | None = None, style_identity: Any = None) -> Codes:
        """Codes from the generators for chosen conditions.

        Args:
            identity_class: int, name or (n,) tensor of identity classes.
            expression: an expression class (int, name or (n,) tensor; with ``condition=au`` its
                mean AU vector), or with ``condition=au`` an AU vector (K,) / (n, K) float tensor
                or a dict of action units (see :meth:`au_vector`). None: the neutral class if
                the vocabulary has "NE"/"neutral", else class 0.
            intensity: expression intensity (see :meth:`scale_expression`).
            n: number of codes (noise draws).
            generator: for the noise.
            style_identity: identity class whose condition G_exp gets instead of
                ``identity_class``'s (style transfer by swapping z_id inside G_exp); None: the same.
        """
        who = "sae-cgan.generate"
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"{who}: expected a count n >= 1, got {n!r}")
        dtype, device = self.mean_face.dtype, self.mean_face.device
        c_id = self.id_table[self._class_index(identity_class, self.identity_names, "identity", n, who)]
        if isinstance(expression, Mapping):
            expression = self.au_vector(expression)
        if isinstance(expression, Tensor) and expression.is_floating_point():
            if self.condition != "au":
                raise ValueError(f"{who}: AU vectors need a model trained with condition=au")
            c_exp = expression.to(device, dtype).reshape(-1, len(self.au_columns)).expand(n, -1) \
                if expression.numel() == len(self.au_columns) else expression.to(device, dtype)
            if c_exp.shape != (n, len(self.au_columns)):
                raise ValueError(f"{who}: expected an AU vector of shape ({len(self.au_columns)},) or "
                                 f"({n}, {len(self.au_columns)}), got {tuple(expression.shape)}")
        else:
            if expression is None:
                expression = next((i for i, s in enumerate(self.expression_names)
                                   if s.lower() in ("ne", "neutral")), 0)
            c_exp = self.exp_condition(self._class_index(expression, self.expression_names, "expression", n, who))
        noise = torch.randn(n, self.noise_dim, generator=generator,
                            device=generator.device if generator is not None else device, dtype=dtype).to(device)
        c_style = None if style_identity is None else \
            self.id_table[self._class_index(style_identity, self.identity_names, "identity", n, who)].to(dtype)
        codes = self.destandardize(self.generate_std(noise, c_id.to(dtype), c_exp, c_style))
        return self.scale_expression(codes, intensity)

    def generate(self, identity_class: Any, expression: Any = None, intensity: float | Tensor = 1.0, n: int = 1,
                 generator: torch.Generator | None = None, style_identity: Any = None) -> Tensor:
        """Faces (n, V, 3) mm of :meth:`generate_codes` decoded."""
        return self.decode(self.generate_codes(identity_class, expression, intensity, n, generator, style_identity))

    def mix_expressions(self, codes: Codes, other: Codes, weights: tuple[float, float] = (1.0, 1.0)) -> Codes:
        """Superimpose two expressions (Fig. 7): ``neutral + w0 (e0 - neutral) + w1 (e1 - neutral)``
        with ``codes``' identity; both (B, L_exp) (or ``other`` (1, L_exp))."""
        e0 = self._code(codes, "expression", "sae-cgan.mix_expressions")
        e1 = self._code(other, "expression", "sae-cgan.mix_expressions")
        if e1.shape[0] not in (1, e0.shape[0]):
            raise ValueError(f"sae-cgan.mix_expressions: {e0.shape[0]} and {e1.shape[0]} expression codes")
        n = self.neutral_code.to(e0.dtype)
        return codes.with_(expression=n + weights[0] * (e0 - n) + weights[1] * (e1 - n))

    def sample(self, n: int, generator: torch.Generator | None = None) -> Codes:
        """``n`` codes from the generators for uniformly random identity and expression classes."""
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ValueError(f"sae-cgan.sample: expected a count n >= 0, got {n!r}")
        if n == 0:
            return Codes(identity=self.mean_face.new_zeros(0, self.latent_id),
                         expression=self.mean_face.new_zeros(0, self.latent_exp))
        dev = generator.device if generator is not None else self.mean_face.device
        ids = torch.randint(len(self.identity_names), (n,), generator=generator, device=dev)
        exps = torch.randint(len(self.expression_names), (n,), generator=generator, device=dev)
        return self.generate_codes(ids, exps, 1.0, n, generator)

    def condition_au(self, codes: Codes, aus: Mapping[str, float] | Tensor, intensity: float = 1.0) -> Codes:
        """Codes with the identity kept and the expression generated for action units.

        The identity condition of G_exp is the identity head's class posterior of each face
        times ``id_table`` (a soft class, so unseen identities work); the noise is zero (the
        prior's mean). Needs ``condition=au``.

        Args:
            codes: with identity codes (B, L_id).
            aus: dict of action units (see :meth:`au_vector`) or an AU vector (K,) / (B, K).
            intensity: then applied by :meth:`scale_expression`.
        """
        if self.condition != "au":
            raise ValueError("sae-cgan.condition_au: needs a model trained with condition=au")
        zi = self._code(codes, "identity", "sae-cgan.condition_au")
        b = zi.shape[0]
        c = self.au_vector(aus) if isinstance(aus, Mapping) else aus.to(zi.device, zi.dtype)
        c = c.reshape(1, -1).expand(b, -1) if c.ndim == 1 else c
        if c.shape != (b, len(self.au_columns)):
            raise ValueError(f"sae-cgan.condition_au: expected AU vectors of shape ({len(self.au_columns)},) or "
                             f"({b}, {len(self.au_columns)}), got {tuple(c.shape)}")
        c_id = torch.softmax(self.id_head(zi), dim=1) @ self.id_table.to(zi.dtype)
        noise = zi.new_zeros(b, self.noise_dim)
        ge = self.gen_exp(torch.cat([noise, c_id, self.standardize_au(c.to(zi.dtype))], dim=1))
        mean, std = self.code_mean[self.latent_id:], self.code_std[self.latent_id:]
        return self.scale_expression(codes.with_(expression=ge * std + mean), intensity)

    def forward(self, verts: Tensor) -> Tensor:
        """Reconstruction (B, V, 3) of ``verts`` (B, V, 3), mm."""
        return self.reconstruct(verts)

    def sae_parameters(self) -> list[nn.Parameter]:
        return [p for m in (self.id_encoder, self.exp_encoder, self.decoder, self.id_head, self.exp_head)
                for p in m.parameters()]

    def generator_parameters(self) -> list[nn.Parameter]:
        return [*self.gen_id.parameters(), *self.gen_exp.parameters()]

    def discriminator_parameters(self) -> list[nn.Parameter]:
        return [p for m in (self.dis_trunk, self.dis_src, self.dis_id, self.dis_exp) for p in m.parameters()]

    # -- training -------------------------------------------------------------------------------
    @classmethod
    def train_model(cls, store: Any, train_indices: Any, config: SaeCganConfig, run_dir: Path) -> "SaeCgan":
        """Train the SAE (``run_dir/sae``), then the cGAN on its codes of the training samples
        (``run_dir/gan``), each with the shared Trainer; ``resume=true`` continues either stage.

        Raises:
            ValueError: no training samples; ``condition=au`` on a store without an "au" label.
        """
        from facefactor.models.sae_cgan_train import train_sae_cgan

        return train_sae_cgan(cls, store, train_indices, config, run_dir)

