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
from facefactor.nn import ChebConv, FixedSparseMatrix
from facefactor.train.trainer import OptimizerConfig, TrainConfig

__all__ = ["ComaConfig", "Coma", "coma_loss", "normalization_stats"]

_ACTIVATIONS = {"elu": nn.ELU, "relu": nn.ReLU}
#: CoMA's random stream of the validation hold-out (facefactor.train.holdout).
_HOLDOUT_STREAM = 0xC0FA
_LOSSES = ("l1", "l2")


def _coma_optimizer() -> OptimizerConfig:
    return OptimizerConfig(name="sgd", lr=8e-3, momentum=0.9, weight_decay=5e-4, schedule="exponential",
                           gamma=0.99)


@dataclass
class ComaConfig(TrainConfig):
    """Training config of CoMA: the shared loop's settings (:class:`TrainConfig`) plus these.

    Attributes:
        latent: size of the code (8 in the CoMA paper; 75 as Jiang et al.'s MeshAE row).
        channels: encoder channels per level (the decoder mirrors them).
        K: Chebyshev terms per convolution.
        factors: decimation factor per level (one per entry of ``channels``).
        activation: ``"elu"`` or ``"relu"``.
        loss: ``"l1"`` (paper) or ``"l2"`` (mean squared error), on normalised coordinates.
        val_fraction: share of the training samples held out for validation (chosen by
            ``seed``); with validation the returned model is the best one on it.
        optimizer: optimizer and learning-rate schedule.
    """

    epochs: int = 300
    batch_size: int = 16
    latent: int = 75
    channels: list[int] = field(default_factory=lambda: [16, 16, 16, 32])
    K: int = 6
    factors: list[int] = field(default_factory=lambda: [4, 4, 4, 4])
    activation: str = "elu"
    loss: str = "l1"
    val_fraction: float = 0.0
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
        if self.loss not in _LOSSES:
            raise ValueError(f"config loss: expected one of {list(_LOSSES)}, got {self.loss!r}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"config val_fraction: expected a value in [0, 1), got {self.val_fraction}")
        self.optimizer.validate()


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
    for start in range(0, idx.size, chunk):
        total += np.asarray(vertices[np.sort(idx[start:start + chunk])], dtype=np.float64).sum(0)
    mean = total / idx.size
    sq = np.zeros_like(total)
    for start in range(0, idx.size, chunk):
        block = np.asarray(vertices[np.sort(idx[start:start + chunk])], dtype=np.float64) - mean
        sq += (block * block).sum(0)
    return mean, np.sqrt(sq / idx.size)


@register_model("coma")
class Coma(FaceModel):
    """The CoMA mesh autoencoder; see the module docstring.

    Buffers: ``faces_buf`` (F, 3) int64, ``mean`` and ``std`` (V, 3) float32 (input
    normalisation), and in every ``ChebConv`` / ``FixedSparseMatrix`` the matrix as ``indices``
    (2, nnz) int64 and ``values`` (nnz,) float64.

    Config keys (``model.json``): num_vertices, num_faces, latent, channels, K, activation,
    level_vertices (V_0..V_n), laplacian_nnz (levels 0..n-1), down_nnz, up_nnz (levels 1..n).
    """

    capabilities = frozenset({"reconstruct"})
    Config = ComaConfig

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
        lap_nnz, down_nnz, up_nnz = cfg["laplacian_nnz"], cfg["down_nnz"], cfg["up_nnz"]
        self.latent_size = latent
        self.register_buffer("faces_buf", torch.zeros(int(cfg["num_faces"]), 3, dtype=torch.int64))
        self.register_buffer("mean", torch.zeros(sizes[0], 3))
        self.register_buffer("std", torch.ones(sizes[0], 3))
        self.act = _ACTIVATIONS[cfg["activation"]]()

        def conv(c_in: int, c_out: int, level: int) -> ChebConv:
            return ChebConv(c_in, c_out, K, laps[level], num_vertices=sizes[level], nnz=lap_nnz[level])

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

        config = config or ComaConfig()
        config.validate()
        # writable copies: fast-simplification refuses read-only arrays (a store's memmaps)
        template = np.array(template, dtype=np.float64)
        faces = np.array(faces, dtype=np.int64)
        if template.ndim != 2 or template.shape[1] != 3:
            raise ValueError(f"coma: expected a template of shape (V, 3), got {template.shape}")
        hier = mesh_hierarchy(template, faces, [int(f) for f in config.factors])
        sizes = hier.num_vertices
        laps = [chebyshev_laplacian(hier[k].faces, sizes[k])[0] for k in range(len(config.channels))]
        downs, ups = hier.down_matrices, hier.up_matrices
        nnz = lambda mats: [int(m.nnz) for m in mats]  # noqa: E731
        model_config = {
            "num_vertices": int(template.shape[0]), "num_faces": int(faces.shape[0]),
            "latent": int(config.latent), "channels": [int(c) for c in config.channels], "K": int(config.K),
            "activation": config.activation, "factors": [int(f) for f in config.factors],
            "level_vertices": [int(s) for s in sizes], "laplacian_nnz": nnz(laps),
            "down_nnz": nnz(downs), "up_nnz": nnz(ups),
        }
        model = cls(model_config, matrices={"laplacians": laps, "down": downs, "up": ups})
        model.faces_buf.copy_(torch.from_numpy(faces))
        mean = template if mean is None else np.asarray(mean, dtype=np.float64)
        std = np.ones_like(template) if std is None else np.asarray(std, dtype=np.float64)
        floor = max(1e-8, 0.01 * float(std.mean()))
        model.mean.copy_(torch.from_numpy(mean))
        model.std.copy_(torch.from_numpy(np.maximum(std, floor)))
        return model

    # -- the autoencoder ------------------------------------------------------------------------
    def normalize(self, verts: Tensor) -> Tensor:
        """``(verts - mean) / std``. verts: (B, V, 3) -> (B, V, 3)."""
        return (verts - self.mean.to(verts.dtype)) / self.std.to(verts.dtype)

    def denormalize(self, x: Tensor) -> Tensor:
        """Inverse of :meth:`normalize`."""
        return x * self.std.to(x.dtype) + self.mean.to(x.dtype)

    def encode_normalized(self, x: Tensor) -> Tensor:
        """Latent (B, L) of normalised vertices x (B, V, 3)."""
        for conv, down in zip(self.enc_convs, self.downs):
            x = down(self.act(conv(x)))
        return self.enc_fc(x.reshape(x.shape[0], -1))

    def decode_normalized(self, z: Tensor) -> Tensor:
        """Normalised vertices (B, V, 3) of latents z (B, L)."""
        sizes, channels = self.config["level_vertices"], self.config["channels"]
        h = self.dec_fc(z).view(z.shape[0], sizes[-1], channels[-1])  # (B, V_n, C_n)
        for up, conv in zip(reversed(self.ups), self.dec_convs):
            h = self.act(conv(up(h)))
        return self.out_conv(h).contiguous()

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
        from facefactor.models._checks import as_index_array
        from facefactor.train import Stage, holdout, restore_best, run_stages, seed_everything

        config.validate()
        seed_everything(config.seed)  # the initial weights are a function of the seed alone
        idx = as_index_array(train_indices, len(store), "train_indices")
        if idx.size < 1:
            raise ValueError("coma: no training samples")
        fit_idx, val_idx = holdout(idx, config.val_fraction, config.seed, _HOLDOUT_STREAM, "coma")
        mean, std = normalization_stats(store.vertices, fit_idx)
        model = cls.build(mean, store.faces, config, mean=mean, std=std)
        loss_kind = config.loss

        def loss_fn(m: "Coma", batch: dict[str, Any], info: Any) -> tuple[Tensor, dict[str, Tensor]]:
            return coma_loss(m, batch["vertices"], loss_kind)

        has_val = val_idx.size > 0
        stage = Stage("", store.torch_dataset(fit_idx), (model.parameters, config.optimizer), loss_fn=loss_fn,
                      trainer_kwargs={"val_data": store.torch_dataset(val_idx) if has_val else None})
        result = run_stages(model, config, run_dir, [stage])[""]
        restore_best(model, run_dir, result, has_val and config.keep_best)
        return model.cpu().eval()


def coma_loss(model: Coma, verts: Tensor, kind: str = "l1") -> tuple[Tensor, dict[str, Tensor]]:
    """CoMA's training loss on a batch and the mean vertex distance in mm.

    Args:
        model: the autoencoder.
        verts: (B, V, 3) float faces, mm.
        kind: ``"l1"`` (mean absolute error) or ``"l2"`` (mean squared error) of the normalised
            coordinates.

    Returns:
        ``(loss, {"v2v_mm": mean Euclidean vertex error in mm})``; both means over the batch.
    """
    x = model.normalize(verts)
    pred = model.decode_normalized(model.encode_normalized(x))
    diff = pred - x
    loss = diff.abs().mean() if kind == "l1" else diff.square().mean()
    with torch.no_grad():
        v2v = (diff * model.std.to(diff.dtype)).norm(dim=-1).mean()
    return loss, {"v2v_mm": v2v}
