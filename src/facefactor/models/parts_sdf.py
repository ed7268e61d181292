"""Parts-based implicit 3D face model (Gu 2024, thesis chapter 4, "DeformModels"): a conditional
signed distance function over a learnt template, with an expression code and one code per facial
part (nose, eyes, mouth, rest).

eq. (4.1)  s = Phi(p | z_exp, z_nose, z_eyes, z_mouth, z_rem)

A cascade of deformation modules ExpNet -> NoseNet -> EyesNet -> MouthNet -> RemNet carries a
query point of a face onto the learnt template, whose SDF is SDFNet (eq. 4.6-4.7)::

    p_0 = p,   p_j = p_{j-1} + v_j(p_{j-1} | z_j)          j = exp, nose, eyes, mouth, rem
    Phi(p) = S(p_5) + eps(p_4 | z_rem)

Each module (Algorithms 1-2, Fig. 4.3): a Hyper-Net maps z_j to the weights of a SIREN
Deform-Net; a Landmarks-Net predicts 5 landmarks l_k(z_j); the Deform-Net reads the point relative
to every landmark, ``[p - l_1, ..., p - l_5]`` (15 values), and outputs one local displacement per
landmark (15 values; RemNet also one SDF correction per landmark, 20); a Mini Weights-Net (softmax
over 5) blends them: ``v = sum_k w_k(p) v_k``, ``eps = sum_k w_k(p) eps_k``. Layer sizes follow
tables B.1-B.4: Deform-Nets of four sine layers as wide as their code (128 expression, 48 nose /
eyes / mouth, 112 rest) and a linear output, hyper-networks of two ReLU layers as wide as the
code, landmark nets 256-256 LeakyReLU, weights nets 128-128 LeakyReLU + softmax, SDFNet a SIREN
3-112-112-112-112-1.

Coordinates: the model works in mm at its interface and, inside, in the unit ball of the data
(``x = (p - center) / scale``, the thesis's normalisation to a unit sphere); signed distances are
returned in mm.

Variants (``variant``), configurations of the same code for the baselines of §4.2.2:
    "parts": the method above.
    "imface": the ImFace-like model (Zheng et al. 2022): ExpNet and one identity deformation
        module (with the SDF correction), no parts.
    "deepsdf": a DeepSDF-style auto-decoder (Park et al. 2019): one global code concatenated to
        the point in an MLP (softplus with beta 100, a smooth ReLU as in IGR, so that the Eikonal
        and normal terms have gradients), no deformation, no template.
and ``landmarks``: "parts" (each part module predicts its own 5 part landmarks) or "global" (every
module the same five global landmarks: outer eye corners, nose tip, mouth corners; Table 4.5).

How this sits on :class:`~facefactor.models.base.FaceModel`: an implicit model has no fixed
topology, so it declares the capability "implicit" and not "reconstruct" / "disentangle":
``decode`` and ``encode`` raise; :meth:`PartsSdf.sdf` evaluates Phi, :meth:`extract_mesh` runs
marching cubes at any resolution, and codes of a new face come from auto-decoding
(:func:`facefactor.models.parts_sdf_train.fit_codes`, eq. 4.12). The evaluation compares its
meshes by SCD / F-score (``facefactor.metrics.surface``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor, nn

from facefactor.models.base import CapabilityError, Codes, FaceModel, register_model
from facefactor.nn.hypernet import HyperSiren
from facefactor.nn.landmarks import BlendWeightsNet, LandmarkNet, blend, relative_coordinates
from facefactor.nn.siren import Siren
from facefactor.train.trainer import OptimizerConfig, TrainConfig

__all__ = ["PartsSdf", "PartsSdfConfig", "NetworkConfig", "LossConfig", "FitConfig", "DataConfig",
           "VARIANTS", "STAGES", "LANDMARK_SETS", "GLOBAL_LANDMARKS", "stage_landmark_ids", "stage_names"]

VARIANTS = ("parts", "imface", "deepsdf")
#: The deformation modules of each variant in cascade order; the last one outputs the SDF correction.
STAGES = {"parts": ("expression", "nose", "eyes", "mouth", "rest"), "imface": ("expression", "identity"),
          "deepsdf": ()}
#: Five global landmarks (Multi-PIE 68-point indices): outer eye corners, nose tip, mouth corners.
GLOBAL_LANDMARKS = (36, 45, 30, 48, 54)
#: Five landmarks per part (Multi-PIE indices; after Fig. 4.4): the nose ridge, tip and alae; the
#: eye corners and the nose root between them; the mouth corners, lip midpoints and inner lip; the
#: jaw ends, the chin and the brows for the rest.
LANDMARK_SETS = {
    "expression": GLOBAL_LANDMARKS,
    "identity": GLOBAL_LANDMARKS,
    "nose": (27, 30, 31, 33, 35),
    "eyes": (36, 39, 27, 42, 45),
    "mouth": (48, 51, 54, 57, 62),
    "rest": (0, 8, 16, 19, 24),
}


def stage_names(variant: str) -> tuple[str, ...]:
    if variant not in VARIANTS:
        raise ValueError(f"parts-sdf variant: expected one of {', '.join(VARIANTS)}, got {variant!r}")
    return STAGES[variant]


def stage_landmark_ids(variant: str, landmarks: str) -> dict[str, tuple[int, ...]]:
    """Multi-PIE landmark indices each module predicts: its part's five, or five global ones."""
    if landmarks not in ("parts", "global"):
        raise ValueError(f"parts-sdf landmarks: expected 'parts' or 'global', got {landmarks!r}")
    return {s: (LANDMARK_SETS[s] if landmarks == "parts" else GLOBAL_LANDMARKS) for s in stage_names(variant)}


@dataclass
class NetworkConfig:
    """Sizes of the networks (defaults: Gu 2024, tables B.1-B.4).

    Attributes:
        variant: "parts", "imface" or "deepsdf" (see the module docstring).
        landmarks: "parts" (per-part landmarks) or "global" (five global ones for every module).
        exp_latent: expression code size (128).
        part_latent: nose / eyes / mouth code size (48).
        rest_latent: rest code size (112).
        id_latent: identity code size of the "imface" variant (default 256 = 3 x 48 + 112, the
            parts model's identity capacity).
        global_latent: code size of the "deepsdf" variant (384 = all codes of the parts model).
        deform_layers: sine layers of every Deform-Net (4; then a linear layer).
        deform_width_scale: Deform-Net and Hyper-Net widths as a multiple of the module's code
            size (1: as wide as the code, table B.1-B.2).
        sdf_hidden, sdf_layers: SDFNet width (112) and sine layers (4).
        landmark_hidden: Landmarks-Net hidden widths (256, 256).
        weights_hidden: Mini Weights-Net hidden widths (128, 128).
        deepsdf_hidden, deepsdf_layers: the "deepsdf" variant's ReLU MLP.
        omega_0: SIREN frequency factor (30).
        deform_init_scale: the Deform-Nets' initial last layer is scaled by this, so the cascade
            starts near the identity map.
        part_radius: reach (mm) of the nose, eyes and mouth modules: their displacement is
            multiplied by ``exp(-d^2 / (2 r^2))``, d the distance to the nearest of the module's
            5 generated landmarks, so a part module moves its part and leaves the far face alone
            (the thesis blends the local fields with weights that sum to 1 everywhere, so a part
            field is as free at the forehead as at its part, and only long training on many
            subjects keeps it there at zero); 0: no envelope (the thesis).
        hyper_scale_down: the Hyper-Nets' last layer weights are divided by this at
            initialisation (100: Sitzmann et al.'s hyper-network initialisation; the generated
            Deform-Net then hardly depends on a code of entries ~0.01, and it takes the thesis's
            long training for that to grow: a short run needs a smaller value).
    """

    variant: str = "parts"
    landmarks: str = "parts"
    exp_latent: int = 128
    part_latent: int = 48
    rest_latent: int = 112
    id_latent: int = 256
    global_latent: int = 384
    deform_layers: int = 4
    deform_width_scale: float = 1.0
    sdf_hidden: int = 112
    sdf_layers: int = 4
    landmark_hidden: list[int] = field(default_factory=lambda: [256, 256])
    weights_hidden: list[int] = field(default_factory=lambda: [128, 128])
    deepsdf_hidden: int = 256
    deepsdf_layers: int = 6
    omega_0: float = 30.0
    deform_init_scale: float = 0.01
    hyper_scale_down: float = 100.0
    part_radius: float = 20.0

    def code_sizes(self) -> dict[str, int]:
        """Code name -> size, in cascade order (the deepsdf variant: ``{"latent": L}``)."""
        if self.variant == "deepsdf":
            return {"latent": self.global_latent}
        size = {"expression": self.exp_latent, "nose": self.part_latent, "eyes": self.part_latent,
                "mouth": self.part_latent, "rest": self.rest_latent, "identity": self.id_latent}
        return {s: size[s] for s in stage_names(self.variant)}

    def validate(self) -> None:
        stage_names(self.variant)
        stage_landmark_ids(self.variant, self.landmarks)
        for name in ("exp_latent", "part_latent", "rest_latent", "id_latent", "global_latent", "deform_layers",
                     "sdf_hidden", "sdf_layers", "deepsdf_hidden", "deepsdf_layers"):
            if getattr(self, name) < 1:
                raise ValueError(f"config network.{name}: expected >= 1, got {getattr(self, name)}")
        if not self.part_radius >= 0:
            raise ValueError(f"config network.part_radius: expected >= 0 (mm), got {self.part_radius}")
        if not self.hyper_scale_down > 0:
            raise ValueError(f"config network.hyper_scale_down: expected > 0, got {self.hyper_scale_down}")
        if not self.deform_width_scale > 0:
            raise ValueError(f"config network.deform_width_scale: expected > 0, got {self.deform_width_scale}")


@dataclass
class LossConfig:
    """Loss weights (Gu 2024, §4.2.3; eq. 4.3, 4.8-4.11).

    Attributes:
        eikonal: lambda_Eik (50).
        normal: lambda_normal (100).
        sdf: lambda_gt (3e3), the L1 of predicted and true signed distances (normalised units).
        reg: lambda_reg (1e6) on the mean squared code entry (the DIF-Net / ImFace convention that
            this weight comes with; the thesis writes the norm of each code).
        landmark_deform: lambda_dl (100): the landmarks carried through the cascade against their
            targets after each module (the template's, see ``parts_sdf_train``).
        landmark_gen: lambda_gl (1e3): each Landmarks-Net against the landmarks of its input face.
        region_deform: weight of the dense form of the landmark deformation term: every vertex of
            a training face's registered mesh carried through the cascade against its target
            after each module, by the part it lies in (after ExpNet the subject's neutral; after
            NoseNet the template's nose and the face's other parts unchanged, ..., after RemNet
            the template): the sequential swap targets of §4.1.4 as intermediate targets of the
            cascade. Not in the thesis, which anchors the part modules at 5 landmarks each only;
            without it nothing ties a part module's field to its part between its landmarks and
            the last module (RemNet) absorbs the identity (see docs/benchmarks.md). 0: off.
    """

    eikonal: float = 50.0
    normal: float = 100.0
    sdf: float = 3e3
    reg: float = 1e6
    landmark_deform: float = 100.0
    landmark_gen: float = 1e3
    region_deform: float = 100.0


@dataclass
class DataConfig:
    """What each training step sees.

    Attributes:
        points_per_face: SDF samples drawn per face and step (half surface, half off-surface
            when the face has them).
        surface_fraction: share of the drawn samples that lie on the surface.
        swap_sdf: SDF samples of a store of part-swapped composites (``facefactor data swap``,
            then ``facefactor data sdf``; §4.1.4) added to the training faces; "" for none. The
            blend (Laplacian or affine only, Table 4.7) is the swap store's.
        n_surface, n_near, n_uniform: SDF samples used per face (the first ones of an SDF store;
            drawn when training from a mesh store): surface points with normals, near-surface and
            uniform points with signed distances.
        near_sigma: standard deviation (mm) of the near-surface offsets (mesh stores only).
        region_points: registered vertices drawn per face and step for ``loss.region_deform``
            (stores with vertex regions nose / eyes / mouth; 0: none).
    """

    points_per_face: int = 4096
    surface_fraction: float = 0.5
    swap_sdf: str = ""
    n_surface: int = 20000
    n_uniform: int = 5000
    n_near: int = 5000
    near_sigma: float = 2.0
    region_points: int = 256


@dataclass
class FitConfig:
    """Auto-decoding a new face (eq. 4.12): codes optimised with the network frozen.

    Attributes:
        steps: Adam steps (the thesis: 1,000 epochs).
        lr: learning rate.
        points: samples per step.
        reg: the latent regularisation weight while fitting (default the training one).
    """

    steps: int = 300
    lr: float = 5e-3
    points: int = 8192
    reg: float | None = None


def _gu_train() -> TrainConfig:
    # §4.2.3 (FaceScape): batch 36, 850 epochs.
    return TrainConfig(epochs=850, batch_size=36)


def _gu_optimizer() -> OptimizerConfig:
    # §4.2.3: Adam 1e-4, times 0.95 every 10 epochs (the thesis starts the decay at epoch 200).
    return OptimizerConfig(name="adam", lr=1e-4, schedule="step", gamma=0.95, step_size=10)


@dataclass
class PartsSdfConfig:
    """Training config of ``parts-sdf`` (``facefactor train parts-sdf ...``).

    Defaults are the thesis's sizes; see configs/parts-sdf*.yaml for the profiles.

    Attributes:
        network: the networks.
        loss: the loss weights.
        data: sampling and augmentation.
        train: the shared training loop (the thesis: batch 36, 850 epochs).
        optimizer: Adam 1e-4, decay 0.95 every 10 epochs (§4.2.3).
        code_lr: learning rate of the training codes (auto-decoder).
        code_init_std: standard deviation of the initial codes.
        fit: fitting codes of new faces.
        seed: seeds the run.
    """

    network: NetworkConfig = field(default_factory=NetworkConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=_gu_train)
    optimizer: OptimizerConfig = field(default_factory=_gu_optimizer)
    code_lr: float = 1e-3
    code_init_std: float = 0.01
    fit: FitConfig = field(default_factory=FitConfig)
    seed: int = 0

    def validate(self) -> None:
        self.network.validate()
        self.train.validate()
        self.optimizer.validate()
        if not 0 < self.data.surface_fraction <= 1:
            raise ValueError(f"config data.surface_fraction: expected a value in (0, 1], got {self.data.surface_fraction}")
        if self.data.points_per_face < 1:
            raise ValueError(f"config data.points_per_face: expected >= 1, got {self.data.points_per_face}")
        if self.data.region_points < 0:
            raise ValueError(f"config data.region_points: expected >= 0, got {self.data.region_points}")
        if not self.code_lr > 0:
            raise ValueError(f"config code_lr: expected > 0, got {self.code_lr}")


# -- modules ---------------------------------------------------------------------------------
class DeformModule(nn.Module):
    """One deformation module (Algorithms 1-2, Fig. 4.3): Hyper-Net -> SIREN Deform-Net over
    coordinates relative to 5 generated landmarks, blended by a Mini Weights-Net.

    Shapes:
        - points: (B, P, 3) normalised coordinates
        - code: (B, L)
        - output: displacement (B, P, 3), SDF correction (B, P) or None, landmarks (B, K, 3)

    Args:
        latent: code size L.
        width: Deform-Net and Hyper-Net width.
        layers: Deform-Net sine layers.
        base_landmarks: (K, 3) initial landmarks (normalised), the template's.
        landmark_hidden, weights_hidden: hidden widths of the landmark and weights nets.
        correction: also output an SDF correction per landmark (RemNet, eq. 4.5).
        omega_0, init_scale: SIREN frequency and initial output scale.
        hyper_scale_down: see :class:`~facefactor.nn.hypernet.HyperNet`.
        radius: the module's reach (normalised units; 0: none), see ``NetworkConfig.part_radius``.
    """

    def __init__(self, latent: int, width: int, layers: int, base_landmarks: Tensor, landmark_hidden: list[int],
                 weights_hidden: list[int], correction: bool, omega_0: float, init_scale: float,
                 hyper_scale_down: float = 100.0, radius: float = 0.0):
        super().__init__()
        k = int(base_landmarks.shape[0])
        self.num_landmarks = k
        self.radius = float(radius)
        self.correction = bool(correction)
        self.landmark_net = LandmarkNet(latent, landmark_hidden, base_landmarks)
        out = k * (4 if correction else 3)
        self.deform = HyperSiren(latent, [width, width], 3 * k, width, layers, out, omega_0=omega_0,
                                 last_scale=init_scale, weight_scale_down=hyper_scale_down)
        self.weights_net = BlendWeightsNet(3, weights_hidden, k)

    def forward(self, points: Tensor, code: Tensor) -> tuple[Tensor, Tensor | None, Tensor]:
        lmk = self.landmark_net(code)  # (B, K, 3)
        rel = relative_coordinates(points, lmk)  # (B, P, 3K)
        out = self.deform(rel, code)
        B, P, K = points.shape[0], points.shape[1], self.num_landmarks
        w = self.weights_net(points)  # (B, P, K)
        v = blend(out[..., :3 * K].reshape(B, P, K, 3), w)
        if self.radius > 0:  # a part module's reach: a Gaussian of the distance to its nearest landmark
            d2 = rel.reshape(B, P, K, 3).pow(2).sum(-1).min(dim=-1).values
            v = v * torch.exp(-0.5 * d2 / self.radius ** 2)[..., None]
        eps = None
        if self.correction:
            eps = blend(out[..., 3 * K:].reshape(B, P, K, 1), w)[..., 0]
        return v, eps, lmk


class _DeepSdfNet(nn.Module):
    """MLP of ``[x, z]`` to a signed distance (DeepSDF, Park et al. 2019; softplus, no weight norm)."""

    def __init__(self, latent: int, hidden: int, layers: int):
        super().__init__()
        widths = [3 + latent] + [hidden] * layers
        mods: list[nn.Module] = []
        for a, b in zip(widths[:-1], widths[1:]):
            mods += [nn.Linear(a, b), nn.Softplus(beta=100)]
        mods.append(nn.Linear(hidden, 1))
        self.mlp = nn.Sequential(*mods)

    def forward(self, x: Tensor, z: Tensor) -> Tensor:
        zz = z[:, None, :].expand(-1, x.shape[1], -1)
        return self.mlp(torch.cat([x, zz], dim=-1))[..., 0]


@dataclass
class SdfTrace:
    """What one pass of the cascade computed (normalised units).

    Attributes:
        sdf: (B, P) signed distances (normalised units).
        points: per module, the points after it, (B, P, 3).
        landmarks: per module name, its generated landmarks (B, K, 3).
        correction: (B, P) the SDF correction, or None.
    """

    sdf: Tensor
    points: list[Tensor]
    landmarks: dict[str, Tensor]
    correction: Tensor | None


@register_model("parts-sdf")
class PartsSdf(FaceModel):
    """The parts-based implicit face model (Gu 2024, ch. 4); see the module docstring.

    Minimises (eq. 4.11) ``L = L_rec + L_lmk + lambda_reg L_reg`` with ``L_rec`` eq. 4.8 (SDF L1,
    Eikonal and normal terms, eq. 4.3), ``L_lmk`` eq. 4.10, ``L_reg`` eq. 4.9; see
    :mod:`facefactor.models.parts_sdf_losses`.

    Config keys (JSON): ``network`` (a :class:`NetworkConfig` as a dict), ``center`` (3,) and
    ``scale`` (mm) of the normalisation, ``landmark_ids`` (the Multi-PIE indices of
    ``template_landmarks``).
    """

    capabilities: ClassVar[frozenset[str]] = frozenset({"implicit", "parts", "sample"})
    Config: ClassVar[type] = PartsSdfConfig

    def __init__(self, config: dict[str, Any]):
        super().__init__(config)
        # a model.json written before the part modules had a reach (part_radius) had none
        net = NetworkConfig(**{"part_radius": 0.0, **config.get("network", {})})
        net.validate()
        self.net = net
        self.variant = net.variant
        self.stages = stage_names(net.variant)
        self.code_sizes = net.code_sizes()
        center = torch.tensor(config.get("center", [0.0, 0.0, 0.0]), dtype=torch.float32)
        scale = float(config.get("scale", 1.0))
        if center.shape != (3,) or not scale > 0:
            raise ValueError(f"parts-sdf config: expected center of 3 values and scale > 0, got {config.get('center')} "
                             f"and {config.get('scale')}")
        self.register_buffer("center", center)
        self.register_buffer("scale", torch.tensor(scale, dtype=torch.float32))
        ids = stage_landmark_ids(net.variant, net.landmarks) if self.stages else {}
        all_ids = sorted({i for v in ids.values() for i in v} | set(GLOBAL_LANDMARKS))
        self.landmark_ids = [int(i) for i in config.get("landmark_ids", all_ids)]
        #: template landmarks (normalised units) in the order of ``landmark_ids``
        self.register_buffer("template_landmarks", torch.zeros(len(self.landmark_ids), 3))
        tl = config.get("template_landmarks")
        if tl is not None:
            self.template_landmarks.copy_(torch.tensor(tl, dtype=torch.float32))
        self.stage_landmarks = {s: [self.landmark_ids.index(i) for i in ids[s]] for s in self.stages}
        self.modules_ = nn.ModuleDict()
        for k, s in enumerate(self.stages):
            L = self.code_sizes[s]
            width = max(1, int(round(L * net.deform_width_scale)))
            base = self.template_landmarks[self.stage_landmarks[s]]
            self.modules_[s] = DeformModule(L, width, net.deform_layers, base, list(net.landmark_hidden),
                                            list(net.weights_hidden), correction=k == len(self.stages) - 1,
                                            omega_0=net.omega_0, init_scale=net.deform_init_scale,
                                            hyper_scale_down=net.hyper_scale_down,
                                            radius=net.part_radius / scale if s in ("nose", "eyes", "mouth") else 0.0)
        if self.variant == "deepsdf":
            self.deepsdf = _DeepSdfNet(net.global_latent, net.deepsdf_hidden, net.deepsdf_layers)
        else:
            self.sdf_net = Siren(3, net.sdf_hidden, net.sdf_layers, 1, omega_0=net.omega_0)
        # the prior of the training codes (per-entry mean and std), filled after training
        for name, L in self.code_sizes.items():
            self.register_buffer(f"code_mean_{name}", torch.zeros(L))
            self.register_buffer(f"code_std_{name}", torch.full((L,), 0.01))

    # -- codes ------------------------------------------------------------------------------
    def codes_to_dict(self, codes: Codes) -> dict[str, Tensor]:
        """Codes -> {code name: (B, L)} in cascade order.

        Raises:
            ValueError: a missing code or one of the wrong size.
        """
        out: dict[str, Tensor] = {}
        for name, L in self.code_sizes.items():
            if name == "expression":
                z = codes.expression
            elif name == "identity":
                z = codes.identity
            elif name == "latent":
                z = codes.latent
            else:
                z = codes.parts.get(name)
            if z is None:
                raise ValueError(f"parts-sdf ({self.variant}) needs a {name!r} code, got {sorted(codes.tensors())}")
            if z.ndim != 2 or z.shape[1] != L:
                raise ValueError(f"code {name!r}: expected shape (B, {L}), got {tuple(z.shape)}")
            out[name] = z
        return out

    def dict_to_codes(self, z: dict[str, Tensor]) -> Codes:
        codes = Codes()
        for name, value in z.items():
            if name == "expression":
                codes.expression = value
            elif name == "identity":
                codes.identity = value
            elif name == "latent":
                codes.latent = value
            else:
                codes.parts[name] = value
        return codes

    # -- the field --------------------------------------------------------------------------
    def normalise(self, points_mm: Tensor) -> Tensor:
        return (points_mm - self.center.to(points_mm)) / self.scale.to(points_mm)

    def trace(self, x: Tensor, z: dict[str, Tensor]) -> SdfTrace:
        """The cascade on normalised points ``x`` (B, P, 3) with codes ``z`` (name -> (B, L))."""
        if self.variant == "deepsdf":
            return SdfTrace(self.deepsdf(x, z["latent"]), [], {}, None)
        points, landmarks, eps = [], {}, None
        for s in self.stages:
            v, e, lmk = self.modules_[s](x, z[s])
            x = x + v
            points.append(x)
            landmarks[s] = lmk
            if e is not None:
                eps = e
        sdf = self.sdf_net(x)[..., 0]
        if eps is not None:
            sdf = sdf + eps
        return SdfTrace(sdf, points, landmarks, eps)

    def sdf(self, points: Tensor, codes: Codes) -> Tensor:
        """Phi(p | codes) in mm.

        Args:
            points: (B, P, 3) float, mm.
            codes: B faces' codes.

        Returns:
            (B, P) signed distances, mm (negative inside).
        """
        if points.ndim != 3 or points.shape[-1] != 3:
            raise ValueError(f"expected points of shape (B, P, 3), got {tuple(points.shape)}")
        z = self.codes_to_dict(codes)
        return self.trace(self.normalise(points), z).sdf * self.scale.to(points)

    def template_sdf(self, points: Tensor) -> Tensor:
        """The learnt template's SDF S(p) in mm, (..., 3) -> (...)."""
        if self.variant == "deepsdf":
            raise CapabilityError("the deepsdf variant has no template")
        return self.sdf_net(self.normalise(points))[..., 0] * self.scale.to(points)

    # -- meshes -----------------------------------------------------------------------------
    @torch.no_grad()
    def extract_mesh(self, codes: Codes, resolution: int = 128, chunk: int = 65536,
                     bound: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """The zero level set of one face by marching cubes (scikit-image).

        The field is evaluated on a grid over the cube ``[-bound, bound]^3`` (normalised units)
        and cut to the unit ball the training samples filled (``max(Phi, |x| - 1)``: nothing was
        fitted outside it, where a SIREN's field is arbitrary).

        Args:
            codes: one face's codes (batch 1).
            resolution: grid cells per axis over the cube ``[-bound, bound]^3`` (normalised).
            chunk: points evaluated per call.
            bound: half extent of the grid in normalised units (1: the unit ball of the data).

        Returns:
            ``(verts (V, 3) float64 mm, faces (F, 3) int64)``; outward normals.

        Raises:
            ValueError: a batch of several codes, a resolution below 2, no surface in the grid.
        """
        if codes.batch_size != 1:
            raise ValueError(f"extract_mesh takes the codes of one face, got a batch of {codes.batch_size}")
        if resolution < 2:
            raise ValueError(f"marching cubes resolution: expected >= 2, got {resolution}")
        try:
            from skimage.measure import marching_cubes
        except ImportError:  # pragma: no cover - depends on the install
            raise ImportError("mesh extraction needs scikit-image: pip install 'facefactor[sdf]'") from None
        z = self.codes_to_dict(codes)
        dev = self.center.device
        n = resolution + 1
        axis = torch.linspace(-bound, bound, n, device=dev)
        grid = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), dim=-1).reshape(-1, 3)
        values = torch.empty(grid.shape[0], device=dev)
        for at in range(0, grid.shape[0], chunk):
            values[at:at + chunk] = self.trace(grid[None, at:at + chunk], z).sdf[0]
        # the model is fitted inside the unit ball of the data only: outside it the face is empty
        values = torch.maximum(values, grid.norm(dim=-1) - 1.0)
        vol = values.reshape(n, n, n).double().cpu().numpy()
        if not (vol.min() < 0 < vol.max()):
            raise ValueError(f"no surface: the SDF on the grid lies in [{vol.min():.4g}, {vol.max():.4g}]")
        spacing = 2 * bound / resolution
        verts, faces, _, _ = marching_cubes(vol, level=0.0, spacing=(spacing,) * 3, gradient_direction="ascent")
        verts = verts - bound
        scale = float(self.scale)
        center = self.center.double().cpu().numpy()
        return verts * scale + center, faces.astype(np.int64)

    # -- sampling ---------------------------------------------------------------------------
    def sample(self, n: int, generator: torch.Generator | None = None) -> Codes:
        """``n`` codes from per-entry Gaussians fitted to the training codes."""
        if n < 1:
            raise ValueError(f"sample: expected n >= 1, got {n}")
        z = {}
        for name, L in self.code_sizes.items():
            mean, std = self.get_buffer(f"code_mean_{name}"), self.get_buffer(f"code_std_{name}")
            eps = torch.randn(n, L, generator=generator, device=mean.device if generator is None else "cpu")
            z[name] = mean + std * eps.to(mean.device)
        return self.dict_to_codes(z)

    def set_code_prior(self, codes: dict[str, Tensor]) -> None:
        """Fit the sampling prior to training codes (name -> (N, L))."""
        for name, z in codes.items():
            self.get_buffer(f"code_mean_{name}").copy_(z.mean(0))
            self.get_buffer(f"code_std_{name}").copy_(z.std(0) if z.shape[0] > 1 else torch.zeros_like(z[0]))

    @property
    def num_vertices(self) -> int:
        """0: an implicit model has no fixed topology (meshes come from :meth:`extract_mesh`)."""
        return 0

    @classmethod
    def open_training_store(cls, path: Any) -> Any:
        """An SDF sample directory (with its mesh store) or a mesh store."""
        from facefactor.models.parts_sdf_train import SdfTrainingStore

        return SdfTrainingStore.open(path)

    @classmethod
    def train_model(cls, store: Any, train_indices: Any, config: Any, run_dir: Any) -> "PartsSdf":
        from facefactor.models.parts_sdf_train import train_parts_sdf

        return train_parts_sdf(store, train_indices, config, run_dir)
