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
  codes alone; ``"reference"`` keeps the reference's centroid (``residual="linear"``: neither, the
  linear face's centroid).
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

Not in the paper, switches of the training recipe (``"none"`` / 0 keep the published model):

- ``residual="linear"`` builds the model on facefactor's Euclidean linear identity + expression
  model (:class:`facefactor.models.residual.LinearPrior` of the vertices, mm: identity PCA of the
  neutrals, expression PCA of each sample's offset from its own neutral, the model's code sizes),
  so the untrained model *is* that linear model in vertex space, the baseline a user would
  otherwise fit, and the networks add only what it misses:

  - codes: ``mu_id = c_id(M) + fc_mu(h)``, ``mu_exp = c_exp(M) + fc_mu(h)``, with ``c`` the
    linear model's standardised least-squares codes of the face's vertices (the encoders'
    ChebConv stacks still read the DR features; ``fc_mu`` starts at zero);
  - branches: ``D_id(z) = N(DR(L_id(z))) + net(z)``, ``D_exp(z) = N(DR(L_exp(z))) + net(z)``, the DR
    features of the linear identity mesh ``L_id = mean + B_id (sd_id z)`` and of the linear
    expression on the mean face ``L_exp = mean + B_exp (sd_exp z)``, plus a zero-started residual
    in DR feature space (``N`` the feature normalisation);
  - fusion: ``G = N(DR(L(z_id, z_exp))) + (g_id - N(DR(L_id))) + (g_exp - N(DR(L_exp))) + F_net``:
    the DR features of the linear *face* plus both branches' residuals and the fusion network's
    zero-started correction. (The additive composition ``g_id + g_exp - G_bar`` of the paper is
    not the linear face in DR space: DR is not linear in the vertices.)
  - mesh: ``M = L(z_id, z_exp) + DR^-1(G) - DR^-1(N(DR(L)))``, both inverses with the same
    centroid: the linear face plus the change the feature residual makes in the DR inverse. The
    inverse does not round-trip the linear face exactly: with the Gao regulariser that predicted
    features need (``dr_gao_weight``), measured on the cpu leaderboard's 600-vertex ``fw`` stores
    ~0.07 mm mean (5.5 mm worst vertex) at 0.1 and ~0.26 mm (17 mm) at 1.0, 0 at 0. Decoding
    through the inverse alone would put that error (and the inverse's rigid freedom) on top of the
    linear model; the difference of two inverses makes zero residual give the linear face exactly
    (measured: untrained model vs the linear model, 3e-5 mm worst vertex, float32 rounding), at the
    cost of a second inverse per decode. The face's centroid is the linear face's (the
    difference has zero mean), so the centroid maps are not fitted; ``identity_mesh`` and
    ``expression_mesh`` are ``L_id`` and ``L_exp`` plus their branches' changes the same way.
  - the DR of the linear meshes is computed by the compiled kernel (exact values), and the
    gradient of those features with respect to the codes (what the encoders' offsets learn from)
    is their Jacobian at the linear model's mean face, by central differences
    (``linear_jac_id`` / ``linear_jac_exp``): a straight-through first-order estimate, since
    differentiating the polar decompositions of every mesh in torch made each step 2-3x slower.
  - ``mean_feature`` (eq. 5's target) is the linear model's mean face's features, which each branch
    returns for the other's output when the residuals are zero.

  The linear model is fitted on *every* training sample (``train_indices``), the identities that
  ``val_fraction`` / ``val_by="identity"`` hold out for early stopping included; every phase
  validates its starting model too (``val_start``) and keeps its best by the held-out faces'
  E_avd in mm (per-phase early stopping). The held-out identities are then in-sample for the
  linear model, so early stopping keeps a trained epoch only where it beats the linear model on
  faces that model has seen: a conservative choice, which makes the returned model no worse than
  the linear one on them. (The DR reference, the normalisation and the branch targets stay those
  of the fitting identities.) Every network's last layer starts at zero and the log-variance heads
  at log 1e-4.
- ``part_swap``: part-swapped composites as new identities (Gu 2024 §4.1.4), drawn batch by batch
  on vertices before the DR features are computed (:mod:`facefactor.models.dr_vae_train`).

Checkpoint: weights and buffers (the DR reference ``ref_verts``, faces, normalisation, the
centroid maps, every ChebConv's Laplacian) in safetensors, the architecture in ``model.json``; the
:class:`~facefactor.geometry.dr.DRSolver` (its sparse factorisation) is rebuilt from ``ref_verts``
and ``faces_buf`` on first use after loading, never pickled.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, NamedTuple, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from facefactor._batching import batches
from facefactor.models.base import Codes, FaceModel, register_model
from facefactor.models.dr_vae_losses import PHASES, LossWeights
from facefactor.models._checks import check_code, check_vertex_batch, standard_normal
from facefactor.models.residual import RESIDUALS, LinearPrior, RecipeConfig, zero_last_layer
from facefactor.nn import BACKBONES, MeshConvFactory
from facefactor.train.trainer import OptimizerConfig

if TYPE_CHECKING:
    from facefactor.models.dr_vae_train import TrainingData

__all__ = [
    "DRVAEConfig",
    "DRVAE",
    "BranchOutput",
    "BranchVAE",
    "FusionNet",
]

_REPRESENTATIONS = ("dr", "euclidean")
_FUSIONS = ("network", "additive")
_NORMALIZATIONS = ("minmax", "standard")
_EXP_TARGETS = ("auto", "mean", "residual")
_CENTROIDS = ("regress", "reference")
_PRIORS = ("standard", "fitted")
#: ``residual="linear"``: the variational heads' starting log-variance, a posterior spread of 0.01
#: prior standard deviations (N(0, I)'s spread would add a whole random identity to every
#: training face of the untrained model)
_RESIDUAL_LOGVAR = -9.21


def _paper_optimizer() -> OptimizerConfig:
    # §4.1: learning rate 1e-4, decayed by 0.6 every 10 epochs (Adam, as the authors' release)
    return OptimizerConfig(name="adam", lr=1e-4, schedule="step", gamma=0.6, step_size=10)


@dataclass
class DRVAEConfig(RecipeConfig):
    """Training config of DR-VAE: the shared loop's settings and the recipe switches
    (:class:`facefactor.models.residual.RecipeConfig`) plus these.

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
        backbone: ``"cheb"`` (the paper's ChebConv) or ``"spiral"`` (SpiralNet++'s SpiralConv,
            Gong et al. 2019, in every convolution of the branches and the fusion network).
        spiral_length: entries per spiral, the centre included (``backbone="spiral"``).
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
        residual: ``"none"`` (the paper's model) or ``"linear"``: the branches and the fusion
            network built on the Euclidean linear identity + expression model of every training
            sample's vertices, each network a zero-initialised residual in feature space and the
            DR inverse bypassed at zero residual, so the untrained model is that linear model;
            every phase then validates its starting model too (``val_start``). See the module
            docstring.
        val_fraction: share of the training samples held out for validation (chosen by
            ``seed``); with validation every phase returns its best model on it (``keep_best``).
        val_by: what ``val_fraction`` holds out: ``"sample"`` (random faces) or ``"identity"``
            (whole identities, so that early stopping measures generalisation to new faces).
        part_swap: probability that a real training face is replaced, batch by batch, by a
            composite with the nose, eyes and mouth of another training identity's face of the
            same expression (:class:`facefactor.data.PartSwapAugment`, Gu 2024 §4.1.4); its
            identity target is the same composite of the two identities' neutrals. 0 (default):
            none; needs part labels.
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
    backbone: str = "cheb"
    spiral_length: int = 9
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
        if self.backbone not in BACKBONES:
            raise ValueError(f"config backbone: expected one of {', '.join(BACKBONES)}, got {self.backbone!r}")
        if self.spiral_length < 1:
            raise ValueError(f"config spiral_length: expected >= 1, got {self.spiral_length}")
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
        conv: a factory ``conv(c_in, c_out)`` of the mesh convolutions (e.g. a
            :class:`facefactor.nn.MeshConvFactory` for SpiralConv); None for ChebConv with
            ``laplacian``, ``nnz`` and ``K``.

    ``residual="linear"`` (:meth:`set_linear`): the branch adds its networks to a linear code and
    decoder, ``mu = base + fc_mu(h)`` with ``base`` the linear model's code of the input face
    (given by the owner, who has the face's vertices) and ``decode(z) = linear(z) + net(z)`` (tanh
    on the network's part only); :meth:`set_linear` zeroes ``fc_mu`` and the decoder's last layer
    and starts the log-variance head at a small constant, so the untrained branch is the linear one.
    """

    def __init__(self, num_vertices: int, in_channels: int, latent: int, laplacian: Any = None, *,
                 nnz: int | None = None, K: int = 3, channels: Sequence[int] = (128, 64, 64, 64),
                 conv_out: int = 3, hidden: int = 300, negative_slope: float = 0.1, tanh_output: bool = True,
                 conv: Callable[[int, int], nn.Module] | None = None):
        super().__init__()
        self.num_vertices, self.in_channels, self.latent = num_vertices, in_channels, latent
        conv = conv or MeshConvFactory("cheb", num_vertices, K=K, laplacian=laplacian, nnz=nnz)
        widths = [in_channels, *channels, conv_out]
        self.convs = nn.ModuleList([conv(a, b) for a, b in zip(widths[:-1], widths[1:])])
        self.act = nn.LeakyReLU(negative_slope)
        self.enc_fc = nn.Linear(num_vertices * conv_out, hidden)
        self.fc_mu = nn.Linear(hidden, latent)
        self.fc_logvar = nn.Linear(hidden, latent)
        self.dec_fc1 = nn.Linear(latent, hidden)
        self.dec_fc2 = nn.Linear(hidden, num_vertices * in_channels)
        self.tanh_output = tanh_output
        self.linear: Callable[[Tensor], Tensor] | None = None

    def set_linear(self, features: Callable[[Tensor], Tensor], logvar: float = _RESIDUAL_LOGVAR) -> None:
        """Make the networks residuals of a linear branch: ``features(z (B, L)) -> (B, V, C)``, the
        linear model's mesh of the codes as normalised features (a function of the owner's
        buffers; not part of the state dict); :meth:`encode` then needs the linear codes ``base``."""
        self.linear = features
        for layer in (self.fc_mu, self.dec_fc2):
            zero_last_layer(layer)
        nn.init.zeros_(self.fc_logvar.weight)
        nn.init.constant_(self.fc_logvar.bias, logvar)

    def encode(self, x: Tensor, base: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``(mu, logvar)``, each (B, L), of features x (B, V, C); ``base`` (B, L): the linear
        model's codes of the same faces (required with :meth:`set_linear`, else unused)."""
        if self.linear is not None and base is None:
            raise ValueError("dr-vae: a residual=linear branch encodes from the linear model's codes of the faces "
                             "(base); none were given")
        h = x
        for conv in self.convs:
            h = self.act(conv(h))
        h = self.act(self.enc_fc(h.reshape(h.shape[0], -1)))
        mu = self.fc_mu(h)
        if self.linear is not None:
            mu = mu + base.to(mu.dtype)
        return mu, self.fc_logvar(h)

    def decode(self, z: Tensor, linear: Tensor | None = None) -> Tensor:
        """Features (B, V, C) of codes z (B, L); ``linear``: the linear part ``features(z)`` when
        the caller has it already (residual branches only)."""
        out = self.dec_fc2(self.act(self.dec_fc1(z))).view(z.shape[0], self.num_vertices, self.in_channels)
        out = torch.tanh(out) if self.tanh_output else out
        if self.linear is None:
            return out
        return out + (self.linear(z) if linear is None else linear)

    def forward(self, x: Tensor, base: Tensor | None = None) -> "BranchOutput":
        mu, logvar = self.encode(x, base)
        z = mu + torch.randn_like(mu) * (0.5 * logvar).exp() if self.training else mu
        lin = None if self.linear is None else self.linear(z)
        return BranchOutput(self.decode(z, lin), mu, logvar, z, lin)


class BranchOutput(NamedTuple):
    """A branch's pass over a batch: ``g`` (B, V, C) the decoded features, ``mu`` and ``logvar``
    (B, L) the posterior, ``z`` (B, L) the decoded code (a sample in training mode, ``mu`` in eval
    mode) and ``lin`` (B, V, C) the linear part of ``g`` (``residual="linear"``; else None)."""

    g: Tensor
    mu: Tensor
    logvar: Tensor
    z: Tensor
    lin: Tensor | None = None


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
        conv: a factory ``conv(c_in, c_out)`` of the mesh convolutions; None for ChebConv.

    Its output is already a residual on the additive composition; with ``out`` zeroed
    (``residual="linear"``) the untrained network is that composition exactly.
    """

    def __init__(self, num_vertices: int, channels_per_vertex: int, laplacian: Any = None, *,
                 nnz: int | None = None, K: int = 3, channels: Sequence[int] = (256, 128), blocks: int = 3,
                 tail: Sequence[int] = (64,), negative_slope: float = 0.1,
                 conv: Callable[[int, int], nn.Module] | None = None):
        super().__init__()
        conv = conv or MeshConvFactory("cheb", num_vertices, K=K, laplacian=laplacian, nnz=nnz)

        c = channels_per_vertex
        head = [2 * c, *channels]
        self.head = nn.ModuleList([conv(a, b) for a, b in zip(head[:-1], head[1:])])
        self.blocks = nn.ModuleList([conv(channels[-1], channels[-1]) for _ in range(blocks)])
        widths = [channels[-1], *tail]
        self.tail = nn.ModuleList([conv(a, b) for a, b in zip(widths[:-1], widths[1:])])
        self.out = conv(widths[-1], c)
        self.act = nn.LeakyReLU(negative_slope)

    def forward(self, g_id: Tensor, g_exp: Tensor, mean_feature: Tensor) -> Tensor:
        return g_id + g_exp - mean_feature + self.correction(g_id, g_exp)

    def correction(self, g_id: Tensor, g_exp: Tensor) -> Tensor:
        """The network's part (B, V, C) of the fused features (what it adds to a composition)."""
        h = torch.cat([g_id, g_exp], dim=-1)
        for layer in self.head:
            h = self.act(layer(h))
        for layer in self.blocks:
            h = h + self.act(layer(h))
        for layer in self.tail:
            h = self.act(layer(h))
        return self.out(h)


def _prior_supported_affine_fit(z: Tensor, target: Tensor, prior_mean: Tensor, prior_factor: Tensor,
                                ridge: float = 1e-6, min_spread: float = 0.1) -> Tensor:
    """Affine least squares ``target ~ z @ W + b`` restricted to well-sampled code directions.

    Args:
        z: (n, L) float64 training codes; target: (n, K) float64.
        prior_mean: (L,), prior_factor: (L, L): the prior ``sample`` draws from
            (``mean + e @ factor.T``, e ~ N(0, I)).
        ridge: Tikhonov weight relative to the mean diagonal of the normal matrix.
        min_spread: directions whose training variance is below ``min_spread`` times the prior's
            (in the prior's whitened frame) get no weight.

    Returns:
        (L + 1, K) float64: ``W`` then the constant row ``b``.
    """
    n, lat = z.shape
    p_val, p_vec = torch.linalg.eigh(prior_factor @ prior_factor.T)
    p_val = p_val.clamp_min(max(float(p_val.max()), 1.0) * 1e-12)
    whiten = p_vec / p_val.sqrt()  # (L, L): u = (z - mean) @ whiten is N(0, I) under the prior
    u = (z - prior_mean) @ whiten
    spread = torch.cov(u.T).reshape(lat, lat) if n > 1 else torch.zeros(lat, lat, dtype=z.dtype)
    s_val, s_vec = torch.linalg.eigh(spread)
    proj = whiten @ s_vec[:, s_val >= min_spread]  # (L, k): t = (z - mean) @ proj, the data's directions
    a = torch.cat([(z - prior_mean) @ proj, torch.ones(n, 1, dtype=z.dtype)], 1)
    gram = a.T @ a
    reg = ridge * float(gram.diagonal().mean()) * torch.eye(a.shape[1], dtype=a.dtype)
    reg[-1, -1] = 0.0  # the constant is not shrunk
    beta = torch.linalg.solve(gram + reg, a.T @ target)  # (k + 1, K)
    w = proj @ beta[:-1]  # (L, K)
    return torch.cat([w, (beta[-1] - prior_mean @ w)[None]], 0)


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
    centroid, prior, dr_weights, dr_inverse, dr_gao_weight, laplacian_nnz, backbone, spiral_length,
    residual ("none" when absent), residual_space ("vertices" with ``residual="linear"``; a
    checkpoint of the former DR-space linear model is refused). With ``residual="linear"`` also the
    buffers of ``linear_prior`` (:class:`facefactor.models.residual.LinearPrior` of the 3V vertex
    coordinates: ``mean``, ``basis_id``, ``basis_exp``, ``pinv``, ``sd_id``, ``sd_exp``) and
    ``linear_jac_id`` (L_id, V, C), ``linear_jac_exp`` (L_exp, V, C), the normalised features'
    Jacobian at the linear mean face.
    """

    capabilities = frozenset({"reconstruct", "disentangle", "sample"})
    Config = DRVAEConfig
    normalization = ("feat_center", "feat_scale")  # features (B, V, C) -> (B, V, C)

    def __init__(self, config: dict[str, Any], laplacian: Any = None, spirals: Any = None):
        super().__init__(config)
        cfg = self.config
        v, f = int(cfg["num_vertices"]), int(cfg["num_faces"])
        if cfg["representation"] not in _REPRESENTATIONS or cfg["fusion"] not in _FUSIONS:
            raise ValueError(f"dr-vae config: unknown representation {cfg['representation']!r} or fusion "
                             f"{cfg['fusion']!r}")
        c = 9 if cfg["representation"] == "dr" else 3
        li, le = int(cfg["latent_id"]), int(cfg["latent_exp"])
        self.latent_id, self.latent_exp, self.channels_per_vertex = li, le, c
        backbone = cfg.get("backbone", "cheb")  # absent in checkpoints from before the switch
        cheb = backbone == "cheb"
        nnz = None if laplacian is not None or not cheb else int(cfg["laplacian_nnz"])
        conv = MeshConvFactory(backbone, v, K=int(cfg["K"]), laplacian=laplacian, nnz=nnz, spirals=spirals,
                               length=int(cfg.get("spiral_length", 9)))
        common = dict(channels=[int(x) for x in cfg["channels"]], conv=conv,
                      hidden=int(cfg["hidden"]), negative_slope=float(cfg["negative_slope"]),
                      tanh_output=cfg["normalize"] == "minmax")
        self.id_branch = BranchVAE(v, c, li, conv_out=int(cfg["id_conv_out"]), **common)
        self.exp_branch = BranchVAE(v, c, le, conv_out=int(cfg["exp_conv_out"]), **common)
        self.fusion_net = None
        if cfg["fusion"] == "network":
            self.fusion_net = FusionNet(v, c, channels=[int(x) for x in cfg["fusion_channels"]], conv=conv,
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
        self.residual = cfg.get("residual", "none")  # absent in checkpoints from before the switch
        if self.residual not in RESIDUALS:
            raise ValueError(f"dr-vae config: residual expected one of {list(RESIDUALS)}, got {self.residual!r}")
        self.linear_prior: LinearPrior | None = None
        if self.residual == "linear":
            if cfg.get("residual_space") != "vertices":
                raise ValueError("dr-vae checkpoint: residual=linear with a linear model of DR features (from before "
                                 "the linear model moved to vertex space) is no longer supported; retrain it")
            self.linear_prior = LinearPrior(v * 3, li, le)
            self.register_buffer("linear_jac_id", torch.zeros(li, v, c))
            self.register_buffer("linear_jac_exp", torch.zeros(le, v, c))
            # bound methods, not closures: a deep copy of the model rebinds them to the copy
            self.id_branch.set_linear(self._linear_id_features)
            self.exp_branch.set_linear(self._linear_exp_features)
            if self.fusion_net is not None:
                zero_last_layer(self.fusion_net.out)

    # -- residual="linear": the Euclidean linear model under the networks ----------------------
    def set_linear_prior(self, prior: LinearPrior) -> None:
        """The linear model of ``residual="linear"``: a :class:`LinearPrior` of vertices (3V, mm).

        Also sets ``mean_feature`` to the linear model's mean neutral face's features (the
        target of eq. 5 for this model: what each branch returns for the other branch's output
        when the residuals are zero).
        """
        if self.linear_prior is None:
            raise ValueError("dr-vae: set_linear_prior needs residual='linear'")
        want = (self.linear_prior.dim, self.latent_id, self.latent_exp)
        if (prior.dim, prior.latent_id, prior.latent_exp) != want:
            raise ValueError(f"dr-vae: expected a prior of (dim, latent_id, latent_exp) = {want}, got "
                             f"({prior.dim}, {prior.latent_id}, {prior.latent_exp})")
        self.linear_prior.load_state_dict(prior.state_dict())
        mean = self.linear_prior.mean.double().view(1, self.num_vertices, 3)
        self.mean_feature.copy_(self._mesh_features(mean)[0])
        if self.is_dr:
            self._fit_linear_jacobians()

    def linear_codes(self, verts: Tensor) -> tuple[Tensor, Tensor] | None:
        """The linear model's standardised least-squares codes ``(z_id (B, L_id), z_exp (B, L_exp))``
        of faces (B, V, 3) in the parameters' dtype (the encoders' base); None for ``residual="none"``."""
        if self.linear_prior is None:
            return None
        zi, ze = self.linear_prior.codes(verts.to(self.feat_scale.dtype))
        return zi, ze

    def linear_mesh(self, kind: str, z_id: Tensor | None = None, z_exp: Tensor | None = None) -> Tensor:
        """The linear model's mesh (B, V, 3) float64 of codes: ``kind="face"``
        ``mean + B_id (sd_id z_id) + B_exp (sd_exp z_exp)``, ``"id"`` the neutral ``mean + B_id (sd_id
        z_id)``, ``"exp"`` the expression on the mean face ``mean + B_exp (sd_exp z_exp)``."""
        prior = self.linear_prior
        if kind == "id":
            flat = prior.identity(z_id.double())
        elif kind == "exp":
            flat = prior.mean.double() + prior.expression(z_exp.double())
        else:
            flat = prior(z_id.double(), z_exp.double())
        return flat.view(flat.shape[0], self.num_vertices, 3)

    def _mesh_features(self, mesh: Tensor) -> Tensor:
        """Normalised features (B, V, C) of meshes (B, V, 3) float64, in the parameters' dtype, with
        no gradient (DR: the compiled kernel of :meth:`~facefactor.geometry.dr.DRSolver.features`)."""
        with torch.no_grad():
            raw = mesh
            if self.is_dr:
                raw = torch.from_numpy(self.solver.features(mesh.detach().cpu().numpy())).to(mesh.device)
            return self.normalize(raw.to(torch.float64)).to(self.feat_scale.dtype)

    def _linear_features(self, kind: str, z_id: Tensor | None = None, z_exp: Tensor | None = None) -> Tensor:
        """Normalised features (B, V, C) of :meth:`linear_mesh` ``kind``, in the parameters' dtype.

        The value is exact; the gradient with respect to the codes (what the encoders' offsets
        learn from) is the features' Jacobian at the linear model's mean face
        (``linear_jac_id``, ``linear_jac_exp``): a straight-through first-order estimate, ~20x
        cheaper than differentiating the DR (polar decompositions) of every mesh. For
        ``representation="euclidean"`` the features are linear in the codes and the gradient exact.
        """
        mesh = self.linear_mesh(kind, z_id, z_exp)
        if not self.is_dr:
            return self.normalize(mesh).to(self.feat_scale.dtype)
        out = self._mesh_features(mesh)
        if torch.is_grad_enabled():
            for z, jac, used in ((z_id, self.linear_jac_id, kind != "exp"), (z_exp, self.linear_jac_exp, kind != "id")):
                if used and z.requires_grad:  # (z - z) is zero: the value stays exact
                    out = out + torch.einsum("bl,lvc->bvc", (z - z.detach()).to(out.dtype), jac.to(out.dtype))
        return out

    def _fit_linear_jacobians(self, step: float = 1e-2) -> None:
        """``linear_jac_id`` (L_id, V, C), ``linear_jac_exp`` (L_exp, V, C): central differences
        (``step`` code units) of the normalised features of the linear mesh at the mean face."""
        prior = self.linear_prior
        mean = prior.mean.double().view(self.num_vertices, 3)
        for basis, sd, buf in ((prior.basis_id, prior.sd_id, self.linear_jac_id),
                               (prior.basis_exp, prior.sd_exp, self.linear_jac_exp)):
            cols = (basis.double() * sd.double()).T.reshape(-1, self.num_vertices, 3)  # (L, V, 3)
            feats = self._mesh_features(torch.cat([mean + step * cols, mean - step * cols])).double()
            n = cols.shape[0]
            buf.copy_(((feats[:n] - feats[n:]) / (2.0 * step)).to(buf.dtype))

    def _linear_id_features(self, z: Tensor) -> Tensor:
        return self._linear_features("id", z_id=z)

    def _linear_exp_features(self, z: Tensor) -> Tensor:
        return self._linear_features("exp", z_exp=z)

    def _residual_vertices(self, lin_mesh: Tensor, x: Tensor, lin_x: Tensor) -> Tensor:
        """``lin_mesh + DR^-1(x) - DR^-1(lin_x)`` (B, V, 3) float64: the linear mesh plus what the
        features' residual ``x - lin_x`` changes in the DR inverse. Both inverses in one batch with
        the same centroid, so the change has zero vertex mean and zero residual gives ``lin_mesh``
        exactly, however far the inverse's round trip is from exact."""
        b = x.shape[0]
        both = self.vertices_from_features(torch.cat([x, lin_x]).to(torch.float64))
        return lin_mesh + (both[:b] - both[b:])

    # -- the model's parts as the losses use them -----------------------------------------------
    def branch(self, name: str, x: Tensor, verts: Tensor | None = None) -> BranchOutput:
        """One branch's pass (``"id"`` or ``"exp"``) over features x (B, V, C) of faces ``verts``
        (B, V, 3), which ``residual="linear"`` needs (the linear codes are the encoder's base)."""
        net = self.id_branch if name == "id" else self.exp_branch
        if self.linear_prior is None:
            return net(x)
        if verts is None:
            raise ValueError(f"dr-vae: the residual=linear {name} branch needs the faces' vertices")
        return net(x, self.linear_codes(verts)[0 if name == "id" else 1])

    def branch_vertices(self, name: str, out: BranchOutput) -> Tensor | None:
        """The mesh (B, V, 3) of a branch's output (its identity or expression mesh) for
        ``residual="linear"`` (float64; what the other branch encodes in eq. 5); None otherwise."""
        if self.linear_prior is None:
            return None
        z = out.z
        lin = self.linear_mesh(name, z_id=z if name == "id" else None, z_exp=None if name == "id" else z)
        return self._residual_vertices(lin, out.g, out.lin)

    def fuse_outputs(self, o_id: BranchOutput, o_exp: BranchOutput) -> Tensor:
        """The face's features (B, V, C) from the two branches' passes (see :meth:`fuse`)."""
        if self.linear_prior is None:
            return self.fuse(o_id.g, o_exp.g)
        face = self._linear_features("face", o_id.z, o_exp.z)
        return self.fuse(o_id.g, o_exp.g, (face, o_id.lin, o_exp.lin))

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
        lap, spirals = None, None
        if config.backbone == "spiral":
            from facefactor.geometry.spirals import spiral_sequences

            spirals = spiral_sequences(faces, config.spiral_length, ref.shape[0], strict=False)
        else:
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
            "dr_gao_weight": float(config.dr_gao_weight), "laplacian_nnz": int(lap.nnz) if lap is not None else 0,
            "backbone": config.backbone, "spiral_length": int(config.spiral_length),
            "residual": config.residual,
            **({"residual_space": "vertices"} if config.residual == "linear" else {}),
        }
        model = cls(model_config, laplacian=lap, spirals=spirals)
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

    def fuse(self, g_id: Tensor, g_exp: Tensor, linear: tuple[Tensor, Tensor, Tensor] | None = None) -> Tensor:
        """The face's features (B, V, C) from the branch outputs (fusion network or additive).

        ``residual="none"``: ``g_id + g_exp - G_bar`` (+ the fusion network's correction).
        ``residual="linear"``: ``linear = (G_lin, G_lin_id, G_lin_exp)``, the features of the
        linear model's face, identity mesh and expression mesh of the same codes; the result is
        ``G_lin + (g_id - G_lin_id) + (g_exp - G_lin_exp)`` (+ the correction): the linear face's
        features plus both branches' residuals.
        """
        if self.linear_prior is None:
            base = g_id + g_exp - self.mean_feature.to(g_id.dtype)
        else:
            if linear is None:
                raise ValueError("dr-vae: a residual=linear fusion needs the linear model's features (linear)")
            face, lin_id, lin_exp = linear
            base = face + (g_id - lin_id) + (g_exp - lin_exp)
        if self.fusion_net is None:
            return base
        return base + self.fusion_net.correction(g_id, g_exp)

    @staticmethod
    def _affine(weights: Tensor, z: Tensor) -> Tensor:
        return z.to(weights.dtype) @ weights[:-1] + weights[-1]

    # -- the interface -------------------------------------------------------------------------
    def encode(self, verts: Tensor) -> Codes:
        """Codes of faces: the posterior means. verts: (B, V, 3) float, mm ->
        Codes(identity (B, L_id), expression (B, L_exp))."""
        x = self.features(verts)
        base = self.linear_codes(verts) or (None, None)
        mu_id, _ = self.id_branch.encode(x, base[0])
        mu_exp, _ = self.exp_branch.encode(x, base[1])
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
        """Faces (B, V, 3) in mm: ``DR^-1(F(D_id(z_id), D_exp(z_exp)))``; ``residual="linear"``:
        the linear model's face plus the change the residual features make in the DR inverse."""
        c = self._codes(codes, "dr-vae.decode", ("identity", "expression"))
        zi, ze = c["identity"], c["expression"]
        dtype = self.feat_scale.dtype
        if self.linear_prior is not None:
            face, lin_id, lin_exp = (self._linear_features(k, zi, ze) for k in ("face", "id", "exp"))
            x = self.fuse(self.id_branch.decode(zi.to(dtype), lin_id), self.exp_branch.decode(ze.to(dtype), lin_exp),
                          (face, lin_id, lin_exp))
            return self._residual_vertices(self.linear_mesh("face", zi, ze), x, face).to(zi.dtype)
        x = self.fuse(self.id_branch.decode(zi.to(dtype)), self.exp_branch.decode(ze.to(dtype)))
        centroid = self._affine(self.centroid_full, torch.cat([zi, ze], dim=1))
        return self.vertices_from_features(x, centroid).to(zi.dtype)

    def _branch_mesh(self, name: str, z: Tensor) -> Tensor:
        net = self.id_branch if name == "id" else self.exp_branch
        dtype = self.feat_scale.dtype
        if self.linear_prior is not None:
            codes = {"z_id": z} if name == "id" else {"z_exp": z}
            lin, lin_x = self.linear_mesh(name, **codes), self._linear_features(name, **codes)
            return self._residual_vertices(lin, net.decode(z.to(dtype), lin_x), lin_x).to(z.dtype)
        x = net.decode(z.to(dtype))
        weights = self.centroid_id if name == "id" else self.centroid_exp
        return self.vertices_from_features(x, self._affine(weights, z)).to(z.dtype)

    def identity_mesh(self, codes: Codes) -> Tensor:
        """The subject's neutral face (B, V, 3): ``DR^-1(D_id(z_id))`` (``residual="linear"``: the
        linear neutral plus the residual's change)."""
        return self._branch_mesh("id", self._codes(codes, "dr-vae.identity_mesh", ("identity",))["identity"])

    def expression_mesh(self, codes: Codes) -> Tensor:
        """The expression on the mean face (B, V, 3): ``DR^-1(D_exp(z_exp))`` (``residual="linear"``:
        the linear expression on the mean face plus the residual's change)."""
        return self._branch_mesh("exp", self._codes(codes, "dr-vae.expression_mesh", ("expression",))["expression"])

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
            for block in batches(rows, 64):
                x = torch.from_numpy(data.features[block]).to(device)
                base = (None, None)
                if self.linear_prior is not None:
                    base = self.linear_codes(torch.from_numpy(data.verts[block]).to(device))
                mus_id.append(self.id_branch.encode(x, base[0])[0].double().cpu())
                mus_exp.append(self.exp_branch.encode(x, base[1])[0].double().cpu())
        self.train(was_training)
        return rows, torch.cat(mus_id), torch.cat(mus_exp)

    def fit_centroids(self, data: "TrainingData", rows: np.ndarray, zi: Tensor, ze: Tensor,
                      ridge: float = 1e-6, min_spread: float = 0.1) -> None:
        """Fit the affine centroid maps by least squares on training codes (``centroid="regress"``).

        The DR features fix a face up to a translation (§3.1), so the centroid comes from the codes.
        A plain least-squares fit puts weights of metres per unit on code directions in which the
        posterior means hardly move (dimensions the KL term has switched off): a prior sample,
        of unit spread there, then lands a metre away. The fit therefore uses only the directions
        in which the training codes spread at least ``min_spread`` (as a variance) of what the
        prior's samples do; the others get zero weight (:func:`_prior_supported_affine_fit`).

        Args:
            data: the prepared training data (its real samples' centroids).
            rows, zi, ze: as :meth:`training_codes` returns them.
            ridge: Tikhonov weight relative to the mean diagonal of the normal matrix.
            min_spread: the smallest ratio of training-code variance to prior variance, along a
                direction, that the fit may use.
        """
        targets = {k: torch.from_numpy(v[rows]) for k, v in data.centroids.items()}
        prior_id = (self.id_prior_mean.double().cpu(), self.id_prior_factor.double().cpu())
        prior_exp = (self.exp_prior_mean.double().cpu(), self.exp_prior_factor.double().cpu())
        prior_full = (torch.cat([prior_id[0], prior_exp[0]]), torch.block_diag(prior_id[1], prior_exp[1]))
        for buf, z, key, prior in ((self.centroid_full, torch.cat([zi, ze], 1), "full", prior_full),
                                   (self.centroid_id, zi, "id", prior_id),
                                   (self.centroid_exp, ze, "exp", prior_exp)):
            weights = _prior_supported_affine_fit(z.double(), targets[key].double(), *prior,
                                                  ridge=ridge, min_spread=min_spread)
            buf.copy_(weights.to(buf.device, buf.dtype))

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
        from facefactor.models.dr_vae_train import train_dr_vae

        return train_dr_vae(cls, store, train_indices, config, run_dir)


# -- training data -----------------------------------------------------------------------------