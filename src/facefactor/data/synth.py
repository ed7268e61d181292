"""Synthetic face datasets with full ground truth, from the ICT face model or the procedural face.

The ICT model is linear (neutral + identity modes + expression shapes). Real faces are not: how an
expression moves the surface depends on the face it is on. The generator composes each sample so
that it does, as FaceWarehouse's expressions were made:

1. **Identity.** In the ``linear`` regime (the default), coefficients c ~ N(0, 1) for the first
   ``id_modes`` identity modes (default 40; the modes are already scaled by their standard
   deviation); ``detailed`` and ``manifold`` identities are in ``facefactor.data.synth_regimes``. Training and test identities come
   from separate seeded streams (``SeedSequence([seed, role, index])``, role 0 train, 1 test), so a
   test identity never coincides with a training one and a smaller ``--ids`` gives a subset of the
   same identities.
2. **Expression by deformation transfer.** The generic expression of a sample (the ICT neutral plus
   its weighted expression shapes, jawOpen excluded) is a deformation of the generic neutral; its
   per-vertex deformation gradients are carried onto the identity's neutral by deformation transfer
   (``facefactor.geometry.transfer``, solved on the identity's own reference, factorised once per
   identity). Each sample is transferred whole: deformation transfer is not linear in the shapes
   (the normal term of the gradients depends on the deformed surface), so combining separately
   transferred shapes would differ (by about 0.03 mm for a two-shape mix).
3. **Jaw articulation.** jawOpen is not an offset: the lower face rotates about a hinge axis by
   angle theta = w * theta_max. The axis runs along the line through landmarks 0 and 16 (the face
   contour at eye level); the hinge point sits below and behind their midpoint by 0.25 and 0.15 of
   the identity's nasion-chin height (landmarks 27, 8), near the temporomandibular joint. theta_max
   is calibrated on the generic face so the chin (landmark 8) moves as far as ICT's own jawOpen
   shape moves it (about 0.35 rad, 20 degrees). Skinning weights are harmonic (uniform Laplacian,
   Dirichlet constraints): 1 on the lower arc of the mouth opening and on vertices more than
   0.08 rad below the hinge-mouth plane, 0 on the upper arc and more than 0.08 rad above it, smooth
   in between, so lips part and cheeks stretch. Applied after the blendshapes (linear blend
   skinning about the hinge).
4. **Expression style per identity.** Each identity has a gain per shape group (a shape without its
   _L/_R side) drawn from U(0.7, 1.3) and a left/right asymmetry a ~ U(-0.1, 0.1): left weights are
   multiplied by (1 + a), right by (1 - a). So "the same expression" is not the same offset on
   every face. The effective weights (after gains and intensity) are stored as the ``au`` label.
   The ``corrective`` expression regime adds combination shapes driven by products of co-active
   weights before the transfer, and opens the jaw 1.5 times further
   (``facefactor.data.synth_regimes.Correctives``).
5. **Scan-like corruption** (off by default): Gaussian vertex noise of ``noise`` mm, and a random
   rigid motion (rotation angle ~ N(0, rigid_deg) about a random axis, translation ~ N(0, rigid_deg) mm
   per axis) when ``rigid_deg`` > 0.

Decimated profiles (``decimate=V``) decimate the template once (quadric edge collapse,
``facefactor.geometry.decimation``) and map every generated mesh through the barycentric
down-sampling matrix, so every mesh of a store shares the coarse topology.
"""

from __future__ import annotations

import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from facefactor.data.ict import FACS_TO_ICT
from facefactor.data.presets import Preset, get_preset

__all__ = ["SynthConfig", "ICTSource", "ProceduralSource", "synthesize", "build_source", "jaw_rig", "JawRig"]

_JAW_BAND = 0.08  # rad either side of the hinge-mouth plane left to the harmonic interpolation
_GAIN_RANGE = (0.7, 1.3)
_ASYM_RANGE = 0.1


@dataclass
class SynthConfig:
    """What ``facefactor data synth`` makes; stored in meta.json to regenerate bit for bit."""

    preset: str = "fw"
    source: str = "ict"            # "ict" or "procedural"
    ids: int | None = None         # identities (default: the preset's)
    seed: int = 0
    region: str = "narrow"         # ICT: "narrow" (6,706 vertices) or "full" (9,409)
    id_modes: int = 40             # ICT identity modes used
    decimate: int | None = None    # target vertex count of a decimated template
    noise: float = 0.0             # Gaussian vertex noise, mm
    rigid_deg: float = 0.0         # random rigid motion: rotation std (deg) and translation std (mm)
    frames: int | None = None      # coma: frames per sequence (default: the preset's)
    resolution: int = 48           # procedural: grid resolution
    identity: str = "linear"       # ICT identity regime: "linear", "detailed" or "manifold"
    expression: str = "standard"   # ICT expression regime: "standard" or "corrective"
    traits: int = 12               # manifold: latent traits k

    def validate(self) -> None:
        get_preset(self.preset)
        if self.source not in ("ict", "procedural"):
            raise ValueError(f"source must be 'ict' or 'procedural', got {self.source!r}")
        if self.ids is not None and self.ids < 2:
            raise ValueError(f"--ids must be at least 2, got {self.ids}")
        if not 1 <= self.id_modes <= 100:
            raise ValueError(f"--id-modes must be in 1..100, got {self.id_modes}")
        if self.noise < 0 or self.rigid_deg < 0:
            raise ValueError("--noise and --rigid-deg must be non-negative")
        if self.frames is not None and self.frames < 3:
            raise ValueError(f"--frames must be at least 3, got {self.frames}")
        from facefactor.data.synth_regimes import EXPRESSION_REGIMES, IDENTITY_REGIMES

        if self.identity not in IDENTITY_REGIMES:
            raise ValueError(f"--identity must be one of {', '.join(IDENTITY_REGIMES)}, got {self.identity!r}")
        if self.expression not in EXPRESSION_REGIMES:
            raise ValueError(f"--expression must be one of {', '.join(EXPRESSION_REGIMES)}, "
                             f"got {self.expression!r}")
        if self.source != "ict" and (self.identity != "linear" or self.expression != "standard"):
            raise ValueError("--identity and --expression regimes other than linear/standard need --source ict")
        if self.identity != "linear" and self.id_modes != 100:
            raise ValueError(f"--identity {self.identity} uses all 100 ICT identity modes; --id-modes "
                             f"applies to --identity linear (got {self.id_modes})")
        if not 1 <= self.traits <= 100:
            raise ValueError(f"--traits must be in 1..100, got {self.traits}")
        if self.decimate is not None and self.decimate < 100:
            raise ValueError(f"--decimate must be at least 100 vertices, got {self.decimate}")


# ------------------------------------------------------------------------------------------------
# jaw articulation
@dataclass
class JawRig:
    hinge: np.ndarray     # (3,) point on the axis
    axis: np.ndarray      # (3,) unit axis; positive rotation opens the jaw
    weights: np.ndarray   # (V,) skinning weights in [0, 1]


def _rotation(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(K, 3, 3) rotations about a unit ``axis`` by ``angle`` (K,) (Rodrigues)."""
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.asarray(angle, dtype=np.float64)[:, None, None]
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * (k @ k)


def _mouth_arcs(verts: np.ndarray, faces: np.ndarray, mouth_centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Upper and lower arcs of the boundary loop around the mouth (empty if the mouth is closed)."""
    from facefactor.geometry.topology import boundary_loops

    loops = [loop for loop in boundary_loops(faces) if len(loop) >= 6]
    if len(loops) < 2:  # only the outer boundary: no mouth opening
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    dist = [np.linalg.norm(verts[loop].mean(0) - mouth_centre) for loop in loops]
    loop = loops[int(np.argmin(dist))]
    if np.linalg.norm(verts[loop].mean(0) - mouth_centre) > 15.0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    x = verts[loop, 0]
    a, b = sorted((int(np.argmin(x)), int(np.argmax(x))))
    arc1, arc2 = loop[a:b + 1], np.concatenate([loop[b:], loop[:a + 1]])
    if verts[arc1, 1].mean() > verts[arc2, 1].mean():
        return arc1, arc2
    return arc2, arc1


def jaw_rig(verts: np.ndarray, faces: np.ndarray, landmarks: np.ndarray) -> JawRig:
    """Hinge, axis and harmonic skinning weights of the jaw for one face (see module doc)."""
    from facefactor.geometry.laplacian import uniform_laplacian

    verts = np.asarray(verts, dtype=np.float64)
    lm = verts[landmarks]
    axis = lm[16] - lm[0]
    axis /= np.linalg.norm(axis)
    height = float(np.linalg.norm(lm[27] - lm[8]))
    hinge = (lm[0] + lm[16]) / 2 + np.array([0.0, -0.25 * height, -0.15 * height])
    mouth = (lm[62] + lm[66]) / 2
    # Angle of every vertex about the axis, measured from the hinge->mouth direction; positive
    # towards the chin (the direction the jaw opens).
    ref = mouth - hinge
    ref -= axis * (ref @ axis)
    ref /= np.linalg.norm(ref)
    down = np.cross(axis, ref)
    if down @ (lm[8] - hinge) < 0:
        down = -down
        axis = -axis  # keep (axis, ref, down) right-handed so positive rotation moves ref to down
    rel = verts - hinge
    phi = np.arctan2(rel @ down, rel @ ref)
    upper, lower = _mouth_arcs(verts, faces, mouth)
    V = verts.shape[0]
    fixed = np.full(V, np.nan)
    fixed[phi > _JAW_BAND] = 1.0
    fixed[phi < -_JAW_BAND] = 0.0
    fixed[lower] = 1.0
    fixed[upper] = 0.0
    known = ~np.isnan(fixed)
    L = uniform_laplacian(faces, V).tocsr()
    w = np.where(known, fixed, 0.0)
    free = np.flatnonzero(~known)
    if free.size:
        A = L[free][:, free].tocsc()
        rhs = -(L[free][:, np.flatnonzero(known)] @ fixed[known])
        w[free] = spla.spsolve(A, rhs)
    return JawRig(hinge=hinge, axis=axis, weights=np.clip(w, 0.0, 1.0))


def articulate(verts: np.ndarray, rig: JawRig, angle: np.ndarray) -> np.ndarray:
    """Rotate the jaw of ``verts`` (K, V, 3) by ``angle`` (K,) rad with linear blend skinning."""
    R = _rotation(rig.axis, angle)                                  # (K, 3, 3)
    rel = verts - rig.hinge
    rotated = np.einsum("kij,kvj->kvi", R, rel) + rig.hinge
    return verts + rig.weights[None, :, None] * (rotated - verts)


# ------------------------------------------------------------------------------------------------
# face sources
class ICTSource:
    """Identities and expressions from the ICT face model (see the module doc)."""

    name = "ict"

    def __init__(self, ict_path: Any = None, region: str = "narrow", id_modes: int = 40,
                 identity: str = "linear", expression: str = "standard", traits: int = 12):
        from facefactor.data.face_parts import PART_NAMES, part_labels
        from facefactor.data.ict import load_ict
        from facefactor.data import synth_regimes as regimes

        self.model = load_ict(ict_path, region=region)
        self.id_modes = id_modes
        self.template = self.model.neutral
        self.faces = self.model.faces
        self.landmarks = self.model.landmarks
        self.regions = part_labels(self.template, self.faces, self.landmarks)
        self.region_names = PART_NAMES
        self.shape_names = self.model.expression_names
        self._jaw = self.shape_names.index("jawOpen")
        # The jaw's full opening angle, calibrated on the generic face against ICT's jawOpen.
        rig = jaw_rig(self.template, self.faces, self.landmarks)
        chin = self.landmarks[8]
        radius = np.linalg.norm(np.cross(self.template[chin] - rig.hinge, rig.axis))
        self.jaw_max_angle = float(np.linalg.norm(self.model.expression_modes[self._jaw, chin]) / radius)
        self._source_op = None
        self.identity_regime, self.expression_regime = identity, expression
        self.detail = self.manifold = self.correctives = None
        if identity == "detailed":
            self.detail = regimes.DetailField(self.template, self.faces)
        elif identity == "manifold":
            self.manifold = regimes.ManifoldMap(self.template, self.faces, self.landmarks, traits=traits,
                                                num_coeffs=self.model.identity_modes.shape[0])
        if expression == "corrective":
            self.correctives = regimes.Correctives(self.template, self.faces, self.model.expression_modes)
            self.jaw_max_angle *= regimes.CORRECTIVE_JAW

    @property
    def num_identity_params(self) -> int:
        """Length of an identity's parameters (its ``identity_coeffs`` label): the ICT
        coefficients (linear); those and the detail amplitudes (detailed); the traits (manifold)."""
        if self.detail is not None:
            return self.model.identity_modes.shape[0] + self.detail.num_params
        if self.manifold is not None:
            return self.manifold.traits
        return self.id_modes

    def draw_identity(self, rng: np.random.Generator) -> np.ndarray:
        if self.detail is not None:
            return np.concatenate([rng.standard_normal(self.model.identity_modes.shape[0]), self.detail.draw(rng)])
        return rng.standard_normal(self.num_identity_params)

    def neutral(self, coeffs: np.ndarray) -> np.ndarray:
        modes = self.model.identity_modes
        if self.detail is not None:
            base = self.template + np.tensordot(coeffs[: modes.shape[0]], modes, axes=1)
            return self.detail.displace(base, coeffs[modes.shape[0]:])
        if self.manifold is not None:
            base = self.template + np.tensordot(self.manifold.coefficients(coeffs)[0], modes, axes=1)
            return self.manifold.deform(base, coeffs)
        return self.template + np.tensordot(coeffs, modes[: self.id_modes], axes=1)

    def rig(self, coeffs: np.ndarray) -> dict[str, Any]:
        """Everything needed to pose one identity: its neutral, its factorised deformation
        transfer (the generic neutral's gradient operator shared by all identities) and its jaw."""
        from facefactor.geometry.transfer import DeformationTransfer

        neutral = self.neutral(coeffs)
        dt = DeformationTransfer(neutral, self.faces)
        if self._source_op is None:
            self._source_op = dt.source_operator(self.template)
        dt._src = self._source_op
        return {"neutral": neutral, "dt": dt, "jaw": jaw_rig(neutral, self.faces, self.landmarks)}

    def pose(self, rig: dict[str, Any], weights: np.ndarray, batch: int = 64) -> np.ndarray:
        """Faces (K, V, 3) of one identity for expression weight vectors ``weights`` (K, S).

        The generic expression (neutral + weighted ICT shapes, jawOpen excluded) of each row is
        carried onto the identity by deformation transfer; then the jaw is articulated.
        """
        weights = np.atleast_2d(np.asarray(weights, dtype=np.float64))
        shape_w = weights.copy()
        shape_w[:, self._jaw] = 0.0
        out = np.repeat(rig["neutral"][None], weights.shape[0], axis=0)
        moving = np.flatnonzero(np.any(shape_w != 0, axis=1))
        for start in range(0, len(moving), batch):
            rows = moving[start:start + batch]
            generic = self.template + np.tensordot(shape_w[rows], self.model.expression_modes, axes=1)
            if self.correctives is not None:
                generic = generic + self.correctives.offsets(weights[rows])
            out[rows] = rig["dt"](self.template, generic)
        angle = weights[:, self._jaw] * self.jaw_max_angle
        if np.any(angle != 0):
            out = articulate(out, rig["jaw"], angle)
        return out


class ProceduralSource:
    """Identities and expressions from the built-in procedural face (facefactor.data.procedural)."""

    name = "procedural"

    def __init__(self, resolution: int = 48, seed: int = 0):
        from facefactor.data.procedural import ProceduralFace

        self.face_model = ProceduralFace(resolution=resolution, seed=seed)
        self.template = self.face_model.template
        self.faces = self.face_model.faces
        self.landmarks = self.face_model.landmarks
        self.regions = self.face_model.regions
        self.region_names = tuple(self.face_model.region_names)
        self.shape_names = tuple(self.face_model.expression_names)

    @property
    def num_identity_params(self) -> int:
        return len(self.face_model.identity_names)

    def draw_identity(self, rng: np.random.Generator) -> np.ndarray:
        return rng.standard_normal(self.num_identity_params)

    def neutral(self, coeffs: np.ndarray) -> np.ndarray:
        return self.face_model.neutral(coeffs)

    def rig(self, coeffs: np.ndarray) -> dict[str, Any]:
        return {"coeffs": np.asarray(coeffs, dtype=np.float64), "neutral": self.neutral(coeffs)}

    def pose(self, rig: dict[str, Any], weights: np.ndarray) -> np.ndarray:
        # The procedural shapes are defined for weights in [0, 1.5]; negative weights (CoMA's
        # cheeks_in is a negative cheek puff on ICT) have no procedural meaning and become 0.
        weights = np.clip(np.asarray(weights, dtype=np.float64), 0.0, None)
        coeffs = np.broadcast_to(rig["coeffs"], (weights.shape[0], rig["coeffs"].shape[0]))
        return np.asarray(self.face_model.face(coeffs, weights), dtype=np.float64).reshape(weights.shape[0], -1, 3)


def build_source(config: SynthConfig, ict_path: Any = None) -> ICTSource | ProceduralSource:
    if config.source == "ict":
        return ICTSource(ict_path, region=config.region, id_modes=config.id_modes, identity=config.identity,
                         expression=config.expression, traits=config.traits)
    return ProceduralSource(resolution=config.resolution, seed=config.seed)


# ------------------------------------------------------------------------------------------------
# samples of a preset
@dataclass
class _Sample:
    expression: str
    intensity: float
    weights: dict[str, float]
    is_neutral: bool
    frame: int = -1


def _preset_samples(preset: Preset, shape_names: tuple[str, ...], frames: int, rng: np.random.Generator
                    ) -> list[_Sample]:
    """The samples of one identity (sequence timing drawn from ``rng``)."""
    usable = [e for e in preset.expressions if not e.weights or any(k in shape_names for k in e.weights)]
    out: list[_Sample] = []
    if preset.kind == "fixed":
        for e in usable:
            w = {k: v for k, v in e.weights.items() if k in shape_names}
            out.append(_Sample(e.name, e.intensity if e.weights else 0.0, w, not e.weights))
        return out
    # sequences: rise from neutral to the peak and back, per-identity timing
    for e in usable:
        w = {k: v for k, v in e.weights.items() if k in shape_names}
        peak = rng.uniform(0.4, 0.6)
        gamma = rng.uniform(0.7, 1.4)
        t = np.linspace(0.0, 1.0, frames)
        level = np.where(t < peak, (t / peak) ** gamma, ((1 - t) / (1 - peak)) ** gamma)
        for k, lv in enumerate(level):
            out.append(_Sample(e.name, float(lv), {n: v * float(lv) for n, v in w.items()}, bool(lv == 0.0), k))
    return out


def _style(shape_names: tuple[str, ...], rng: np.random.Generator) -> np.ndarray:
    """Per-identity gain of every shape (S,): group gain times a left/right asymmetry."""
    groups = sorted({n[:-2] if n.endswith(("_L", "_R")) else n for n in shape_names})
    gain = dict(zip(groups, rng.uniform(*_GAIN_RANGE, size=len(groups))))
    asym = rng.uniform(-_ASYM_RANGE, _ASYM_RANGE)
    out = np.empty(len(shape_names))
    for i, n in enumerate(shape_names):
        side = 1 + asym if n.endswith("_L") else 1 - asym if n.endswith("_R") else 1.0
        out[i] = gain[n[:-2] if n.endswith(("_L", "_R")) else n] * side
    return out


def _identity_roles(preset: Preset, n_ids: int) -> np.ndarray:
    """True for test identities (the preset's protocol, scaled to ``n_ids``)."""
    rule, value = preset.test_rule
    test = np.zeros(n_ids, dtype=bool)
    if rule == "none":
        return test
    if rule == "fraction":
        n_test = int(round(value * n_ids))
    else:
        n_test = int(round(value * n_ids / preset.default_ids))
    n_test = min(max(n_test, 1), n_ids - 1)
    if rule == "first":
        test[:n_test] = True
    else:  # "last" and "fraction": the last identities
        test[n_ids - n_test:] = True
    return test


def _rigid(rng: np.random.Generator, deg: float) -> tuple[np.ndarray, np.ndarray]:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.deg2rad(rng.normal(0.0, deg))
    return _rotation(axis, np.array([angle]))[0], rng.normal(0.0, deg, size=3)


class _Generator:
    """Makes one identity's samples; one per process (the source is built once per process)."""

    def __init__(self, config: SynthConfig, ict_path: Any):
        self.config = config
        self.preset = get_preset(config.preset)
        self.source = build_source(config, ict_path)
        self.n_ids = config.ids or self.preset.default_ids
        self.frames = config.frames or self.preset.default_frames
        self.roles = _identity_roles(self.preset, self.n_ids)
        self.down: sp.csr_matrix | None = None

    def samples(self, i: int) -> list[_Sample]:
        return _preset_samples(self.preset, self.source.shape_names, self.frames,
                               np.random.default_rng(np.random.SeedSequence([self.config.seed, 3, i])))

    def identity(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(verts (K, V, 3) float32, effective weights (K, S) float32, coefficients (P,))."""
        config, source, names = self.config, self.source, self.source.shape_names
        role = 1 if self.roles[i] else 0
        rng = np.random.default_rng(np.random.SeedSequence([config.seed, role, i]))
        coeffs = source.draw_identity(rng)
        gains = _style(names, rng)
        samples = self.samples(i)
        W = np.array([[s.weights.get(n, 0.0) for n in names] for s in samples]).reshape(len(samples), len(names))
        W = W * gains
        W[[s.is_neutral for s in samples]] = 0.0
        verts = source.pose(source.rig(coeffs), W)
        if config.noise > 0 or config.rigid_deg > 0:
            noise_rng = np.random.default_rng(np.random.SeedSequence([config.seed, 5, i]))
            for k in range(verts.shape[0]):
                if config.rigid_deg > 0:
                    R, t = _rigid(noise_rng, config.rigid_deg)
                    c = verts[k].mean(0)
                    verts[k] = (verts[k] - c) @ R.T + c + t
                if config.noise > 0:
                    verts[k] += noise_rng.normal(0.0, config.noise, size=verts[k].shape)
        if self.down is not None:
            verts = np.stack([self.down @ v for v in verts])
        return verts.astype(np.float32), W.astype(np.float32), coeffs


_WORKER: _Generator | None = None


def _worker_init(config: SynthConfig, ict_path: Any, down: Any) -> None:
    global _WORKER
    _WORKER = _Generator(config, ict_path)
    _WORKER.down = down


def _worker_identity(i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    assert _WORKER is not None
    return _WORKER.identity(i)


def regime_report(config: SynthConfig, source: Any, preset: Preset) -> dict[str, Any]:
    """What the regimes are measured to be (docs/data.md): the identity floor of a 50-dimensional
    linear model (140 training, 100 held-out identities of this seed's streams) and the
    non-additive part of the preset's combination expressions on identity 0 (mm)."""
    from facefactor.data.synth_regimes import identity_floor, non_additive_part

    out: dict[str, Any] = {"identity": config.identity, "expression": config.expression}
    if not isinstance(source, ICTSource):
        return out
    floor = identity_floor(source.neutral, source.draw_identity, seed=config.seed)
    out["linear50_floor_mm"] = floor["mean_mm"]
    out["linear50_floor_median_mm"] = floor["median_mm"]
    out["linear50_train_fit_mm"] = floor["train_mm"]
    names = source.shape_names
    combos = []
    for e in preset.expressions:
        w = np.array([e.weights.get(n, 0.0) for n in names])
        if np.count_nonzero(w) >= 2:
            combos.append(w)
    rig = source.rig(source.draw_identity(np.random.default_rng(np.random.SeedSequence([config.seed, 0, 0]))))
    out["non_additive_mm"] = non_additive_part(source.pose, rig, combos)
    out["combinations"] = len(combos)
    return out


def _bounded_map(pool: Any, fn: Callable, items: range, window: int):
    """pool.map that keeps at most ``window`` results in flight (memory stays flat for many items)."""
    import collections

    pending: collections.deque = collections.deque()
    it = iter(items)
    for item in it:
        pending.append(pool.submit(fn, item))
        if len(pending) >= window:
            break
    while pending:
        yield pending.popleft().result()
        for item in it:
            pending.append(pool.submit(fn, item))
            break


def synthesize(config: SynthConfig, out: str | Path, *, ict_path: Any = None, overwrite: bool = False,
               workers: int = 1, progress: Callable[[str], None] | None = None, measure: bool = False) -> Path:
    """Generate the preset's dataset into a store at ``out``; returns its path.

    ``workers`` > 1 makes identities in that many processes; the store is the same byte for byte
    (every identity draws from its own seeded stream and is written in order). Identities stream
    to the store (at most ``2 * workers`` made ahead), so thousands fit in flat memory.
    ``measure`` measures the regime (:func:`regime_report`), prints it and keeps it in meta.json.
    """
    from facefactor.data import StoreWriter

    config.validate()
    if workers < 1:
        raise ValueError(f"--workers must be at least 1, got {workers}")
    gen = _Generator(config, ict_path)
    source, n_ids, names = gen.source, gen.n_ids, gen.source.shape_names
    faces, template, landmarks, regions = source.faces, source.template, source.landmarks, source.regions
    if config.decimate:
        from facefactor.geometry.decimation import decimate, sampling_matrices

        cv, cf = decimate(template, faces, config.decimate)
        down, _up = sampling_matrices(template, faces, cv, cf)
        gen.down = sp.csr_matrix(down)
        # landmark / region of a coarse vertex: the fine vertex with the largest weight
        owner = np.asarray(gen.down.argmax(axis=1)).ravel()
        landmarks = np.array([int(np.argmin(np.linalg.norm(cv - template[i], axis=1))) for i in landmarks])
        regions = regions[owner]
        faces, template = cf, cv

    per_id = [gen.samples(i) for i in range(n_ids)]
    total = sum(len(s) for s in per_id)
    report = progress or (lambda msg: print(msg, file=sys.stderr, flush=True))
    meta_extra = {"generator": {"module": "facefactor.data.synth", "config": asdict(config),
                                "shape_names": list(names),
                                "jaw_max_angle": getattr(source, "jaw_max_angle", None)}}
    if measure:
        t = time.perf_counter()
        measured = regime_report(config, source, gen.preset)
        meta_extra["generator"]["regime_report"] = measured
        if "linear50_floor_mm" in measured:
            report(f"synth {config.preset} --identity {config.identity}: a 50-dim linear identity model of 140 "
                   f"training identities leaves {measured['linear50_floor_mm']:.3f} mm (median "
                   f"{measured['linear50_floor_median_mm']:.3f}) on 100 held-out neutrals (training fit "
                   f"{measured['linear50_train_fit_mm']:.3f} mm)")
            report(f"synth {config.preset} --expression {config.expression}: non-additive part "
                   f"{measured['non_additive_mm']:.3f} mm (combination minus the sum of its single shapes, "
                   f"mean over {measured['combinations']} combinations; {time.perf_counter() - t:.0f} s)")
    t0 = last = time.perf_counter()
    pool = None
    if workers > 1 and n_ids > 1:
        import concurrent.futures as cf_
        import multiprocessing as mp

        pool = cf_.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                       initializer=_worker_init, initargs=(config, ict_path, gen.down))
        results = _bounded_map(pool, _worker_identity, range(n_ids), 2 * workers)
    else:
        results = (gen.identity(i) for i in range(n_ids))
    try:
        with StoreWriter(out, name=f"{config.preset}-{config.source}", faces=faces,
                         num_vertices=template.shape[0], num_samples=total, overwrite=overwrite) as writer:
            writer.declare_label("au", list(names), aliases={
                au: cols for au, cols in FACS_TO_ICT.items() if all(c in names for c in cols)})
            writer.declare_label("identity_coeffs", [f"c{k}" for k in range(source.num_identity_params)])
            writer.set_landmarks(landmarks)
            writer.set_regions(regions, list(source.region_names))
            writer.meta["provenance"] = meta_extra
            index = 0
            for i, (verts, W, coeffs) in enumerate(results):
                samples = per_id[i]
                identity = f"{'test' if gen.roles[i] else 'id'}{i:04d}"
                tags = [f"{config.source}:{config.preset}:{identity}:{s.expression}"
                        + (f":{s.frame:04d}" if s.frame >= 0 else "") for s in samples]
                writer.add(verts, identity=identity, expression=[s.expression for s in samples],
                           intensity=[s.intensity for s in samples], is_neutral=[s.is_neutral for s in samples],
                           source=tags, labels={"au": W, "identity_coeffs": np.repeat(
                               coeffs[None], len(samples), 0).astype(np.float32)})
                index += len(samples)
                now = time.perf_counter()
                if now - last > 5.0 or i == n_ids - 1:
                    last = now
                    report(f"synth {config.preset}: identity {i + 1}/{n_ids}, {index}/{total} meshes, "
                           f"{now - t0:.0f} s")
            _add_splits(writer, gen.preset, per_id, n_ids, gen.roles)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    return Path(out)


def _add_splits(writer: Any, preset: Preset, per_id: list[list[_Sample]], n_ids: int, roles: np.ndarray) -> None:
    sample_id = np.concatenate([np.full(len(s), i) for i, s in enumerate(per_id)])
    if preset.kind == "fixed":
        test = np.flatnonzero(roles[sample_id])
        train = np.flatnonzero(~roles[sample_id])
        writer.add_split("default", train, test)
        return
    expr = np.array([s.expression for samples in per_id for s in samples])
    frame = np.array([s.frame for samples in per_id for s in samples])
    # interpolation: in every sequence, every 10th frame to test (CoMA protocol)
    test = frame % 10 == 9
    writer.add_split("default", np.flatnonzero(~test), np.flatnonzero(test))
    writer.add_split("interpolation", np.flatnonzero(~test), np.flatnonzero(test))
    for name in dict.fromkeys(expr):
        held = expr == name
        writer.add_split(f"extrapolation-{name}", np.flatnonzero(~held), np.flatnonzero(held))
