"""Identity and expression regimes of the synthetic ICT data (``facefactor data synth``).

The ICT identity space is linear: with identities drawn from 40 of its modes, 140 training
identities span the test identities exactly, and a linear model of them is near exact on held-out
faces (0.13 mm), where linear models leave about 1 mm on real registered scans (Jiang et al. 2019,
Table 1: bilinear 0.993 mm on FaceWarehouse). The regimes here make identities that behave like
real data, or that hold nonlinear structure a nonlinear model can find:

- ``linear``: c ~ N(0, 1) on the first ``id_modes`` ICT modes (the default; unchanged).
- ``detailed``: c ~ N(0, 1) on all 100 ICT modes (already scaled by their standard deviations),
  plus a per-identity detail displacement along the surface normal n of the identity's ICT neutral,
  ``d(v) = sum_k a_k phi_k(v) n(v)``, where phi_k (k = 1..K, K = ``DETAIL_MODES``) are the lowest
  non-constant Laplace-Beltrami eigenfunctions of the template (cotangent stiffness, lumped mass;
  solved on the template decimated to 1,500 vertices and interpolated back; each scaled to unit RMS
  over the vertices) and ``a_k ~ N(0, (s (lambda_k / lambda_1)^(-p/2))^2)``,
  a power-law spectrum of exponent p = ``DETAIL_POWER`` and scale s = ``DETAIL_SCALE`` mm.
  K = 300 exceeds what 140 training identities span, so no PCA of them captures the detail; s is
  calibrated so a 50-dimensional linear identity model fitted to 140 training identities leaves
  0.8-1.0 mm on held-out neutrals (:func:`identity_floor` measures it).
- ``manifold``: k latent traits z ~ N(0, I_k) (``traits``, default 12) through a fixed smooth
  nonlinear map (random Fourier features, :class:`ManifoldMap`) into the 100 ICT coefficients, each
  standardised to unit variance, then part-wise nonlinear shape changes with angles
  ``theta = amplitude * tanh(u . z / sqrt(k))`` (fixed directions u): the nose bent about its bridge
  (landmark 27) and its tip turned about the vertical axis through the middle of the nose, each
  jaw side swung outward about the forward axis through its contour landmark (0, 16), the chin
  pushed forward about the lateral axis through the lower lip (landmark 57), and the lips
  thickened along their normals. Every vertex rotates by ``theta * w(v)`` with smooth weights
  ``w`` on the template (a bend, not a rigid cut). A k-dimensional nonlinear decoder can be exact;
  a 50-dimensional linear model cannot (:func:`identity_floor`).

The fixed maps (the manifold map, the corrective gains) come from their own constant seeds, so they
are the same for every ``--seed``: the seed draws identities, never the regime itself.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["Correctives", "non_additive_part", "IDENTITY_REGIMES", "EXPRESSION_REGIMES", "DETAIL_MODES", "DETAIL_POWER", "DETAIL_SCALE",
           "DetailField", "ManifoldMap", "identity_floor", "rotate_about", "smoothstep"]

IDENTITY_REGIMES = ("linear", "detailed", "manifold")
EXPRESSION_REGIMES = ("standard", "corrective")

DETAIL_MODES = 300
DETAIL_POWER = 1.0
#: mm; calibrated (docs/data.md) so the 50-dim linear floor on held-out neutrals is 0.8-1.0 mm
DETAIL_SCALE = 0.36
_DETAIL_COARSE = 1500
_BASIS_CACHE: dict = {}

_MAP_SEED = 20190417       # the manifold map: fixed for every --seed
_FEATURES = 256            # random Fourier features of the manifold map
_FREQ = 0.55               # their frequency scale (per trait)
_DETAIL_FREQ = 0.6        # frequency scale of the features driving the detail amplitudes
#: mm: the detail displacement of the manifold regime (the first eigenfunction's standard deviation)
MANIFOLD_DETAIL_SCALE = 0.55
_LINEAR_SHARE = 0.5        # share of the coefficients' variance from the linear part of the map
#: part-wise changes of the manifold regime: name -> amplitude (rad, or mm for the lips)
PART_AMPLITUDES = {"nose_bend": 0.35, "nose_tip": 0.35, "jaw_widen": 0.18, "chin_forward": 0.25,
                   "lip_thickness": 2.5}


def smoothstep(x: np.ndarray) -> np.ndarray:
    """3x^2 - 2x^3 on x clipped to [0, 1]."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def rotate_about(verts: np.ndarray, hinge: np.ndarray, axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotate every vertex (V, 3) about the line (hinge, unit axis) by its own angle (V,) rad."""
    p = verts - hinge
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    return hinge + p * c + np.cross(axis, p) * s + axis * (p @ axis)[:, None] * (1.0 - c)


# ------------------------------------------------------------------------------------------------
# detailed
class DetailField:
    """The detail displacement of the ``detailed`` regime (see the module doc).

    Args:
        template: (V, 3) float, the generic neutral.
        faces: (F, 3) int.
        modes: K, the eigenfunctions used (the constant one excluded).
        power: p of the spectrum.
        scale: s, mm.
    """

    def __init__(self, template: np.ndarray, faces: np.ndarray, modes: int = DETAIL_MODES,
                 power: float = DETAIL_POWER, scale: float = DETAIL_SCALE):
        import scipy.linalg as sla

        from facefactor.geometry.decimation import decimate, sampling_matrices
        from facefactor.geometry.laplacian import cotangent_laplacian, mass_matrix

        key = (hashlib.sha1(np.ascontiguousarray(template, np.float64).tobytes()
                            + np.ascontiguousarray(faces, np.int64).tobytes()).hexdigest(), modes)
        if key not in _BASIS_CACHE:
            # The low eigenfunctions are smooth: solved densely on a decimated template
            # (_DETAIL_COARSE vertices, a subset of the template's) and interpolated back with the
            # barycentric up-sampling matrix; seconds instead of a minute of shift-invert Lanczos.
            cv, cf = decimate(template, faces, _DETAIL_COARSE)
            _down, up = sampling_matrices(template, faces, cv, cf)
            L = cotangent_laplacian(cv, cf, nonnegative=True).toarray()
            M = mass_matrix(cv, cf).diagonal()
            lam, phi = sla.eigh(L, np.diag(M), subset_by_index=[0, modes])
            _BASIS_CACHE[key] = (lam[1:], np.asarray(up @ phi[:, 1:]))
        lam, phi = _BASIS_CACHE[key]
        phi = phi.copy()
        phi /= np.sqrt((phi ** 2).mean(axis=0))
        flip = phi[np.abs(phi).argmax(axis=0), np.arange(modes)] < 0
        phi[:, flip] *= -1.0
        self.faces = np.asarray(faces)
        self.eigenvalues = lam
        self.basis = phi                                    # (V, K), unit RMS columns
        self.sigma = scale * (lam / lam[0]) ** (-power / 2.0)  # (K,) mm

    @property
    def num_params(self) -> int:
        return self.basis.shape[1]

    def draw(self, rng: np.random.Generator) -> np.ndarray:
        return rng.standard_normal(self.num_params) * self.sigma

    def displace(self, neutral: np.ndarray, amplitudes: np.ndarray) -> np.ndarray:
        from facefactor.geometry.deformation import vertex_normals

        normals = vertex_normals(neutral, self.faces)
        return neutral + (self.basis @ amplitudes)[:, None] * normals


# ------------------------------------------------------------------------------------------------
# manifold
@dataclass
class _Parts:
    nose: np.ndarray          # (V,) lateral falloff about the nose axis
    bend: np.ndarray          # (V,) 0 at the bridge .. 1 at the tip
    tip: np.ndarray           # (V,) 0 at mid-nose .. 1 at the tip
    jaw_left: np.ndarray      # (V,) lower face, left side (x > 0)
    jaw_right: np.ndarray
    chin: np.ndarray          # (V,) 0 at the lower lip .. 1 at the chin
    lips: np.ndarray          # (V,)


class ManifoldMap:
    """Traits z (k,) -> ICT coefficients (100,) and part-wise shape changes (module doc).

    The coefficient map is ``c = sigma^-1 (A z + B sin(Omega z + phi))``: a linear part and
    ``_FEATURES`` random Fourier features (Omega ~ N(0, _FREQ^2)), mixed by fixed Gaussian matrices
    and standardised so every coefficient has unit variance over z ~ N(0, I) (estimated once on
    4,096 fixed draws); a smooth map whose image is a curved k-dimensional manifold.
    """

    def __init__(self, template: np.ndarray, faces: np.ndarray, landmarks: np.ndarray, traits: int = 12,
                 num_coeffs: int = 100, detail: DetailField | None = None):
        from facefactor.data.synth import jaw_rig

        rng = np.random.default_rng(np.random.SeedSequence([_MAP_SEED, traits]))
        k = traits
        self.traits = k
        self.A = rng.standard_normal((num_coeffs, k))
        self.omega = rng.standard_normal((_FEATURES, k)) * _FREQ
        self.phase = rng.uniform(0.0, 2.0 * np.pi, _FEATURES)
        self.B = rng.standard_normal((num_coeffs, _FEATURES))
        self.U = rng.standard_normal((len(PART_AMPLITUDES), k))
        self.U /= np.linalg.norm(self.U, axis=1, keepdims=True)
        self.detail = detail or DetailField(template, faces)
        K = self.detail.num_params
        self.omega2 = rng.standard_normal((_FEATURES, k)) * _DETAIL_FREQ
        self.phase2 = rng.uniform(0.0, 2.0 * np.pi, _FEATURES)
        self.C = rng.standard_normal((K, _FEATURES))
        z = rng.standard_normal((4096, k))
        b = self._raw_detail(z)
        self.C *= (self.detail.sigma / self.detail.sigma[0] * MANIFOLD_DETAIL_SCALE / b.std(0))[:, None]
        self.detail_mean = self._raw_detail(z).mean(0)
        lin, feat = z @ self.A.T, np.sin(z @ self.omega.T + self.phase) @ self.B.T
        lin_sd, feat_sd = lin.std(0), feat.std(0)
        self.A *= (np.sqrt(_LINEAR_SHARE) / lin_sd)[:, None]
        self.B *= (np.sqrt(1.0 - _LINEAR_SHARE) / feat_sd)[:, None]
        c = self._raw(z)
        self.mean = c.mean(0)
        self.sd = c.std(0)
        self.landmarks = np.asarray(landmarks)
        self.faces = np.asarray(faces)
        self.parts = self._part_weights(np.asarray(template, np.float64), jaw_rig(template, faces, landmarks).weights)

    def _raw(self, z: np.ndarray) -> np.ndarray:
        return z @ self.A.T + np.sin(z @ self.omega.T + self.phase) @ self.B.T

    def _raw_detail(self, z: np.ndarray) -> np.ndarray:
        return np.sin(z @ self.omega2.T + self.phase2) @ self.C.T

    def detail_amplitudes(self, z: np.ndarray) -> np.ndarray:
        """(K,) amplitudes of the detail eigenfunctions at traits ``z`` (k,)."""
        return self._raw_detail(np.atleast_2d(z))[0] - self.detail_mean

    def coefficients(self, z: np.ndarray) -> np.ndarray:
        return (self._raw(np.atleast_2d(z)) - self.mean) / self.sd

    def part_params(self, z: np.ndarray) -> dict[str, float]:
        t = np.tanh(self.U @ np.asarray(z) / np.sqrt(self.traits) * 1.5)
        return {name: float(a * t[i]) for i, (name, a) in enumerate(PART_AMPLITUDES.items())}

    def _part_weights(self, t: np.ndarray, jaw: np.ndarray) -> _Parts:
        lm = t[self.landmarks]
        bridge, tip = lm[27], lm[30]
        axis = tip - bridge
        length = np.linalg.norm(axis)
        axis /= length
        half_width = 0.5 * np.linalg.norm(lm[35] - lm[31])
        rel = t - bridge
        s = rel @ axis / length
        radial = np.linalg.norm(rel - np.outer(np.clip(s, 0, 1) * length, axis), axis=1)
        nose = np.exp(-(radial / (1.2 * half_width)) ** 2)
        bend = smoothstep(s)
        tipw = smoothstep((s - 0.4) / 0.6)
        mid_x = lm[27, 0]
        width = abs(lm[16, 0] - lm[0, 0])
        side = smoothstep((np.abs(t[:, 0] - mid_x)) / (0.3 * width))
        left = jaw * side * (t[:, 0] > mid_x)
        right = jaw * side * (t[:, 0] <= mid_x)
        down = lm[57] - lm[8]
        ds = np.linalg.norm(down)
        chin = jaw * smoothstep(((t - lm[57]) @ (-down / ds)) / ds)
        d_lip = np.min(np.linalg.norm(t[:, None, :] - lm[None, 48:68], axis=2), axis=1)
        lips = np.exp(-(d_lip / 5.0) ** 2)
        return _Parts(nose, bend, tipw, left, right, chin, lips)

    def deform(self, neutral: np.ndarray, z: np.ndarray) -> np.ndarray:
        """The part-wise changes of traits ``z`` applied to a linear neutral (V, 3)."""
        from facefactor.geometry.deformation import vertex_normals

        p, w = self.part_params(z), self.parts
        lm = neutral[self.landmarks]
        lateral = lm[16] - lm[0]
        lateral /= np.linalg.norm(lateral)
        up = lm[27] - lm[8]
        forward = np.cross(lateral, up)
        forward /= np.linalg.norm(forward)
        vertical = np.cross(forward, lateral)
        neutral = self.detail.displace(neutral, self.detail_amplitudes(z))
        normals = vertex_normals(neutral, self.faces)
        v = neutral + (p["lip_thickness"] * w.lips)[:, None] * normals
        v = rotate_about(v, lm[27], lateral, p["nose_bend"] * w.nose * w.bend)
        v = rotate_about(v, 0.5 * (lm[27] + lm[30]), vertical, p["nose_tip"] * w.nose * w.tip)
        v = rotate_about(v, lm[16], forward, -p["jaw_widen"] * w.jaw_left)
        v = rotate_about(v, lm[0], forward, p["jaw_widen"] * w.jaw_right)
        v = rotate_about(v, lm[57], lateral, -p["chin_forward"] * w.chin)
        return v


# ------------------------------------------------------------------------------------------------
# corrective expressions
_CORRECTIVE_SEED = 20190418
CORRECTIVE_GAIN = 0.8
#: jaw opening of the corrective regime, times the calibrated angle of the standard one
CORRECTIVE_JAW = 1.5


class Correctives:
    """Combination shapes of the ``corrective`` expression regime.

    FACS rigs add a corrective shape for each pair of action units whose combination the sum of
    their shapes gets wrong. Here the corrective of shapes i and j is a bulge along the generic
    neutral's normal n where both move the surface,
    ``C_ij(v) = g_ij sqrt(|d_i(v)| |d_j(v)|) n(v)``, with d the ICT shapes (jawOpen's own shape for
    the jaw) and fixed gains ``g_ij = CORRECTIVE_GAIN * u_ij * (+-1)``, u_ij ~ U(0.5, 1) (a constant
    seed); a sample with effective weights w gets ``sum_{i<j} w_i w_j C_ij``: zero unless two shapes
    are active together, so expressions are not additive.
    """

    def __init__(self, template: np.ndarray, faces: np.ndarray, expression_modes: np.ndarray):
        from facefactor.geometry.deformation import vertex_normals

        S = expression_modes.shape[0]
        self.root = np.sqrt(np.linalg.norm(expression_modes, axis=2))   # (S, V)
        self.normals = vertex_normals(template, faces)
        rng = np.random.default_rng(np.random.SeedSequence([_CORRECTIVE_SEED, S]))
        g = rng.uniform(0.5, 1.0, (S, S)) * rng.choice([-1.0, 1.0], (S, S)) * CORRECTIVE_GAIN
        self.gain = np.triu(g, 1) + np.triu(g, 1).T

    def offsets(self, weights: np.ndarray) -> np.ndarray:
        """(K, V, 3) corrective offsets of weight rows (K, S)."""
        weights = np.atleast_2d(weights)
        out = np.zeros((weights.shape[0], self.root.shape[1]))
        for r, w in enumerate(weights):
            active = np.flatnonzero(w)
            for a, i in enumerate(active):
                for j in active[a + 1:]:
                    out[r] += (w[i] * w[j] * self.gain[i, j]) * (self.root[i] * self.root[j])
        return out[:, :, None] * self.normals[None]


def non_additive_part(pose: Any, rig: Any, combos: list[np.ndarray]) -> float:
    """Mean over vertices and combinations of |f(w) - n - sum_s (f(w_s e_s) - n)| (mm).

    Args:
        pose: (rig, weights (K, S)) -> faces (K, V, 3), the generator's posing of one identity.
        rig: that identity's rig (with its ``"neutral"``).
        combos: weight vectors (S,) with at least two active shapes.
    """
    if not combos:
        return float("nan")
    neutral = rig["neutral"]
    errs = []
    for w in combos:
        active = np.flatnonzero(w)
        singles = np.zeros((len(active), w.size))
        singles[np.arange(len(active)), active] = w[active]
        full = pose(rig, w[None])[0]
        parts = pose(rig, singles) - neutral
        errs.append(np.linalg.norm(full - neutral - parts.sum(0), axis=1).mean())
    return float(np.mean(errs))


# ------------------------------------------------------------------------------------------------
def identity_floor(neutral_of: Any, draw: Any, *, train: int = 140, test: int = 100, dims: int = 50,
                   seed: int = 0) -> dict[str, float]:
    """The error a ``dims``-dimensional linear identity model leaves on held-out neutrals.

    PCA (mean + ``dims`` components) of ``train`` training neutrals; every held-out neutral is
    projected onto it (the least-squares fit, the best any code of that linear model can do).

    Args:
        neutral_of: params -> (V, 3) neutral.
        draw: numpy Generator -> params of one identity.
        train, test: identities; drawn from ``SeedSequence([seed, 0, i])`` and
            ``SeedSequence([seed, 1, 100000 + i])`` (the generator's training and test streams).
        dims: components of the linear model.

    Returns:
        {"mean_mm", "median_mm", "train_mm"}: per-vertex Euclidean error averaged over vertices,
        then over identities (mean and median of the held-out ones; the training fit).
    """
    def faces_of(role: int, idx: range) -> np.ndarray:
        return np.stack([neutral_of(draw(np.random.default_rng(np.random.SeedSequence([seed, role, i]))))
                         .ravel() for i in idx])

    X = faces_of(0, range(train))
    Y = faces_of(1, range(100000, 100000 + test))
    mean = X.mean(0)
    Xc = X - mean
    # principal directions from the (train x train) Gram matrix: cheap for few, long rows
    lam, U = np.linalg.eigh(Xc @ Xc.T)
    keep = np.argsort(lam)[::-1][:dims]
    keep = keep[lam[keep] > lam.max() * 1e-12]
    basis = (U[:, keep].T @ Xc) / np.sqrt(lam[keep])[:, None]

    def err(Z: np.ndarray) -> np.ndarray:
        R = (Z - mean) - ((Z - mean) @ basis.T) @ basis
        return np.linalg.norm(R.reshape(len(Z), -1, 3), axis=2).mean(1)

    e = err(Y)
    return {"mean_mm": float(e.mean()), "median_mm": float(np.median(e)), "train_mm": float(err(X).mean())}
