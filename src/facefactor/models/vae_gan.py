"""The PointNet VAE-GAN with an identity discriminator (Gu 2024, thesis chapter 3), ``vae-gan``.

Gu, "Controllable and explainable 3D face models", §3.1-3.2 and Appendix B.1. A face X (V, 3),
seen as a point cloud, is the sum of an identity shape and an expression deformation (eq. 3.1)::

    X = X_id + dX,   X_hat_id = Dec_id(z_id),   dX_hat = Dec_exp(z_exp),   X_hat = X_hat_id + dX_hat,

where a PointNet encoder (shared per-point MLP, max pooling, fully connected layers;
:class:`facefactor.nn.pointnet.PointNet`) gives the mean and log-variance of the Gaussian
posteriors of ``z_id`` and ``z_exp`` (§3.1.2), and the two decoders are MLPs of the same
architecture (Appendix B.1: 256 hidden units) mapping a code to all V x 3 coordinates.

An identity discriminator D_ID decides whether a pair of faces shares an identity (§3.1.3). It
is a PointNet on the per-vertex concatenation of the two faces, (V, 6): the faces share one
topology, so vertex v of both faces side by side lets the very first per-point layer compare
corresponding points (a difference of positions is one linear map away), which a two-stream
PointNet could only do after pooling each face to a global vector. Its input order is
(candidate, input face): real pairs are (another scan of the input's identity, input), fake pairs
(a scan of another identity, input) when it is pretrained (§3.2.2, 1:1) and (predicted identity
X_hat_id, input) in the joint training (eq. 3.4); the generator learns to make its identity
shapes pass as the same person's scans, pulling them towards what all of a person's expressions
share, the "apathy" face. Without neutral ground truth this is what makes the identity branch
neutral; ``neutral_gt`` and ``id_dis`` switch the thesis's four variants (Tables 3.5-3.7).

The generator minimises eq. 3.5 (see :mod:`facefactor.models.vae_gan_losses`)::

    lambda1 (alpha1 MSE(X_hat, X) + alpha2 MSE(dX_hat, dX_target)) + lambda2 (KL_id + KL_exp)
      + lambda3 (-log D_ID(X_hat_id, X)) + lambda4 |mu_id(X) - mu_id(X_hat_id)|_1 + lambda5 |L X_hat_id|^2

with ``dX_target = X - X_neutral`` given neutral ground truth, else the same expression on the
global mean face. Coordinates are normalised inside the model, ``(x - center) / scale`` with the
training mean face fitting a sphere of diameter 1 (Gu §3.2.1), so the loss weights do not depend
on the unit; the model's inputs and outputs are millimetres.

``residual="linear"`` (not in the thesis; ``"none"``, the default, is its model) builds both
branches on top of the closed-form linear identity + expression model fitted on the same training
faces (:class:`facefactor.models.residual.LinearPrior`, in millimetres): with ``c_id(X)``,
``c_exp(X)`` its standardised least-squares codes, ``M + B_id (sd_id z)`` its identity mesh and
``B_exp (sd_exp z)`` its expression offset, and ``n(.)`` the model's normalisation::

    mu_id = c_id(X) + PointNet_mu_id(X),          mu_exp = c_exp(X) + PointNet_mu_exp(X),
    X_hat_id = n(M + B_id (sd_id z_id)) + s MLP_id(z_id),   dX_hat = B_exp (sd_exp z_exp) / scale + s MLP_exp(z_exp),

where the encoder's output layer and the decoders' last layers start at zero, so the untrained
model (posterior means) is the linear model. ``s`` (buffer ``residual_scale``) is the RMS offset
of the training faces from their mean over ``scale``: the residual networks output in units of
the data's spread (a few mm), not of the face's diameter (the normalised unit, ~50x more), so an
optimizer step moves the face by as little as it does in CoMA's per-vertex normalised units (on
the test store, tiny config: held-out error 0.652 -> 0.643 mm at the best of four epochs with
it, 1.71 without). The log-variances start at :data:`RESIDUAL_LOGVAR_INIT` (a posterior sd of 5%
of the training codes' spread, whose samples move the face by little beside its
reconstruction), and the KL of eq. 3.6 then has the linear
codes, standardised, under its N(0, I) prior. The losses, D_ID and the interface are unchanged.
The linear codes need vertex correspondence, so such a model encodes registered faces only
(:meth:`VaeGan.encode_points` raises).

Codes: ``Codes.identity`` = mu_id (B, L_id), ``Codes.expression`` = mu_exp (B, L_exp), the
posterior means (deterministic). ``identity_mesh`` is X_hat_id; ``expression_mesh`` places dX_hat
on the training mean face. :meth:`VaeGan.encode_points` encodes raw point clouds of any size
without correspondence (the encoder is permutation invariant and pools over any number of points).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor, nn

from facefactor._batching import batches
from facefactor.models._checks import check_template
from facefactor.models.base import Codes, FaceModel, register_model
from facefactor.models.residual import RESIDUALS, LinearPrior, RecipeConfig
from facefactor.models.vae_gan_losses import LOGVAR_RANGE, LossWeights
from facefactor.nn import MLP
from facefactor.nn.pointnet import ACTIVATIONS, NORMS, PointNet
from facefactor.train.trainer import OptimizerConfig

__all__ = [
    "VaeGanConfig",
    "VaeGan",
    "Posterior",
    "GeneratorOutput",
    "MLPDecoder",
    "point_cloud_errors",
    "EXP_TARGET_KEYS",
    "RESIDUAL_LOGVAR_INIT",
]

#: How samples are grouped for the mean-face expression targets without neutral ground truth.
EXP_TARGET_KEYS = ("expression", "expression_intensity")
#: ``residual="linear"``: the encoder's log-variances at the start (posterior sd e^-3 ~ 0.05).
RESIDUAL_LOGVAR_INIT = -6.0


def _gu_optimizer() -> OptimizerConfig:
    # Gu §3.2.2: Adam, initial learning rate 1e-4, decayed by 0.7 every 50 epochs.
    return OptimizerConfig(name="adam", lr=1e-4, schedule="step", gamma=0.7, step_size=50)


@dataclass
class VaeGanConfig(RecipeConfig):
    """Training config of the VAE-GAN: the shared loop's settings and the recipe switches
    (:class:`facefactor.models.residual.RecipeConfig`) plus these.

    Defaults are Gu's FaceScape settings (§3.2.2); ``configs/vae-gan-{coma,bu,scape}.yaml`` hold
    the three datasets' presets, ``configs/vae-gan-cpu.yaml`` these networks on the leaderboard's
    cpu budget (shorter epochs, ``faces_per_epoch``).

    Attributes:
        latent_id: size of z_id (Gu: 4 CoMA, 40 BU-3DFE, 64 FaceScape).
        latent_exp: size of z_exp (same as latent_id in Gu).
        encoder_point_channels: widths of the encoder's per-point MLP.
        encoder_head_channels: hidden widths of the encoder's fully connected layers.
        decoder_hidden: hidden widths of each decoder MLP (Appendix B.1: 256).
        dis_point_channels: widths of D_ID's per-point MLP.
        dis_head_channels: hidden widths of D_ID's fully connected layers.
        norm: normalisation in the PointNets ("batch" as in PointNet, "layer" or "none"). Batch
            norm in the fully connected layers scales the small differences between faces up to
            unit variance; without it the tiny test runs barely leave the mean face in 300 steps.
        activation: "relu", "leaky_relu" or "elu".
        drop_last: drop the smaller last batch each epoch (required by batch norm, true here).
        neutral_gt: expression targets from each identity's neutral scan ("Ours+ne-gt") instead
            of the mean-face expressions ("Ours").
        id_dis: train with the identity discriminator.
        exp_target_key: without neutral GT, group samples by "expression" label or by
            "expression_intensity" (label and intensity, for leveled data such as BU-3DFE).
        lambda1 .. lambda5, alpha1, alpha2: the loss weights of eq. 3.5 and 3.8. Gu gives
            lambda1 and lambda3 (§3.2.2); lambda2 = 1e-3, lambda4 = 1 and lambda5 = 1000 are
            ours (L_lap is a mean of squared norms like the MSE, so lambda5 ~ lambda1 weighs a
            Laplacian residual like a reconstruction error of the same size).
        lap_only_without_neutral_gt: apply L_lap only when ``neutral_gt`` is false (Gu §3.2.2).
        dis_pretrain_epochs: epochs of D_ID pretraining before the joint training (Gu: 50 CoMA,
            100 BU-3DFE and FaceScape); 0 for none.
        dis_pretrain_batch_size: its batch (Gu: 32).
        faces_per_epoch: faces in an epoch of the joint training, each drawn uniformly (with
            replacement, by the run's seeded generator) from the training faces; 0 (default) for
            Gu's epochs, every training face once. A budget switch (configs/vae-gan-cpu.yaml): the
            networks and losses are unchanged, an epoch is shorter, so that the learning curve
            and early stopping see the model more often than once per full pass.
        dis_pretrain_faces_per_epoch: the same for D_ID's pretraining epochs; 0 for full epochs.
        residual: ``"none"`` (the thesis's networks) or ``"linear"`` (the linear identity +
            expression model of the training faces plus the networks' residual; see the module
            docstring). Needs a neutral face of every training identity. The linear model, and the
            normalisation, are fitted on ALL the training faces (those of ``val_fraction`` too), the
            networks on the faces left after the hold-out: the held-out identities are in-sample
            for the prior, so early stopping keeps a trained epoch only where it beats the prior
            there (conservative).
        val_fraction: share of the training samples held out for validation (by ``seed``); with
            it the returned model is the best one on the held-out faces' E_avd (``keep_best``).
        val_by: what ``val_fraction`` holds out: ``"sample"`` (random faces) or ``"identity"``
            (whole identities, so that early stopping measures generalisation to new faces).
        part_swap: probability that a face of the joint training is replaced, batch by batch, by
            a composite with the nose, eyes and mouth of another training identity's face of the
            same expression, Laplacian-blended (:class:`facefactor.data.PartSwapAugment`, Gu 2024
            §4.1.4). A composite is a new identity: its D_ID partner is the composite of the same
            donor identity onto the partner face (of the partner's expression; the composite itself
            when the donor has no such face), and with ``neutral_gt`` its expression target is the
            composite minus the composite of the two identities' neutrals. D_ID's pretraining sees
            real scans only. 0 (default) for none; needs part labels.
        optimizer: the generator's optimizer and schedule.
        dis_optimizer: D_ID's optimizer and schedule (pretraining and joint training).
    """

    epochs: int = 280
    batch_size: int = 32
    drop_last: bool = True
    latent_id: int = 64
    latent_exp: int = 64
    encoder_point_channels: list[int] = field(default_factory=lambda: [64, 128, 1024])
    encoder_head_channels: list[int] = field(default_factory=lambda: [512, 256])
    decoder_hidden: list[int] = field(default_factory=lambda: [256])
    dis_point_channels: list[int] = field(default_factory=lambda: [64, 128, 1024])
    dis_head_channels: list[int] = field(default_factory=lambda: [512, 256])
    norm: str = "batch"
    activation: str = "relu"
    neutral_gt: bool = True
    id_dis: bool = True
    exp_target_key: str = "expression"
    lambda1: float = 5000.0
    lambda2: float = 1e-3
    lambda3: float = 5e-4
    lambda4: float = 1.0
    lambda5: float = 1000.0
    alpha1: float = 1.0
    alpha2: float = 1.0
    lap_only_without_neutral_gt: bool = True
    dis_pretrain_epochs: int = 100
    dis_pretrain_batch_size: int = 32
    faces_per_epoch: int = 0
    dis_pretrain_faces_per_epoch: int = 0
    optimizer: OptimizerConfig = field(default_factory=_gu_optimizer)
    dis_optimizer: OptimizerConfig = field(default_factory=_gu_optimizer)

    def validate(self) -> None:
        super().validate()
        for name in ("latent_id", "latent_exp", "dis_pretrain_batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"config {name}: expected >= 1, got {getattr(self, name)}")
        for name in ("encoder_point_channels", "dis_point_channels"):
            widths = getattr(self, name)
            if not widths or any(c < 1 for c in widths):
                raise ValueError(f"config {name}: expected a non-empty list of positive widths, got {widths}")
        for name in ("encoder_head_channels", "decoder_hidden", "dis_head_channels"):
            if any(c < 1 for c in getattr(self, name)):
                raise ValueError(f"config {name}: expected positive widths, got {getattr(self, name)}")
        if self.norm not in NORMS:
            raise ValueError(f"config norm: expected one of {list(NORMS)}, got {self.norm!r}")
        if self.norm == "batch":
            for name in ("batch_size", "dis_pretrain_batch_size"):
                if getattr(self, name) < 2:
                    raise ValueError(f"config {name}: batch norm (norm=batch) needs batches of at least 2, "
                                     f"got {getattr(self, name)}")
            if not self.drop_last:
                raise ValueError("config drop_last: batch norm (norm=batch) needs drop_last=true (a last batch "
                                 "of one sample cannot be normalised)")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"config activation: expected one of {sorted(ACTIVATIONS)}, got {self.activation!r}")
        if self.exp_target_key not in EXP_TARGET_KEYS:
            raise ValueError(f"config exp_target_key: expected one of {list(EXP_TARGET_KEYS)}, "
                             f"got {self.exp_target_key!r}")
        for name in ("lambda1", "lambda2", "lambda3", "lambda4", "lambda5", "alpha1", "alpha2"):
            if getattr(self, name) < 0:
                raise ValueError(f"config {name}: expected >= 0, got {getattr(self, name)}")
        for name in ("dis_pretrain_epochs", "faces_per_epoch", "dis_pretrain_faces_per_epoch"):
            if getattr(self, name) < 0:
                raise ValueError(f"config {name}: expected >= 0, got {getattr(self, name)}")
        for name, batch in (("faces_per_epoch", "batch_size"),
                            ("dis_pretrain_faces_per_epoch", "dis_pretrain_batch_size")):
            n, b = getattr(self, name), getattr(self, batch)
            if 0 < n < b and self.drop_last:
                raise ValueError(f"config {name}: {n} faces make no batch of {batch}={b} with drop_last=true "
                                 f"(expected 0 or >= {b})")
        self.optimizer.validate()
        self.dis_optimizer.validate()

    def loss_weights(self) -> LossWeights:
        """The weights of eq. 3.5 / 3.8 this config trains with (L_lap switched as configured)."""
        lap = 0.0 if (self.lap_only_without_neutral_gt and self.neutral_gt) else self.lambda5
        return LossWeights(lambda1=self.lambda1, lambda2=self.lambda2, lambda3=self.lambda3 if self.id_dis else 0.0,
                           lambda4=self.lambda4, lambda5=lap, alpha1=self.alpha1, alpha2=self.alpha2)


class Posterior(NamedTuple):
    """The encoder's diagonal Gaussian posteriors; each (B, L) float."""

    mu_id: Tensor
    logvar_id: Tensor
    mu_exp: Tensor
    logvar_exp: Tensor


class GeneratorOutput(NamedTuple):
    """One generator pass on normalised faces (all (B, V, 3) normalised, codes (B, L)).

    Attributes:
        posterior: the encoder's posteriors.
        z_id, z_exp: the codes decoded (samples in training, the means otherwise).
        identity: X_hat_id.
        deformation: dX_hat.
        face: X_hat = X_hat_id + dX_hat (eq. 3.1).
    """

    posterior: Posterior
    z_id: Tensor
    z_exp: Tensor
    identity: Tensor
    deformation: Tensor
    face: Tensor


class MLPDecoder(MLP):
    """A code to all vertex coordinates: ``Linear -> act -> ... -> Linear(V * 3)`` (Gu, Fig. B.1).

    Shapes:
        - input: (B, L) float
        - output: (B, V, 3)

    Args:
        latent: L.
        num_vertices: V.
        hidden: hidden widths (Gu: one layer of 256).
        activation: a key of :data:`facefactor.nn.pointnet.ACTIVATIONS`.
    """

    def __init__(self, latent: int, num_vertices: int, hidden: list[int], activation: str = "relu"):
        super().__init__(latent, hidden, int(num_vertices) * 3, activation)
        self.num_vertices = int(num_vertices)

    def forward(self, z: Tensor) -> Tensor:
        return super().forward(z).view(z.shape[0], self.num_vertices, 3)


@register_model("vae-gan")
class VaeGan(FaceModel):
    """The PointNet VAE-GAN of Gu (2024, ch. 3); see the module docstring.

    Buffers: ``faces_buf`` (F, 3) int64; ``center`` (3,) and ``scale`` () float32, the
    normalisation ``(x - center) / scale`` (mm); ``mean_face`` (V, 3) float32, the training mean
    face in mm (the face ``expression_mesh`` puts expressions on).

    Config keys (``model.json``): num_vertices, num_faces, latent_id, latent_exp,
    encoder_point_channels, encoder_head_channels, decoder_hidden, dis_point_channels,
    dis_head_channels, norm, activation, id_dis (whether the discriminator is part of the model),
    neutral_gt (how it was trained; informative), residual ("none" when absent: models saved
    before the switch). With ``residual="linear"`` also the buffers of ``prior``
    (:class:`LinearPrior`: mean, basis_id, basis_exp, pinv, sd_id, sd_exp; mm) and
    ``residual_scale`` ().
    """

    capabilities = frozenset({"reconstruct", "disentangle", "sample"})
    Config = VaeGanConfig
    normalization = ("center", "scale")  # points or vertices (..., 3) in mm

    def __init__(self, config: dict[str, Any]):
        super().__init__(config)
        cfg = self.config
        v, f = int(cfg["num_vertices"]), int(cfg["num_faces"])
        self.latent_id, self.latent_exp = int(cfg["latent_id"]), int(cfg["latent_exp"])
        norm, act = cfg.get("norm", "batch"), cfg.get("activation", "relu")
        self.register_buffer("faces_buf", torch.zeros(f, 3, dtype=torch.int64))
        self.register_buffer("center", torch.zeros(3))
        self.register_buffer("scale", torch.ones(()))
        self.register_buffer("mean_face", torch.zeros(v, 3))
        self.encoder = PointNet(3, cfg["encoder_point_channels"], cfg["encoder_head_channels"],
                                out_channels=2 * (self.latent_id + self.latent_exp), norm=norm, activation=act)
        self.id_decoder = MLPDecoder(self.latent_id, v, cfg["decoder_hidden"], act)
        self.exp_decoder = MLPDecoder(self.latent_exp, v, cfg["decoder_hidden"], act)
        self.discriminator = (PointNet(6, cfg["dis_point_channels"], cfg["dis_head_channels"], out_channels=1,
                                       norm=norm, activation=act) if cfg.get("id_dis", True) else None)
        self.residual = str(cfg.get("residual", "none"))
        if self.residual not in RESIDUALS:
            raise ValueError(f"vae-gan config: residual expected one of {list(RESIDUALS)}, got {self.residual!r}")
        self.prior = LinearPrior(3 * v, self.latent_id, self.latent_exp) if self.residual == "linear" else None
        if self.prior is not None:
            self.register_buffer("residual_scale", torch.ones(()))

    # -- construction ---------------------------------------------------------------------------
    @classmethod
    def build(cls, mean_face: Any, faces: Any, config: VaeGanConfig | None = None) -> "VaeGan":
        """A fresh model on the topology of ``faces``, normalised by the training ``mean_face``.

        The decoders' output layers start at zero weight, with the identity decoder's bias at the
        normalised mean face, so an untrained model predicts the mean face as everybody's
        identity and no expression (with torch's default output initialisation the untrained
        decoders would start tens of millimetres off); the rest is torch's default
        initialisation (seed it for reproducibility). With ``residual="linear"`` the identity
        decoder's bias is zero too (the prior gives the mean), the encoder's output layer is zero
        but for the log-variances' bias (:data:`RESIDUAL_LOGVAR_INIT`), and the prior's buffers
        are to be set (:meth:`set_prior`) before the model is used.

        Args:
            mean_face: (V, 3) float, mm.
            faces: (F, 3) int triangles.
            config: architecture (defaults if None).
        """
        config = config or VaeGanConfig()
        config.validate()
        mean_face, faces = check_template(mean_face, faces, "vae-gan")
        model_config = {
            "num_vertices": int(mean_face.shape[0]), "num_faces": int(faces.shape[0]),
            "latent_id": int(config.latent_id), "latent_exp": int(config.latent_exp),
            "encoder_point_channels": [int(c) for c in config.encoder_point_channels],
            "encoder_head_channels": [int(c) for c in config.encoder_head_channels],
            "decoder_hidden": [int(c) for c in config.decoder_hidden],
            "dis_point_channels": [int(c) for c in config.dis_point_channels],
            "dis_head_channels": [int(c) for c in config.dis_head_channels],
            "norm": config.norm, "activation": config.activation,
            "id_dis": bool(config.id_dis), "neutral_gt": bool(config.neutral_gt),
            "residual": config.residual,
        }
        model = cls(model_config)
        center = mean_face.mean(axis=0)
        radius = float(np.linalg.norm(mean_face - center, axis=1).max())
        scale = 2.0 * radius if radius > 0 else 1.0  # the mean face inside a sphere of diameter 1
        model.faces_buf.copy_(torch.from_numpy(np.array(faces)))
        model.center.copy_(torch.from_numpy(center))
        model.scale.fill_(scale)
        model.mean_face.copy_(torch.from_numpy(mean_face))
        with torch.no_grad():
            for dec in (model.id_decoder, model.exp_decoder):
                dec.out.weight.zero_()
                dec.out.bias.zero_()
            if model.prior is None:
                model.id_decoder.out.bias.copy_(model.normalize(model.mean_face[None])[0].reshape(-1))
            else:  # the untrained model is the linear one (posterior means)
                out = model.encoder.out
                out.weight.zero_()
                out.bias.zero_()
                li, le = model.latent_id, model.latent_exp
                out.bias[li:2 * li].fill_(RESIDUAL_LOGVAR_INIT)
                out.bias[2 * li + le:].fill_(RESIDUAL_LOGVAR_INIT)
        return model

    def set_prior(self, prior: LinearPrior, residual_mm: float) -> None:
        """Copy a fitted :class:`LinearPrior` (mm, this model's vertex count and code sizes) into
        the model (``residual="linear"``), with ``residual_mm`` > 0 the millimetres of one unit of
        the decoders' residual networks (the RMS offset of the training faces from their mean)."""
        if not residual_mm > 0:
            raise ValueError(f"vae-gan: expected residual_mm > 0, got {residual_mm}")
        if self.prior is None:
            raise ValueError("vae-gan: set_prior needs residual='linear'")
        if (prior.dim, prior.latent_id, prior.latent_exp) != (self.prior.dim, self.latent_id, self.latent_exp):
            raise ValueError(f"vae-gan: expected a prior of (dim, latent_id, latent_exp) = "
                             f"{(self.prior.dim, self.latent_id, self.latent_exp)}, got "
                             f"{(prior.dim, prior.latent_id, prior.latent_exp)}")
        self.prior.load_state_dict(prior.state_dict())
        self.residual_scale.fill_(float(residual_mm) / float(self.scale))

    # -- normalised maths -------------------------------------------------------------------------
    def encode_normalized(self, points: Tensor) -> Posterior:
        """Posteriors of normalised point sets (B, P, 3), P any (V for registered faces; with
        ``residual="linear"`` registered faces only: the linear codes are added to the means)."""
        out = self.encoder(points)
        li, le = self.latent_id, self.latent_exp
        mu_id, logvar_id, mu_exp, logvar_exp = torch.split(out, [li, li, le, le], dim=1)
        if self.prior is not None:  # the prior's codes of the faces in mm
            c_id, c_exp = self.prior.codes(self.denormalize(points))
            mu_id, mu_exp = mu_id + c_id, mu_exp + c_exp
        return Posterior(mu_id, logvar_id, mu_exp, logvar_exp)

    def decode_identity_normalized(self, z_id: Tensor) -> Tensor:
        """X_hat_id (B, V, 3), normalised, of z_id (B, L_id)."""
        out = self.id_decoder(z_id)
        if self.prior is not None:  # the linear identity mesh (mm), normalised
            out = self.normalize(self.prior.identity(z_id).view(out.shape)) + self.residual_scale * out
        return out

    def decode_deformation_normalized(self, z_exp: Tensor) -> Tensor:
        """dX_hat (B, V, 3), in normalised units, of z_exp (B, L_exp)."""
        out = self.exp_decoder(z_exp)
        if self.prior is not None:  # an offset: scaled only
            out = self.prior.expression(z_exp).view(out.shape) / self.scale.to(z_exp.dtype) + self.residual_scale * out
        return out

    def generate(self, x: Tensor, sample: bool | None = None) -> GeneratorOutput:
        """Encode normalised faces x (B, V, 3) and decode both branches.

        Args:
            x: (B, V, 3) normalised.
            sample: draw z by the reparameterisation ``mu + eps exp(logvar / 2)`` (default: in
                training mode) instead of taking the means.
        """
        post = self.encode_normalized(x)
        sample = self.training if sample is None else sample
        if sample:
            z_id = post.mu_id + torch.randn_like(post.mu_id) * (0.5 * post.logvar_id.clamp(*LOGVAR_RANGE)).exp()
            z_exp = post.mu_exp + torch.randn_like(post.mu_exp) * (0.5 * post.logvar_exp.clamp(*LOGVAR_RANGE)).exp()
        else:
            z_id, z_exp = post.mu_id, post.mu_exp
        identity = self.decode_identity_normalized(z_id)
        deformation = self.decode_deformation_normalized(z_exp)
        return GeneratorOutput(post, z_id, z_exp, identity, deformation, identity + deformation)

    def discriminate_normalized(self, candidate: Tensor, face: Tensor) -> Tensor:
        """D_ID logits (B,) of pairs of normalised faces (B, V, 3): > 0 means "same identity"."""
        if self.discriminator is None:
            raise ValueError("vae-gan: this model was built without the identity discriminator (id_dis=false)")
        return self.discriminator(torch.cat([candidate, face], dim=-1)).squeeze(-1)

    # -- the interface (millimetres) -------------------------------------------------------------
    def _check_faces(self, verts: Any, who: str) -> Tensor:
        from facefactor.models._checks import check_vertex_batch

        return check_vertex_batch(verts, self.num_vertices, who)

    def encode(self, verts: Tensor) -> Codes:
        """Posterior means as Codes.identity (B, L_id) and Codes.expression (B, L_exp).

        Args:
            verts: (B, V, 3) float registered faces, mm.
        """
        post = self.encode_normalized(self.normalize(self._check_faces(verts, "vae-gan.encode")))
        return Codes(identity=post.mu_id, expression=post.mu_exp)

    def encode_points(self, points: Tensor) -> Codes:
        """Codes of raw point clouds without correspondence, any number of points in any order.

        Args:
            points: (B, P, 3) or (P, 3) float, mm, in the frame of the training faces (aligned).

        Returns:
            Codes as :meth:`encode` (batch 1 for a (P, 3) input).
        """
        if not isinstance(points, Tensor):
            raise TypeError(f"vae-gan.encode_points: expected a torch.Tensor, got {type(points).__name__}")
        if points.ndim == 2:
            points = points.unsqueeze(0)
        if points.ndim != 3 or points.shape[-1] != 3 or points.shape[1] < 1:
            raise ValueError(f"vae-gan.encode_points: expected points of shape (B, P, 3) with P >= 1, "
                             f"got {tuple(points.shape)}")
        if not points.is_floating_point():
            raise TypeError(f"vae-gan.encode_points: expected floating-point points, got {points.dtype}")
        if self.prior is not None:
            raise ValueError("vae-gan.encode_points: a residual='linear' model adds the linear model's codes, "
                             "which need registered vertices in the template's order: use encode")
        post = self.encode_normalized(self.normalize(points))
        return Codes(identity=post.mu_id, expression=post.mu_exp)

    def _codes(self, codes: Codes, who: str, identity: bool = True, expression: bool = True
               ) -> tuple[Tensor | None, Tensor | None]:
        out = []
        for want, name, size in ((identity, "identity", self.latent_id), (expression, "expression", self.latent_exp)):
            value = getattr(codes, name)
            if not want:
                out.append(None)
                continue
            if value is None:
                raise ValueError(f"{who}: codes have no {name} (expected ({size},) per face)")
            if value.ndim != 2 or value.shape[1] != size:
                raise ValueError(f"{who}: expected {name} codes of shape (B, {size}), got {tuple(value.shape)}")
            out.append(value)
        if out[0] is not None and out[1] is not None and out[0].shape[0] != out[1].shape[0]:
            raise ValueError(f"{who}: {out[0].shape[0]} identity codes but {out[1].shape[0]} expression codes")
        return out[0], out[1]

    def decode(self, codes: Codes) -> Tensor:
        """Faces ``X_hat_id + dX_hat`` (B, V, 3) in mm (eq. 3.1)."""
        zi, ze = self._codes(codes, "vae-gan.decode")
        x = self.decode_identity_normalized(zi) + self.decode_deformation_normalized(ze)
        return self.denormalize(x)

    def identity_mesh(self, codes: Codes) -> Tensor:
        """The identity shape X_hat_id (B, V, 3), mm: the face with its expression removed."""
        zi, _ = self._codes(codes, "vae-gan.identity_mesh", expression=False)
        return self.denormalize(self.decode_identity_normalized(zi))

    def deformation(self, codes: Codes) -> Tensor:
        """The expression deformation dX_hat (B, V, 3), mm."""
        _, ze = self._codes(codes, "vae-gan.deformation", identity=False)
        return self.decode_deformation_normalized(ze) * self.scale.to(ze.dtype)

    def expression_mesh(self, codes: Codes) -> Tensor:
        """The expression on the training mean face, ``mean_face + dX_hat`` (B, V, 3), mm."""
        d = self.deformation(codes)
        return self.mean_face.to(d.dtype) + d

    def sample(self, n: int, generator: torch.Generator | None = None) -> Codes:
        """``n`` codes from the N(0, I) priors of z_id and z_exp (eq. 3.2-3.3)."""
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ValueError(f"vae-gan.sample: expected a count n >= 0, got {n!r}")
        like = self.mean_face
        device = generator.device if generator is not None else like.device
        zi = torch.randn(n, self.latent_id, generator=generator, device=device, dtype=like.dtype)
        ze = torch.randn(n, self.latent_exp, generator=generator, device=device, dtype=like.dtype)
        return Codes(identity=zi.to(like.device), expression=ze.to(like.device))

    def discriminate(self, candidate: Tensor, face: Tensor) -> Tensor:
        """Probability (B,) that ``candidate`` has the identity of ``face``, both (B, V, 3) mm."""
        a = self._check_faces(candidate, "vae-gan.discriminate")
        b = self._check_faces(face, "vae-gan.discriminate")
        return torch.sigmoid(self.discriminate_normalized(self.normalize(a), self.normalize(b)))

    def forward(self, verts: Tensor) -> Tensor:
        """Reconstruction (B, V, 3) of ``verts`` (B, V, 3), mm."""
        return self.reconstruct(verts)

    def generator_parameters(self) -> list[nn.Parameter]:
        """Parameters of the encoder and the two decoders (what the generator's optimizer steps)."""
        return [*self.encoder.parameters(), *self.id_decoder.parameters(), *self.exp_decoder.parameters()]

    # -- training -------------------------------------------------------------------------------
    @classmethod
    def train_model(cls, store: Any, train_indices: Any, config: VaeGanConfig, run_dir: Path) -> "VaeGan":
        """Pretrain D_ID (if ``id_dis``), then train the VAE-GAN jointly, with the shared Trainer.

        ``run_dir/pretrain_dis`` receives the pretraining's ``log.csv`` and checkpoints,
        ``run_dir`` the joint training's; ``train.resume=true`` continues a killed run at either
        stage. The discriminator accuracy is logged as ``train/dis/acc`` (and ``acc_real``,
        ``acc_fake``) in both ``log.csv`` files.

        Raises:
            ValueError: no training samples; ``neutral_gt`` with an identity that has no neutral
                scan in the store; ``id_dis`` with fewer than two training identities.
        """
        from facefactor.models.vae_gan_train import train_vae_gan

        return train_vae_gan(cls, store, train_indices, config, run_dir)


# -- expression targets and the pair dataset ------------------------------------------------------
# -- training steps --------------------------------------------------------------------------------
# -- raw point clouds -------------------------------------------------------------------------------
@torch.no_grad()
def point_cloud_errors(model: VaeGan, verts: Any, num_points: int, seed: Any = 0, batch_size: int = 32
                       ) -> dict[str, np.ndarray]:
    """Encode point clouds sampled from registered faces and compare the decoded meshes to them.

    For each face, ``num_points`` area-uniform points are drawn on its surface
    (:func:`facefactor.geometry.sampling.sample_points`; no correspondence to the vertices, a
    different count), encoded with :meth:`VaeGan.encode_points` and decoded; the result is
    compared with the registered face by the average vertex distance, beside the error of
    encoding the registered vertices themselves.

    Args:
        model: a trained model.
        verts: (N, V, 3) float registered faces, mm.
        num_points: points per cloud.
        seed: seeds the surface sampling (int, None or a numpy Generator).
        batch_size: faces per forward pass.

    Returns:
        ``{"points": (N,) AVD mm from point clouds, "vertices": (N,) AVD mm from the registered
        vertices, "identity_gap": (N,) AVD mm between the identity shapes extracted both ways}``.
    """
    from facefactor.geometry.sampling import sample_points

    v = np.asarray(verts, dtype=np.float64)
    if v.ndim != 3 or v.shape[1:] != (model.num_vertices, 3):
        raise ValueError(f"point_cloud_errors: expected faces of shape (N, {model.num_vertices}, 3), got {v.shape}")
    if num_points < 1:
        raise ValueError(f"point_cloud_errors: expected num_points >= 1, got {num_points}")
    rng = np.random.default_rng(seed) if not isinstance(seed, np.random.Generator) else seed
    faces = model.faces.cpu().numpy()
    model.eval()
    dtype, device = model.mean_face.dtype, model.mean_face.device
    out = {"points": [], "vertices": [], "identity_gap": []}
    for block in batches(v, batch_size):
        pts = np.stack([sample_points(f, faces, num_points, seed=rng) for f in block])
        gt = torch.as_tensor(block, dtype=dtype, device=device)
        c_pts = model.encode_points(torch.as_tensor(pts, dtype=dtype, device=device))
        c_ver = model.encode(gt)
        out["points"].append((model.decode(c_pts) - gt).norm(dim=-1).mean(-1))
        out["vertices"].append((model.decode(c_ver) - gt).norm(dim=-1).mean(-1))
        out["identity_gap"].append((model.identity_mesh(c_pts) - model.identity_mesh(c_ver)).norm(dim=-1).mean(-1))
    return {k: torch.cat(val).double().cpu().numpy() for k, val in out.items()}
