"""DR-VAE: the decomposition and fusion networks of Jiang, Wu, Chen and Zhang, CVPR 2019.

"Disentangled Representation Learning for 3D Face Shape". A face ``M`` is represented by its
per-vertex deformation representation ``G`` (DR, (V, 9): the axis-angle rotation and the
symmetric stretch of each vertex's deformation gradient from the reference, §3.1,
:mod:`facefactor.geometry.dr`), relative to the mean neutral face of the training subjects, and
decomposed by two variational branches of the same shape (§3.2, supplement Fig. 6):

- identity branch: ChebConv encoder ``E_id`` -> fully connected variational bottleneck ``z_id``
  (50) -> fully connected decoder ``D_id`` -> the *identity mesh*'s features (the subject's
  neutral face);
- expression branch: the same with ``z_exp`` (25) -> the *expression mesh*'s features (the same
  expression on the mean face: §4.1 the mean over the training subjects of that expression);
- fusion network ``F`` (§3.3): the two outputs concatenated per vertex (V, 18) -> ChebConv layers
  and residual blocks -> the input's features (V, 9); the mesh is the DR inverse of them.

Each branch, in detail (C = 9 DR channels, V vertices, ``K`` Chebyshev terms):
``ChebConv(C->128) -> ChebConv(128->64) -> ChebConv(64->64) -> ChebConv(64->64) -> ChebConv(64->c)``
(c = 3 for identity, 1 for expression, Fig. 6), flatten (V c), ``Linear(V c -> 300)``, then two
heads ``Linear(300 -> L)`` for ``mu`` and ``log sigma^2``; decoder ``Linear(L -> 300) ->
Linear(300 -> V C)`` (tanh when the features are scaled to [-0.95, 0.95]). Every hidden layer is
followed by LeakyReLU(0.1). The fusion network: ``ChebConv(2C->256) -> ChebConv(256->128) ->``
3 residual blocks ``h + act(ChebConv(128->128) h)`` ``-> ChebConv(128->64) -> ChebConv(64->C)``,
added to the additive composition ``G^_id + G^_exp - G_bar`` (so the network learns the
nonlinear correction; ``fusion="additive"`` is the network removed).

Reading of the paper where it is not explicit, with the reasons:

- "Chebyshev polynomials of order 2" (supplement A): polynomials up to degree 2, i.e. K = 3 terms
  T_0, T_1, T_2 of :class:`facefactor.nn.ChebConv` (the authors' release builds ``MAX_DEGREE + 1 = 3``
  supports for ``MAX_DEGREE = 2``).
- Activations (LeakyReLU 0.1, tanh outputs) and the fusion's residual composition follow the
  authors' release; the paper names only "activation layers".
- Normalisation (§4.1 gives none; the release): every feature (vertex, channel) is scaled to
  [-0.95, 0.95] with its training min and max (``normalize="minmax"``, default), the range
  floored at 1% of the channel's mean range so a feature that never moves does not blow up; or
  standardised by its training mean and standard deviation (``normalize="standard"``, linear
  decoder outputs). The losses are on normalised features.
- The DR reference is the mean neutral of the training subjects (the mean face of §3.1); its own
  feature ``G_bar`` (eq. 5) is the identity feature at every vertex.
- Translation: DR features do not encode it; the DR inverse returns a mesh with a chosen vertex
  centroid. With ``centroid="regress"`` (default) it is an affine function of the codes fitted by
  least squares on the training set after training (the whole face from ``(z_id, z_exp)``, the
  identity mesh from ``z_id``, the expression mesh from ``z_exp``), so a face is a function of its
  codes alone; ``"reference"`` keeps the reference's centroid.
- The DR inverse (supplement C: a least-squares solve) is :class:`~facefactor.geometry.dr.DRSolver`'s
  ``"consistent"`` solve with ``dr_gao_weight`` times Gao et al.'s edge energy as a regulariser
  for predicted features; its round trip costs ~0.007 mm on the full ICT face (the paper: 31 um on
  FaceWarehouse) but ~0.3 mm on a 400-vertex decimation (``dr_gao_weight=0``: exact round trip).
- Expression targets: ``exp_target="mean"`` is §4.1 (mean over the training subjects of each
  expression label; the neutral's is the reference itself); ``"residual"`` is §4.4's CoMA recipe
  (no shared expression labels): the DR of the sample relative to its own neutral, read as
  features relative to the mean face (in the Euclidean ablation: mean face + sample - own
  neutral). ``"auto"`` chooses ``mean`` unless an identity has several training samples of one
  expression label (sequences), then ``residual``.

Ablations are switches of this one model (Table 1, Table 3): ``representation="euclidean"``
(vertex coordinates, C = 3, instead of DR: "w/o DR"), ``fusion="additive"`` ("w/o fusion":
``G = G_bar + D_id(z_id) + D_exp(z_exp)`` read as offsets from the mean, i.e.
``G^_id + G^_exp - G_bar``), both, and ``augment=0`` (no DR augmentation).

Training (§3.4, §4.1), one shared :class:`facefactor.train.Trainer` run per phase, each with a
fresh Adam (lr 1e-4, times 0.6 every 10 epochs), 50 epochs each by default: (1) the identity
branch on the training samples and the DR-augmented neutrals (:mod:`facefactor.models.dr_augment`,
2,000 by default), (2) the expression branch, (3) the fusion network with both branches frozen,
(4) everything end to end with eq. 6 (:mod:`facefactor.models.dr_vae_losses`)::

    L_total = L_rec + L_dis + L_id + L_exp + 1e-5 KL_id + 1e-5 KL_exp.

Checkpoint: weights and buffers (the DR reference ``ref_verts``, faces, normalisation, the
centroid maps, every ChebConv's Laplacian) in safetensors, the architecture in ``model.json``; the
:class:`~facefactor.geometry.dr.DRSolver` (its sparse factorisation) is rebuilt from ``ref_verts``
and ``faces_buf`` on first use after loading, never pickled.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from facefactor._atomic import atomic_path
from facefactor.models.base import Codes, FaceModel, register_model
from facefactor.models.dr_vae_losses import PHASES, LossWeights, phase_loss
from facefactor.models._checks import as_index_array, check_code, check_vertex_batch, standard_normal
from facefactor.nn import ChebConv
from facefactor.train import Stage, run_stages
from facefactor.train.trainer import OptimizerConfig, TrainConfig

__all__ = [
    "DRVAEConfig",
    "DRVAE",
    "BranchVAE",
    "FusionNet",
    "TrainingData",
    "prepare_training_data",
    "feature_normalization",
]

_REPRESENTATIONS = ("dr", "euclidean")
_FUSIONS = ("network", "additive")
_NORMALIZATIONS = ("minmax", "standard")
_EXP_TARGETS = ("auto", "mean", "residual")
_CENTROIDS = ("regress", "reference")
_PRIORS = ("standard", "fitted")
_CHUNK = 256  # meshes per batched DR computation


def _paper_optimizer() -> OptimizerConfig:
    # §4.1: learning rate 1e-4, decayed by 0.6 every 10 epochs (Adam, as the authors' release)
    return OptimizerConfig(name="adam", lr=1e-4, schedule="step", gamma=0.6, step_size=10)


@dataclass
class DRVAEConfig(TrainConfig):
    """Training config of DR-VAE: the shared loop's settings (:class:`TrainConfig`) plus these.

    ``epochs`` is the length of every phase (§4.1: "50 epochs per step"); ``epochs_<phase>``
    overrides it for one phase (-1: ``epochs``; 0: skip the phase).

    Attributes:
        epochs_id, epochs_exp, epochs_fusion, epochs_joint: per-phase epochs (see above).
        representation: ``"dr"`` or ``"euclidean"`` (the "w/o DR" ablation).
        fusion: ``"network"`` or ``"additive"`` (the "w/o fusion" ablation).
        augment: DR-augmented neutral faces for the identity branch (§3.4; 0: none).
        augment_m: identities per augmented face.
        augment_r: range of the augmentation weights' norm.
        latent_id, latent_exp: code sizes (50 and 25, §4.3.1).
        K: Chebyshev terms per convolution (3: polynomials of degree 2, supplement A).
        channels: the encoders' hidden ChebConv widths (Fig. 6: 128, 64, 64, 64).
        id_conv_out, exp_conv_out: channels of each encoder's last ChebConv (Fig. 6: 3 and 1).
        hidden: width of the fully connected layers around the codes (300).
        fusion_channels: the fusion's ChebConv widths before the residual blocks (256, 128).
        fusion_blocks: residual blocks at ``fusion_channels[-1]`` width.
        fusion_tail: the fusion's ChebConv widths after the blocks (64), then one to C.
        negative_slope: LeakyReLU slope.
        normalize: ``"minmax"`` ([-bound, bound] per feature) or ``"standard"``.
        bound: the min-max scaling's bound (0.95).
        exp_target: ``"auto"``, ``"mean"`` (§4.1) or ``"residual"`` (§4.4); see the module docstring.
        centroid: ``"regress"`` or ``"reference"``; see the module docstring.
        prior: what ``sample`` draws from: ``"standard"``, the VAE prior N(0, I) (the paper), or
            ``"fitted"``, a full-covariance Gaussian fitted to the training codes after training
            (with KL weights of 1e-5 the posteriors stay far from N(0, I)).
        rec_weight, dis_weight, id_weight, exp_weight, kl_id, kl_exp: the weights of eq. 6.
        dr_weights: edge weights of the DR (see :class:`facefactor.geometry.dr.DRSolver`).
        dr_inverse: ``"consistent"`` or ``"gao"`` (see :class:`facefactor.geometry.dr.PoissonSolver`).
        dr_gao_weight: for ``"consistent"``, the weight of Gao's edge term that regularises the
            inverse of predicted (not mesh-derived) features; 0 makes the round trip exact, the
            geometry's default 1.0 costs ~0.007 mm on the full ICT face but ~0.3 mm at 400 vertices.
        optimizer: optimizer and schedule, fresh for every phase.
    """

    epochs: int = 50
    batch_size: int = 16
    epochs_id: int = -1
    epochs_exp: int = -1
    epochs_fusion: int = -1
    epochs_joint: int = -1
    representation: str = "dr"
    fusion: str = "network"
    augment: int = 2000
    augment_m: int = 5
    augment_r: list[float] = field(default_factory=lambda: [0.5, 1.2])
    latent_id: int = 50
    latent_exp: int = 25
    K: int = 3
    channels: list[int] = field(default_factory=lambda: [128, 64, 64, 64])
    id_conv_out: int = 3
    exp_conv_out: int = 1
    hidden: int = 300
    fusion_channels: list[int] = field(default_factory=lambda: [256, 128])
    fusion_blocks: int = 3
    fusion_tail: list[int] = field(default_factory=lambda: [64])
    negative_slope: float = 0.1
    normalize: str = "minmax"
    bound: float = 0.95
    exp_target: str = "auto"
    centroid: str = "regress"
    prior: str = "standard"
    rec_weight: float = 1.0
    dis_weight: float = 1.0
    id_weight: float = 1.0
    exp_weight: float = 1.0
    kl_id: float = 1e-5
    kl_exp: float = 1e-5
    dr_weights: str = "cotangent_clamped"
    dr_inverse: str = "consistent"
    dr_gao_weight: float = 1.0
    optimizer: OptimizerConfig = field(default_factory=_paper_optimizer)

    def validate(self) -> None:
        super().validate()
        choices = (("representation", _REPRESENTATIONS), ("fusion", _FUSIONS), ("normalize", _NORMALIZATIONS),
                   ("exp_target", _EXP_TARGETS), ("centroid", _CENTROIDS), ("prior", _PRIORS))
        for name, allowed in choices:
            if getattr(self, name) not in allowed:
                raise ValueError(f"config {name}: expected one of {', '.join(allowed)}, got {getattr(self, name)!r}")
        for name in ("epochs_id", "epochs_exp", "epochs_fusion", "epochs_joint"):
            if getattr(self, name) < -1:
                raise ValueError(f"config {name}: expected -1 (use epochs), 0 (skip) or more, "
                                 f"got {getattr(self, name)}")
        positive = ("latent_id", "latent_exp", "K", "id_conv_out", "exp_conv_out", "hidden", "augment_m")
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"config {name}: expected >= 1, got {getattr(self, name)}")
        if self.augment < 0:
            raise ValueError(f"config augment: expected >= 0 augmented faces, got {self.augment}")
        if len(self.augment_r) != 2 or not 0 <= self.augment_r[0] <= self.augment_r[1]:
            raise ValueError(f"config augment_r: expected [low, high] with 0 <= low <= high, got {self.augment_r}")
        for name in ("channels", "fusion_channels"):
            values = getattr(self, name)
            if not values or any(c < 1 for c in values):
                raise ValueError(f"config {name}: expected a non-empty list of positive widths, got {values}")
        if any(c < 1 for c in self.fusion_tail):
            raise ValueError(f"config fusion_tail: expected positive widths, got {self.fusion_tail}")
        if self.fusion_blocks < 0:
            raise ValueError(f"config fusion_blocks: expected >= 0, got {self.fusion_blocks}")
        if not 0 < self.bound <= 1:
            raise ValueError(f"config bound: expected a value in (0, 1], got {self.bound}")
        for name in ("rec_weight", "dis_weight", "id_weight", "exp_weight", "kl_id", "kl_exp", "negative_slope",
                     "dr_gao_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"config {name}: expected >= 0, got {getattr(self, name)}")
        if self.dr_inverse not in ("consistent", "gao"):
            raise ValueError(f"config dr_inverse: expected consistent or gao, got {self.dr_inverse!r}")
        self.optimizer.validate()

    def phase_epochs(self) -> dict[str, int]:
        """Epochs of each phase in order (0 for a skipped phase; the fusion phase is skipped
        without a fusion network)."""
        out = {}
        for phase in PHASES:
            value = getattr(self, f"epochs_{phase}")
            out[phase] = self.epochs if value < 0 else value
        if self.fusion != "network":
            out["fusion"] = 0
        return out

    def loss_weights(self) -> LossWeights:
        return LossWeights(rec=self.rec_weight, dis=self.dis_weight, id=self.id_weight, exp=self.exp_weight,
                           kl_id=self.kl_id, kl_exp=self.kl_exp)


# -- layers ------------------------------------------------------------------------------------
class BranchVAE(nn.Module):
    """One decomposition branch (§3.2): ChebConv encoder, variational bottleneck, FC decoder.

    Shapes:
        - input: (B, V, C) float normalised features
        - ``encode``: (B, L) ``mu`` and (B, L) ``logvar``
        - ``decode``: (B, L) codes -> (B, V, C)
        - ``forward``: ``(decode(z), mu, logvar)`` with ``z = mu + exp(logvar / 2) eps`` in training
          mode and ``z = mu`` in eval mode

    Args:
        num_vertices: V.
        in_channels: C (9 for DR, 3 for coordinates).
        latent: L.
        laplacian: the scaled Laplacian (scipy.sparse) or None for placeholders of ``nnz`` entries.
        nnz: entries of the Laplacian when ``laplacian`` is None.
        K: Chebyshev terms.
        channels: hidden ChebConv widths.
        conv_out: channels of the last ChebConv before flattening.
        hidden: width of the fully connected layers.
        negative_slope: LeakyReLU slope.
        tanh_output: squash the decoder output by tanh.
    """

    def __init__(self, num_vertices: int, in_channels: int, latent: int, laplacian: Any = None, *,
                 nnz: int | None = None, K: int = 3, channels: Sequence[int] = (128, 64, 64, 64),
                 conv_out: int = 3, hidden: int = 300, negative_slope: float = 0.1, tanh_output: bool = True):
        super().__init__()
        self.num_vertices, self.in_channels, self.latent = num_vertices, in_channels, latent
        widths = [in_channels, *channels, conv_out]
        self.convs = nn.ModuleList([
            ChebConv(a, b, K, laplacian, num_vertices=num_vertices, nnz=nnz) for a, b in zip(widths[:-1], widths[1:])])
        self.act = nn.LeakyReLU(negative_slope)
        self.enc_fc = nn.Linear(num_vertices * conv_out, hidden)
        self.fc_mu = nn.Linear(hidden, latent)
        self.fc_logvar = nn.Linear(hidden, latent)
        self.dec_fc1 = nn.Linear(latent, hidden)
        self.dec_fc2 = nn.Linear(hidden, num_vertices * in_channels)
        self.tanh_output = tanh_output

    def encode(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``(mu, logvar)``, each (B, L), of features x (B, V, C)."""
        h = x
        for conv in self.convs:
            h = self.act(conv(h))
        h = self.act(self.enc_fc(h.reshape(h.shape[0], -1)))
        return self.fc_mu(h), self.fc_logvar(h)

    def decode(self, z: Tensor) -> Tensor:
        """Features (B, V, C) of codes z (B, L)."""
        out = self.dec_fc2(self.act(self.dec_fc1(z))).view(z.shape[0], self.num_vertices, self.in_channels)
        return torch.tanh(out) if self.tanh_output else out

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        mu, logvar = self.encode(x)
        z = mu + torch.randn_like(mu) * (0.5 * logvar).exp() if self.training else mu
        return self.decode(z), mu, logvar


class FusionNet(nn.Module):
    """The fusion network F (§3.3): (B, V, 2C) concatenated branch outputs -> (B, V, C).

    Shapes:
        - input: ``g_id`` (B, V, C) and ``g_exp`` (B, V, C)
        - output: (B, V, C), ``g_id + g_exp - mean_feature + net([g_id, g_exp])``

    Args:
        num_vertices: V.
        channels_per_vertex: C.
        laplacian: scaled Laplacian or None (placeholders of ``nnz`` entries).
        nnz: entries of the Laplacian when ``laplacian`` is None.
        K: Chebyshev terms.
        channels: widths before the residual blocks.
        blocks: residual blocks ``h + act(conv(h))`` at ``channels[-1]``.
        tail: widths after the blocks (then one ChebConv to C, no activation).
        negative_slope: LeakyReLU slope.
    """

    def __init__(self, num_vertices: int, channels_per_vertex: int, laplacian: Any = None, *,
                 nnz: int | None = None, K: int = 3, channels: Sequence[int] = (256, 128), blocks: int = 3,
                 tail: Sequence[int] = (64,), negative_slope: float = 0.1):
        super().__init__()

        def conv(a: int, b: int) -> ChebConv:
            return ChebConv(a, b, K, laplacian, num_vertices=num_vertices, nnz=nnz)

        c = channels_per_vertex
        head = [2 * c, *channels]
        self.head = nn.ModuleList([conv(a, b) for a, b in zip(head[:-1], head[1:])])
        self.blocks = nn.ModuleList([conv(channels[-1], channels[-1]) for _ in range(blocks)])
        widths = [channels[-1], *tail]
        self.tail = nn.ModuleList([conv(a, b) for a, b in zip(widths[:-1], widths[1:])])
        self.out = conv(widths[-1], c)
        self.act = nn.LeakyReLU(negative_slope)

    def forward(self, g_id: Tensor, g_exp: Tensor, mean_feature: Tensor) -> Tensor:
        h = torch.cat([g_id, g_exp], dim=-1)
        for layer in self.head:
            h = self.act(layer(h))
        for layer in self.blocks:
            h = h + self.act(layer(h))
        for layer in self.tail:
            h = self.act(layer(h))
        return g_id + g_exp - mean_feature + self.out(h)


# -- normalisation -----------------------------------------------------------------------------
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


# -- the model ---------------------------------------------------------------------------------
@register_model("dr-vae")
class DRVAE(FaceModel):
    """The DR-VAE decomposition and fusion model; see the module docstring.

    Buffers: ``faces_buf`` (F, 3) int64; ``ref_verts`` (V, 3) float64 the DR reference (mean
    neutral of the training subjects); ``feat_center``, ``feat_scale`` (V, C) float32 the feature
    normalisation; ``mean_feature`` (V, C) float32 the reference's normalised feature ``G_bar``;
    ``centroid_full`` (L_id + L_exp + 1, 3), ``centroid_id`` (L_id + 1, 3), ``centroid_exp``
    (L_exp + 1, 3) float64, the affine maps from codes to the vertex centroid of the face, the
    identity mesh and the expression mesh (last row the constant); ``id_prior_mean`` (L_id,),
    ``id_prior_factor`` (L_id, L_id), ``exp_prior_mean``, ``exp_prior_factor`` the Gaussian
    ``sample`` draws from (``mean + z @ factor.T``; N(0, I) unless ``prior="fitted"``); every
    ChebConv's Laplacian.

    Config keys (``model.json``): num_vertices, num_faces, representation, fusion, latent_id,
    latent_exp, K, channels, id_conv_out, exp_conv_out, hidden, fusion_channels, fusion_blocks,
    fusion_tail, negative_slope, normalize, bound, exp_target (as resolved on the data),
    centroid, prior, dr_weights, dr_inverse, dr_gao_weight, laplacian_nnz.
    """

    capabilities = frozenset({"reconstruct", "disentangle", "sample"})
    Config = DRVAEConfig

    def __init__(self, config: dict[str, Any], laplacian: Any = None):
        super().__init__(config)
        cfg = self.config
        v, f = int(cfg["num_vertices"]), int(cfg["num_faces"])
        if cfg["representation"] not in _REPRESENTATIONS or cfg["fusion"] not in _FUSIONS:
            raise ValueError(f"dr-vae config: unknown representation {cfg['representation']!r} or fusion "
                             f"{cfg['fusion']!r}")
        c = 9 if cfg["representation"] == "dr" else 3
        li, le = int(cfg["latent_id"]), int(cfg["latent_exp"])
        self.latent_id, self.latent_exp, self.channels_per_vertex = li, le, c
        nnz = None if laplacian is not None else int(cfg["laplacian_nnz"])
        common = dict(nnz=nnz, K=int(cfg["K"]), channels=[int(x) for x in cfg["channels"]],
                      hidden=int(cfg["hidden"]), negative_slope=float(cfg["negative_slope"]),
                      tanh_output=cfg["normalize"] == "minmax")
        self.id_branch = BranchVAE(v, c, li, laplacian, conv_out=int(cfg["id_conv_out"]), **common)
        self.exp_branch = BranchVAE(v, c, le, laplacian, conv_out=int(cfg["exp_conv_out"]), **common)
        self.fusion_net = None
        if cfg["fusion"] == "network":
            self.fusion_net = FusionNet(v, c, laplacian, nnz=nnz, K=int(cfg["K"]),
                                        channels=[int(x) for x in cfg["fusion_channels"]],
                                        blocks=int(cfg["fusion_blocks"]), tail=[int(x) for x in cfg["fusion_tail"]],
                                        negative_slope=float(cfg["negative_slope"]))
        self.register_buffer("faces_buf", torch.zeros(f, 3, dtype=torch.int64))
        self.register_buffer("ref_verts", torch.zeros(v, 3, dtype=torch.float64))
        self.register_buffer("feat_center", torch.zeros(v, c))
        self.register_buffer("feat_scale", torch.ones(v, c))
        self.register_buffer("mean_feature", torch.zeros(v, c))
        self.register_buffer("centroid_full", torch.zeros(li + le + 1, 3, dtype=torch.float64))
        self.register_buffer("centroid_id", torch.zeros(li + 1, 3, dtype=torch.float64))
        self.register_buffer("centroid_exp", torch.zeros(le + 1, 3, dtype=torch.float64))
        self.register_buffer("id_prior_mean", torch.zeros(li))
        self.register_buffer("id_prior_factor", torch.eye(li))
        self.register_buffer("exp_prior_mean", torch.zeros(le))
        self.register_buffer("exp_prior_factor", torch.eye(le))
        self._solver_cache: tuple[tuple, Any] | None = None

    # -- construction --------------------------------------------------------------------------
    @classmethod
    def build(cls, ref_verts: Any, faces: Any, config: DRVAEConfig | None = None, *,
              center: Any = None, scale: Any = None, exp_target: str = "mean") -> "DRVAE":
        """A fresh (untrained) model on the topology of ``ref_verts``.

        Args:
            ref_verts: (V, 3) float the DR reference (the training subjects' mean neutral).
            faces: (F, 3) int triangles.
            config: architecture (defaults if None).
            center, scale: (V, C) feature normalisation (default 0 and 1).
            exp_target: the expression targets the model is trained on ("mean" or "residual"),
                recorded in its config.

        Returns:
            The model, with centroid maps that return the reference's centroid.
        """
        from facefactor.geometry.dr import IDENTITY_FEATURE
        from facefactor.geometry.laplacian import chebyshev_laplacian

        config = config or DRVAEConfig()
        config.validate()
        ref = np.asarray(ref_verts, dtype=np.float64)
        faces = np.asarray(faces, dtype=np.int64)
        if ref.ndim != 2 or ref.shape[1] != 3:
            raise ValueError(f"dr-vae: expected reference vertices of shape (V, 3), got {ref.shape}")
        lap, _ = chebyshev_laplacian(faces, ref.shape[0])
        model_config = {
            "num_vertices": int(ref.shape[0]), "num_faces": int(faces.shape[0]),
            "representation": config.representation, "fusion": config.fusion,
            "latent_id": int(config.latent_id), "latent_exp": int(config.latent_exp), "K": int(config.K),
            "channels": [int(c) for c in config.channels], "id_conv_out": int(config.id_conv_out),
            "exp_conv_out": int(config.exp_conv_out), "hidden": int(config.hidden),
            "fusion_channels": [int(c) for c in config.fusion_channels], "fusion_blocks": int(config.fusion_blocks),
            "fusion_tail": [int(c) for c in config.fusion_tail], "negative_slope": float(config.negative_slope),
            "normalize": config.normalize, "bound": float(config.bound), "exp_target": exp_target,
            "centroid": config.centroid, "prior": config.prior, "dr_weights": config.dr_weights,
            "dr_inverse": config.dr_inverse,
            "dr_gao_weight": float(config.dr_gao_weight), "laplacian_nnz": int(lap.nnz),
        }
        model = cls(model_config, laplacian=lap)
        c = model.channels_per_vertex
        center = np.zeros((ref.shape[0], c)) if center is None else np.asarray(center, dtype=np.float64)
        scale = np.ones((ref.shape[0], c)) if scale is None else np.asarray(scale, dtype=np.float64)
        if center.shape != (ref.shape[0], c) or scale.shape != (ref.shape[0], c):
            raise ValueError(f"dr-vae: expected center and scale of shape ({ref.shape[0]}, {c}), got "
                             f"{center.shape} and {scale.shape}")
        model.faces_buf.copy_(torch.from_numpy(np.array(faces)))
        model.ref_verts.copy_(torch.from_numpy(ref))
        model.feat_center.copy_(torch.from_numpy(center))
        model.feat_scale.copy_(torch.from_numpy(scale))
        raw_mean = np.broadcast_to(IDENTITY_FEATURE, (ref.shape[0], 9)) if c == 9 else ref
        model.mean_feature.copy_(torch.from_numpy((raw_mean - center) / scale))
        model.set_reference_centroids()
        return model

    def set_reference_centroids(self) -> None:
        """Make every centroid map return the reference's centroid (``centroid="reference"``)."""
        c = self.ref_verts.mean(dim=0)
        for buf in (self.centroid_full, self.centroid_id, self.centroid_exp):
            buf.zero_()
            buf[-1] = c

    # -- the DR solver (rebuilt from the buffers, never stored) -------------------------------
    @property
    def solver(self) -> Any:
        """The :class:`~facefactor.geometry.dr.DRSolver` of ``ref_verts`` and ``faces_buf`` (cached;
        rebuilt when either buffer changes, e.g. by ``load_state_dict``)."""
        from facefactor.geometry.dr import DRSolver

        key = (self.ref_verts.data_ptr(), self.ref_verts._version, self.faces_buf.data_ptr(),
               self.faces_buf._version, str(self.ref_verts.device))
        if self._solver_cache is None or self._solver_cache[0] != key:
            solver = DRSolver(self.ref_verts.detach().cpu().numpy(), self.faces_buf.detach().cpu().numpy(),
                              weights=self.config["dr_weights"], inverse=self.config["dr_inverse"],
                              gao_weight=float(self.config["dr_gao_weight"]))
            self._solver_cache = (key, solver)
        return self._solver_cache[1]

    # -- features ------------------------------------------------------------------------------
    @property
    def is_dr(self) -> bool:
        return self.config["representation"] == "dr"

    def normalize(self, raw: Tensor) -> Tensor:
        """``(raw - feat_center) / feat_scale``: (B, V, C) -> (B, V, C), dtype of ``raw``."""
        return (raw - self.feat_center.to(raw.dtype)) / self.feat_scale.to(raw.dtype)

    def denormalize(self, x: Tensor) -> Tensor:
        """Inverse of :meth:`normalize`."""
        return x * self.feat_scale.to(x.dtype) + self.feat_center.to(x.dtype)

    def features(self, verts: Tensor) -> Tensor:
        """Normalised network input (B, V, C) of faces (B, V, 3), in the parameters' dtype.

        DR features are computed in float64 (:func:`facefactor.geometry.dr.dr_features_torch`,
        differentiable) and then cast.
        """
        verts = check_vertex_batch(verts, self.num_vertices, "dr-vae")
        dtype = self.feat_scale.dtype
        if self.is_dr:
            from facefactor.geometry.dr import dr_features_torch

            raw = dr_features_torch(self.solver, verts.to(torch.float64))
            return self.normalize(raw).to(dtype)
        return self.normalize(verts.to(torch.float64)).to(dtype)

    def vertices_from_features(self, x: Tensor, centroid: Tensor | None = None) -> Tensor:
        """Faces (B, V, 3) from normalised features (B, V, C), in the dtype of ``x``.

        For DR, the least-squares DR inverse (differentiable) with vertex centroid ``centroid``
        (B, 3) (default the reference's); for coordinates, the denormalised features.
        """
        raw = self.denormalize(x.to(torch.float64))
        if not self.is_dr:
            return raw.to(x.dtype)
        from facefactor.geometry.dr import dr_to_vertices_torch

        c = None if centroid is None else centroid.to(torch.float64)
        return dr_to_vertices_torch(self.solver, raw, c).to(x.dtype)

    def fuse(self, g_id: Tensor, g_exp: Tensor) -> Tensor:
        """The face's features (B, V, C) from the branch outputs (fusion network or additive)."""
        mean = self.mean_feature.to(g_id.dtype)
        if self.fusion_net is None:
            return g_id + g_exp - mean
        return self.fusion_net(g_id, g_exp, mean)

    @staticmethod
    def _affine(weights: Tensor, z: Tensor) -> Tensor:
        return z.to(weights.dtype) @ weights[:-1] + weights[-1]

    # -- the interface -------------------------------------------------------------------------
    def encode(self, verts: Tensor) -> Codes:
        """Codes of faces: the posterior means. verts: (B, V, 3) float, mm ->
        Codes(identity (B, L_id), expression (B, L_exp))."""
        x = self.features(verts)
        mu_id, _ = self.id_branch.encode(x)
        mu_exp, _ = self.exp_branch.encode(x)
        return Codes(identity=mu_id.to(verts.dtype), expression=mu_exp.to(verts.dtype))

    def _codes(self, codes: Codes, who: str, need: Sequence[str]) -> dict[str, Tensor]:
        out = {}
        if "identity" in need:
            out["identity"] = check_code(codes.identity, "identity", self.latent_id, who)
        if "expression" in need:
            out["expression"] = check_code(codes.expression, "expression", self.latent_exp, who)
        if len(out) == 2 and out["identity"].shape[0] != out["expression"].shape[0]:
            raise ValueError(f"{who}: {out['identity'].shape[0]} identity codes but "
                             f"{out['expression'].shape[0]} expression codes")
        return out

    def decode(self, codes: Codes) -> Tensor:
        """Faces (B, V, 3) in mm: ``DR^-1(F(D_id(z_id), D_exp(z_exp)))``."""
        c = self._codes(codes, "dr-vae.decode", ("identity", "expression"))
        zi, ze = c["identity"], c["expression"]
        dtype = self.feat_scale.dtype
        x = self.fuse(self.id_branch.decode(zi.to(dtype)), self.exp_branch.decode(ze.to(dtype)))
        centroid = self._affine(self.centroid_full, torch.cat([zi, ze], dim=1))
        return self.vertices_from_features(x, centroid).to(zi.dtype)

    def identity_mesh(self, codes: Codes) -> Tensor:
        """The subject's neutral face (B, V, 3): ``DR^-1(D_id(z_id))``."""
        zi = self._codes(codes, "dr-vae.identity_mesh", ("identity",))["identity"]
        x = self.id_branch.decode(zi.to(self.feat_scale.dtype))
        return self.vertices_from_features(x, self._affine(self.centroid_id, zi)).to(zi.dtype)

    def expression_mesh(self, codes: Codes) -> Tensor:
        """The expression on the mean face (B, V, 3): ``DR^-1(D_exp(z_exp))``."""
        ze = self._codes(codes, "dr-vae.expression_mesh", ("expression",))["expression"]
        x = self.exp_branch.decode(ze.to(self.feat_scale.dtype))
        return self.vertices_from_features(x, self._affine(self.centroid_exp, ze)).to(ze.dtype)

    def sample(self, n: int, generator: torch.Generator | None = None) -> Codes:
        """``n`` codes from the prior (N(0, I), or the fitted Gaussians; identity and expression
        independent)."""
        zi = standard_normal(n, self.latent_id, generator, self.id_prior_mean)
        ze = standard_normal(n, self.latent_exp, generator, self.exp_prior_mean)
        return Codes(identity=self.id_prior_mean + zi @ self.id_prior_factor.T,
                     expression=self.exp_prior_mean + ze @ self.exp_prior_factor.T)

    def forward(self, verts: Tensor) -> Tensor:
        """Reconstruction (B, V, 3) of ``verts`` (B, V, 3), mm."""
        return self.reconstruct(verts)

    # -- training -------------------------------------------------------------------------------
    def training_codes(self, data: "TrainingData", max_samples: int = 4096, seed: int = 0
                       ) -> tuple[np.ndarray, Tensor, Tensor]:
        """Posterior means of (a seeded subset of at most ``max_samples``) real training samples.

        Returns:
            ``(rows (n,) int64 into data's real rows, z_id (n, L_id), z_exp (n, L_exp))``, float64.
        """
        n = data.num_real
        rows = np.arange(n)
        if n > max_samples:
            rows = np.sort(np.random.default_rng(seed).choice(n, max_samples, replace=False))
        device = self.feat_scale.device
        mus_id, mus_exp = [], []
        was_training = self.training
        self.eval()
        with torch.no_grad():
            for s in range(0, len(rows), 64):
                x = torch.from_numpy(data.features[rows[s:s + 64]]).to(device)
                mus_id.append(self.id_branch.encode(x)[0].double().cpu())
                mus_exp.append(self.exp_branch.encode(x)[0].double().cpu())
        self.train(was_training)
        return rows, torch.cat(mus_id), torch.cat(mus_exp)

    def fit_centroids(self, data: "TrainingData", rows: np.ndarray, zi: Tensor, ze: Tensor,
                      ridge: float = 1e-6) -> None:
        """Fit the affine centroid maps by least squares on training codes (``centroid="regress"``).

        Args:
            data: the prepared training data (its real samples' centroids).
            rows, zi, ze: as :meth:`training_codes` returns them.
            ridge: Tikhonov weight relative to the mean diagonal of the normal matrix.
        """
        targets = {k: torch.from_numpy(v[rows]) for k, v in data.centroids.items()}
        for buf, z, key in ((self.centroid_full, torch.cat([zi, ze], 1), "full"),
                            (self.centroid_id, zi, "id"), (self.centroid_exp, ze, "exp")):
            a = torch.cat([z, torch.ones(len(z), 1, dtype=z.dtype)], 1)
            gram = a.T @ a
            lam = ridge * float(gram.diagonal().mean())
            reg = lam * torch.eye(a.shape[1], dtype=a.dtype)
            reg[-1, -1] = 0.0  # the constant is not shrunk
            buf.copy_(torch.linalg.solve(gram + reg, a.T @ targets[key]).to(buf.device))

    def fit_prior(self, zi: Tensor, ze: Tensor) -> None:
        """Make ``sample`` draw from full-covariance Gaussians fitted to training codes (n, L)."""
        from facefactor.models._checks import gaussian_fit

        for z, mean, factor in ((zi, self.id_prior_mean, self.id_prior_factor),
                                (ze, self.exp_prior_mean, self.exp_prior_factor)):
            mu, f = gaussian_fit(z.numpy())
            mean.copy_(torch.from_numpy(mu))
            factor.copy_(torch.from_numpy(f))

    @classmethod
    def train_model(cls, store: Any, train_indices: Any, config: DRVAEConfig, run_dir: Path) -> "DRVAE":
        """Train on the store's samples ``train_indices``, phase by phase, with the shared Trainer.

        Phases (§3.4) run in order, each a :class:`Trainer` run in ``RUN/phases/<k>-<phase>/``
        (``log.csv``, ``steps.csv``, ``checkpoints/``) with a fresh optimizer over the phase's
        parameters; ``train.resume=true`` resumes a killed run (finished phases are restored from
        their last checkpoint and skipped). ``RUN/dr_vae_data.json`` records the data preparation.

        Raises:
            ValueError: for a training identity without a neutral sample, or no samples.
        """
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
            if regress:
                model.fit_centroids(data, rows, zi, ze)
            if config.prior == "fitted":
                model.fit_prior(zi, ze)
        doc = {"prepare_s": round(prep_s, 3), "phase_wall_s": {k: round(v, 3) for k, v in timings.items()},
               **data.summary()}
        with atomic_path(run_dir / "dr_vae_data.json") as tmp:
            tmp.write_text(json.dumps(doc, indent=2) + "\n")
        return model


# -- training data -----------------------------------------------------------------------------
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
    for s in range(0, idx.size, _CHUNK):
        verts[s:s + _CHUNK] = store.vertices[idx[s:s + _CHUNK]]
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
        for s in range(0, len(v), _CHUNK):
            out[s:s + _CHUNK] = solver.features(v[s:s + _CHUNK]) if dr else v[s:s + _CHUNK]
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
                for s in range(0, len(rows), _CHUNK):
                    exp_raw[rows[s:s + _CHUNK]] = own.features(verts[rows[s:s + _CHUNK]])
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
    for s in range(0, len(features), _CHUNK):
        features[s:s + _CHUNK] = (features[s:s + _CHUNK] - center) / scale
    exp_features = ((exp_raw - center) / scale).astype(np.float32)
    return TrainingData(
        ref_verts=ref, features=features, id_row=np.concatenate([id_row, n + np.arange(a)]).astype(np.int64),
        exp_features=exp_features, exp_row=np.concatenate([exp_row, np.full(a, mean_row)]).astype(np.int64),
        num_real=n, num_augmented=a, center=center, scale=scale,
        centroids={"full": centroid, "id": centroid[id_row], "exp": exp_centroid},
        exp_target=exp_target, sample_index=idx,
        info={"num_identities": int(len(neutral_pos)), "features_s": round(time.perf_counter() - t0, 3)})
