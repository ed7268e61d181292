"""CoMA, the convolutional mesh autoencoder (Ranjan, Bolkart, Sanyal and Black, ECCV 2018).

The non-disentangled nonlinear baseline of the seed papers (Jiang et al. 2019 call it MeshAE and
give it a latent of 75, the size of their 50 + 25 identity and expression codes). One latent
code for the whole face: it reconstructs, it does not disentangle (``capabilities`` says so).

Architecture (for the default ``channels = [16, 16, 16, 32]``, ``K = 6``, ``factors = [4]*4``):

- a mesh hierarchy of the training mean face: level 0 the input mesh, each next level a quadric
  decimation by a factor 4 with sparse down-sampling ``D_k`` (keeps a vertex subset) and
  up-sampling ``U_k`` (barycentric) matrices (:func:`facefactor.geometry.decimation.mesh_hierarchy`);
- encoder: for k = 0..3, ``ChebConv_K(L~_k)`` (3 -> 16 -> 16 -> 16 -> 32 channels), activation,
  down-sampling by ``D_{k+1}``; then a linear layer (V_4 * 32 -> latent);
- decoder, the mirror: a linear layer (latent -> V_4 * 32); for k = 3..0 up-sampling by
  ``U_{k+1}``, ``ChebConv_K(L~_k)`` (32 -> 32 -> 16 -> 16 -> 16), activation; a last
  ``ChebConv_K(L~_0)`` to 3 channels;

with ``L~_k`` the scaled normalised Laplacian of level k (:class:`facefactor.nn.ChebConv`).
``backbone="spiral"`` replaces every ChebConv by a :class:`facefactor.nn.SpiralConv` over the
spirals of that level's mesh (SpiralNet++, Gong et al. 2019: ``spiral_length`` entries, 9 in
their CoMA experiments), with the same hierarchy, widths and recipe; ``K`` is then unused.

``residual="linear"`` (not in the paper; ``"none"``, the default, is the published model) builds
the autoencoder on top of PCA with the same latent size, fitted on the same training meshes:
with ``B`` (3V, L) the principal directions and ``sd`` (L,) their standard deviations, the code
is ``z = B^T (x - mean) / sd + enc(x)`` and the face ``x = mean + B (sd z) + std * dec(z)``, where
the networks' last layers start at zero. The untrained model is then exactly PCA-L, and training
(with early stopping on held-out identities, ``val_by="identity"``) learns only what PCA misses.
``residual_head="mlp"`` (not in the paper either; ``"conv"``, the default, leaves the decoder
alone) adds a head beside the decoder: an MLP from the code to per-vertex offsets (normalised
coordinates; latent -> ``head_hidden`` -> ``head_hidden`` -> 3V, SiLU), its last layer zero, so
the untrained model is still PCA-L. The decoder starts from a fully connected layer at the
coarsest level (a few vertices) and reaches the full mesh through four up-samplings: on
``corrective`` expressions it learnt the residual slowly (held-out 0.170 -> 0.155 mm in 24 epochs);
the head maps the code to every vertex directly, as the decoder-only bound of
``bench/bench_residual.py`` does.
Inputs are normalised per vertex coordinate by the training mean and standard deviation
(buffers ``mean``, ``std``; ``std`` floored at 1% of its average so a vertex that never moves
in training does not blow up), and the loss is, as in the paper, the L1 error of the normalised
coordinates::

    loss = mean_{n, v, c} | dec(enc(x_n))_vc - (x_n - mean)_vc / std_vc |.

Optimisation (paper defaults): SGD with momentum 0.9, learning rate 8e-3 decayed by 0.99 every
epoch, weight decay 5e-4, batch 16, 300 epochs.

Checkpoint: the hierarchy's matrices are buffers (index/value pairs, see
:class:`facefactor.nn.FixedSparseMatrix`), and the config holds every level's vertex count and
each matrix's number of entries, so ``load_model`` rebuilds the module from ``model.json`` and
fills it from ``model.safetensors`` without decimating again.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from facefactor.models.base import Codes, FaceModel, register_model
from facefactor.models._checks import check_vertex_batch
from facefactor.models.residual import RESIDUALS, RecipeConfig, zero_last_layer
from facefactor.nn import BACKBONES, FixedSparseMatrix, MeshConvFactory
from facefactor.train.trainer import OptimizerConfig

__all__ = ["ComaConfig", "Coma"]

_ACTIVATIONS = {"elu": nn.ELU, "relu": nn.ReLU}
_LOSSES = ("l1", "l2", "v2v")
#: The values of ``residual_head``: the paper's decoder alone, or it plus an MLP head.
RESIDUAL_HEADS = ("conv", "mlp")


def _coma_optimizer() -> OptimizerConfig:
    return OptimizerConfig(name="sgd", lr=8e-3, momentum=0.9, weight_decay=5e-4, schedule="exponential",
                           gamma=0.99)


@dataclass
class ComaConfig(RecipeConfig):
    """Training config of CoMA: the shared loop's settings and the recipe switches
    (:class:`facefactor.models.residual.RecipeConfig`: residual, val_fraction, val_by, part_swap, new_ids)
    plus these.

    Attributes:
        latent: size of the code (8 in the CoMA paper; 75 as Jiang et al.'s MeshAE row).
        channels: encoder channels per level (the decoder mirrors them).
        K: Chebyshev terms per convolution.
        factors: decimation factor per level (one per entry of ``channels``).
        activation: ``"elu"`` or ``"relu"``.
        backbone: ``"cheb"`` (CoMA's ChebConv, the paper) or ``"spiral"`` (SpiralNet++'s
            SpiralConv).
        spiral_length: entries per spiral, the centre included (``backbone="spiral"``).
        spiral_dilation: dilation of the spirals (1 = none; SpiralNet++ uses 1 on CoMA data).
        residual: ``"none"`` (the paper's autoencoder) or ``"linear"`` (PCA-L plus the networks'
            residual; see the module docstring).
        residual_head: ``"conv"`` (the paper's decoder is the whole residual) or ``"mlp"`` (not
            in the paper: plus an MLP from the latent to per-vertex offsets, its last layer zero;
            needs ``residual="linear"``; see the module docstring).
        head_hidden: width of the two hidden layers of the MLP head (``residual_head="mlp"``).
        loss: ``"l1"`` (paper) or ``"l2"`` (mean squared error), on normalised coordinates, or
            ``"v2v"`` (not in the paper: the mean vertex distance in mm).
        optimizer: optimizer and learning-rate schedule.
    """

    new_ids_wired = True  # the training wires RecipeConfig.new_ids (facefactor.data.augment)

    epochs: int = 300
    batch_size: int = 16
    latent: int = 75
    channels: list[int] = field(default_factory=lambda: [16, 16, 16, 32])
    K: int = 6
    factors: list[int] = field(default_factory=lambda: [4, 4, 4, 4])
    activation: str = "elu"
    backbone: str = "cheb"
    spiral_length: int = 9
    spiral_dilation: int = 1
    residual_head: str = "conv"
    head_hidden: int = 512
    loss: str = "l1"
    optimizer: OptimizerConfig = field(default_factory=_coma_optimizer)

    def validate(self) -> None:
        super().validate()
        if self.latent < 1:
            raise ValueError(f"config latent: expected >= 1, got {self.latent}")
        if not self.channels or any(c < 1 for c in self.channels):
            raise ValueError(f"config channels: expected positive channel counts, got {self.channels}")
        if len(self.factors) != len(self.channels):
            raise ValueError(f"config factors: expected one factor per level ({len(self.channels)} levels "
                             f"from channels), got {self.factors}")
        if self.K < 1:
            raise ValueError(f"config K: expected >= 1, got {self.K}")
        if self.activation not in _ACTIVATIONS:
            raise ValueError(f"config activation: expected one of {sorted(_ACTIVATIONS)}, got {self.activation!r}")
        if self.backbone not in BACKBONES:
            raise ValueError(f"config backbone: expected one of {list(BACKBONES)}, got {self.backbone!r}")
        if self.spiral_length < 1 or self.spiral_dilation < 1:
            raise ValueError(f"config spiral_length / spiral_dilation: expected >= 1, got "
                             f"{self.spiral_length} / {self.spiral_dilation}")
        if self.residual_head not in RESIDUAL_HEADS:
            raise ValueError(f"config residual_head: expected one of {list(RESIDUAL_HEADS)}, got "
                             f"{self.residual_head!r}")
        if self.residual_head == "mlp" and self.residual != "linear":
            raise ValueError(f"config residual_head: 'mlp' is a head of residual=linear, got residual="
                             f"{self.residual!r}")
        if self.head_hidden < 1:
            raise ValueError(f"config head_hidden: expected >= 1, got {self.head_hidden}")
        if self.loss not in _LOSSES:
            raise ValueError(f"config loss: expected one of {list(_LOSSES)}, got {self.loss!r}")
        self.optimizer.validate()


@register_model("coma")
class Coma(FaceModel):
    """The CoMA mesh autoencoder; see the module docstring.

    Buffers: ``faces_buf`` (F, 3) int64, ``mean`` and ``std`` (V, 3) float32 (input
    normalisation), and in every ``ChebConv`` / ``FixedSparseMatrix`` the matrix as ``indices``
    (2, nnz) int64 and ``values`` (nnz,) float64.

    Config keys (``model.json``): num_vertices, num_faces, latent, channels, K, activation,
    level_vertices (V_0..V_n), laplacian_nnz (levels 0..n-1), down_nnz, up_nnz (levels 1..n),
    backbone ("cheb" when absent: checkpoints from before the switch), spiral_length, residual
    ("none" when absent), residual_head and head_hidden ("conv" when absent). With
    ``residual="linear"`` also the buffers ``lin_basis`` (3V, L) and ``lin_sd`` (L,) float32, the
    PCA the networks correct; with ``residual_head="mlp"`` the parameters ``head.*``.
    """

    capabilities = frozenset({"reconstruct"})
    Config = ComaConfig
    normalization = ("mean", "std")  # per vertex coordinate: (B, V, 3) -> (B, V, 3)

    def __init__(self, config: dict[str, Any], matrices: dict[str, list[Any]] | None = None):
        super().__init__(config)
        cfg = self.config
        channels = [int(c) for c in cfg["channels"]]
        sizes = [int(v) for v in cfg["level_vertices"]]
        n, K, latent = len(channels), int(cfg["K"]), int(cfg["latent"])
        if len(sizes) != n + 1:
            raise ValueError(f"coma config: expected {n + 1} level_vertices for {n} levels, got {sizes}")
        if sizes[0] != int(cfg["num_vertices"]):
            raise ValueError(f"coma config: level_vertices[0]={sizes[0]} != num_vertices={cfg['num_vertices']}")
        m = matrices or {}
        laps, downs, ups = m.get("laplacians", [None] * n), m.get("down", [None] * n), m.get("up", [None] * n)
        spirals = m.get("spirals", [None] * n)
        backbone = cfg.get("backbone", "cheb")
        spiral_length = int(cfg.get("spiral_length", 9))
        lap_nnz, down_nnz, up_nnz = cfg["laplacian_nnz"], cfg["down_nnz"], cfg["up_nnz"]
        self.latent_size = latent
        self.register_buffer("faces_buf", torch.zeros(int(cfg["num_faces"]), 3, dtype=torch.int64))
        self.register_buffer("mean", torch.zeros(sizes[0], 3))
        self.register_buffer("std", torch.ones(sizes[0], 3))
        self.act = _ACTIVATIONS[cfg["activation"]]()

        def conv(c_in: int, c_out: int, level: int) -> nn.Module:
            cheb = backbone == "cheb"
            return MeshConvFactory(backbone, sizes[level], K=K, laplacian=laps[level] if cheb else None,
                                   nnz=lap_nnz[level] if cheb else None, spirals=spirals[level],
                                   length=spiral_length)(c_in, c_out)

        ins = [3] + channels[:-1]
        self.enc_convs = nn.ModuleList([conv(ins[k], channels[k], k) for k in range(n)])
        self.downs = nn.ModuleList([
            FixedSparseMatrix(downs[k], shape=(sizes[k + 1], sizes[k]), nnz=down_nnz[k]) for k in range(n)])
        self.enc_fc = nn.Linear(sizes[n] * channels[-1], latent)
        self.dec_fc = nn.Linear(latent, sizes[n] * channels[-1])
        self.ups = nn.ModuleList([
            FixedSparseMatrix(ups[k], shape=(sizes[k], sizes[k + 1]), nnz=up_nnz[k]) for k in range(n)])
        # decoder level k (from n-1 down to 0): channels[k+1] (channels[-1] at the top) -> channels[k]
        self.dec_convs = nn.ModuleList([
            conv(channels[min(k + 1, n - 1)], channels[k], k) for k in reversed(range(n))])
        self.out_conv = conv(channels[0], 3, 0)
        self.residual = cfg.get("residual", "none")
        if self.residual not in RESIDUALS:
            raise ValueError(f"coma config: residual expected one of {list(RESIDUALS)}, got {self.residual!r}")
        if self.residual == "linear":
            self.register_buffer("lin_basis", torch.zeros(3 * sizes[0], latent))
            self.register_buffer("lin_sd", torch.ones(latent))
            for layer in (self.enc_fc, self.out_conv):  # the untrained model is the linear one
                for p in layer.parameters():
                    nn.init.zeros_(p)
        self.residual_head = cfg.get("residual_head", "conv")
        if self.residual_head not in RESIDUAL_HEADS:
            raise ValueError(f"coma config: residual_head expected one of {list(RESIDUAL_HEADS)}, got "
                             f"{self.residual_head!r}")
        if self.residual_head == "mlp":
            if self.residual != "linear":
                raise ValueError("coma config: residual_head='mlp' needs residual='linear'")
            hidden = int(cfg["head_hidden"])
            self.head = nn.Sequential(nn.Linear(latent, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(),
                                      nn.Linear(hidden, 3 * sizes[0]))
            zero_last_layer(self.head)  # still exactly PCA-L untrained

    # -- construction from data ---------------------------------------------------------------
    @classmethod
    def build(cls, template: Any, faces: Any, config: ComaConfig | None = None,
              mean: Any = None, std: Any = None) -> "Coma":
        """A fresh (untrained) model on the topology of ``template``.

        Args:
            template: (V, 3) float vertices the hierarchy is decimated from (the training mean).
            faces: (F, 3) int triangles.
            config: architecture (defaults if None).
            mean: (V, 3) normalisation mean (default ``template``).
            std: (V, 3) normalisation standard deviation (default ones); floored at 1% of its
                average (and at 1e-8).

        Returns:
            The model, with its hierarchy computed (deterministic for a given template).
        """
        from facefactor.geometry.decimation import mesh_hierarchy
        from facefactor.geometry.laplacian import chebyshev_laplacian
        from facefactor.geometry.spirals import spiral_sequences

        config = config or ComaConfig()
        config.validate()
        # writable copies: fast-simplification refuses read-only arrays (a store's memmaps)
        template = np.array(template, dtype=np.float64)
        faces = np.array(faces, dtype=np.int64)
        if template.ndim != 2 or template.shape[1] != 3:
            raise ValueError(f"coma: expected a template of shape (V, 3), got {template.shape}")
        hier = mesh_hierarchy(template, faces, [int(f) for f in config.factors])
        sizes = hier.num_vertices
        levels = range(len(config.channels))
        if config.backbone == "spiral":
            # decimation leaves a few non-manifold vertices at the coarse levels: fan by fan there
            spirals = [spiral_sequences(hier[k].faces, config.spiral_length, sizes[k],
                                        dilation=config.spiral_dilation, strict=False) for k in levels]
            laps = []
        else:
            spirals = [None] * len(levels)
            laps = [chebyshev_laplacian(hier[k].faces, sizes[k])[0] for k in levels]
        downs, ups = hier.down_matrices, hier.up_matrices
        nnz = lambda mats: [int(m.nnz) for m in mats]  # noqa: E731
        model_config = {
            "num_vertices": int(template.shape[0]), "num_faces": int(faces.shape[0]),
            "latent": int(config.latent), "channels": [int(c) for c in config.channels], "K": int(config.K),
            "activation": config.activation, "factors": [int(f) for f in config.factors],
            "level_vertices": [int(s) for s in sizes], "laplacian_nnz": nnz(laps),
            "down_nnz": nnz(downs), "up_nnz": nnz(ups),
            "backbone": config.backbone, "spiral_length": int(config.spiral_length),
            "residual": config.residual,
        }
        if config.residual_head != "conv":  # absent: the paper's decoder alone (older checkpoints)
            model_config.update(residual_head=config.residual_head, head_hidden=int(config.head_hidden))
        matrices = {"down": downs, "up": ups, "spirals": spirals}
        if laps:
            matrices["laplacians"] = laps
        model = cls(model_config, matrices=matrices)
        model.faces_buf.copy_(torch.from_numpy(faces))
        mean = template if mean is None else np.asarray(mean, dtype=np.float64)
        std = np.ones_like(template) if std is None else np.asarray(std, dtype=np.float64)
        floor = max(1e-8, 0.01 * float(std.mean()))
        model.mean.copy_(torch.from_numpy(mean))
        model.std.copy_(torch.from_numpy(np.maximum(std, floor)))
        return model

    # -- the autoencoder ------------------------------------------------------------------------
    def set_linear_basis(self, basis: Any, sd: Any) -> None:
        """The PCA of ``residual="linear"``: ``basis`` (3V, L) orthonormal, ``sd`` (L,) > 0, mm."""
        if self.residual != "linear":
            raise ValueError("coma: set_linear_basis needs residual='linear'")
        basis, sd = torch.as_tensor(np.asarray(basis)), torch.as_tensor(np.asarray(sd))
        if tuple(basis.shape) != tuple(self.lin_basis.shape) or tuple(sd.shape) != tuple(self.lin_sd.shape):
            raise ValueError(f"coma: expected a basis {tuple(self.lin_basis.shape)} and sd {tuple(self.lin_sd.shape)},"
                             f" got {tuple(basis.shape)} and {tuple(sd.shape)}")
        self.lin_basis.copy_(basis)
        self.lin_sd.copy_(torch.clamp(sd, min=1e-8))

    def encode_normalized(self, x: Tensor) -> Tensor:
        """Latent (B, L) of normalised vertices x (B, V, 3)."""
        h = x
        for conv, down in zip(self.enc_convs, self.downs):
            h = down(self.act(conv(h)))
        z = self.enc_fc(h.reshape(h.shape[0], -1))
        if self.residual == "linear":  # PCA code of x - mean = std * x, in units of sd
            z = z + ((x * self.std).reshape(x.shape[0], -1) @ self.lin_basis) / self.lin_sd
        return z

    def decode_normalized(self, z: Tensor) -> Tensor:
        """Normalised vertices (B, V, 3) of latents z (B, L)."""
        sizes, channels = self.config["level_vertices"], self.config["channels"]
        h = self.dec_fc(z).view(z.shape[0], sizes[-1], channels[-1])  # (B, V_n, C_n)
        for up, conv in zip(reversed(self.ups), self.dec_convs):
            h = self.act(conv(up(h)))
        out = self.out_conv(h)
        if self.residual_head == "mlp":
            out = out + self.head(z).view(z.shape[0], -1, 3)
        if self.residual == "linear":
            lin = ((z * self.lin_sd) @ self.lin_basis.T).view(z.shape[0], -1, 3)  # (B, V, 3) mm from mean
            out = out + lin / self.std
        return out.contiguous()

    def encode(self, verts: Tensor) -> Codes:
        """Codes.latent (B, L) of faces ``verts`` (B, V, 3) float, mm."""
        verts = check_vertex_batch(verts, self.num_vertices, "coma.encode")
        return Codes(latent=self.encode_normalized(self.normalize(verts)))

    def decode(self, codes: Codes) -> Tensor:
        """Faces (B, V, 3) in mm from Codes.latent (B, L)."""
        z = codes.latent
        if z is None:
            raise ValueError(f"coma.decode: codes have no latent (expected ({self.latent_size},) per face)")
        if z.ndim != 2 or z.shape[1] != self.latent_size:
            raise ValueError(f"coma.decode: expected latent codes of shape (B, {self.latent_size}), "
                             f"got {tuple(z.shape)}")
        return self.denormalize(self.decode_normalized(z))

    def forward(self, verts: Tensor) -> Tensor:
        """Reconstruction (B, V, 3) of ``verts`` (B, V, 3), mm."""
        return self.reconstruct(verts)

    # -- training -------------------------------------------------------------------------------
    @classmethod
    def train_model(cls, store: Any, train_indices: Any, config: ComaConfig, run_dir: Path) -> "Coma":
        """Train on the store's samples ``train_indices`` with the shared :class:`Trainer`.

        ``run_dir`` receives ``log.csv``, ``steps.csv`` and ``checkpoints/``; ``resume=true``
        continues a killed run. With ``val_fraction > 0`` the best model on the held-out samples
        is returned, else the last one.
        """
        from facefactor.models.coma_train import train_coma

        return train_coma(cls, store, train_indices, config, run_dir)
