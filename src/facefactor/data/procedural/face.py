"""The procedural face: :class:`ProceduralFace` (identity sampling, neutrals, expressions, eyes)."""

from __future__ import annotations

import math

import numpy as np

from facefactor.data.procedural._common import (_as_generator, _CHUNK, _CORNEA_H, _CORNEA_SIGMA, _EXP,
                                                EXPRESSION_NAMES, _Eye, _EYE_AX, _EYE_AYZ, _Feats,
                                                _GAZE_PITCH, _GAZE_YAW, _LID_CLEAR, _LID_SOFT, _MAX_WEIGHT,
                                                NAMED_IDENTITY_PARAMETERS, REGION_NAMES, _SECTION, _softclamp)
from facefactor.data.procedural.landmarks import _Landmarks
from facefactor.data.procedural.rig import _Rig
from facefactor.data.procedural.topology import _Topology

__all__ = ["ProceduralFace"]


class ProceduralFace(_Topology, _Landmarks, _Rig):
    """A parametric face mask with identity parameters, 53 ARKit-named expressions, landmarks and
    part labels, built from formulas in this package (no third-party data). See the package
    docstring for the construction and every number.

    Args:
        resolution: grid columns (made odd so there is a midline column); rows are
            ``round(1.1 * resolution)``. 48 gives 2,954 vertices and 5,592 triangles.
        seed: seeds the random smooth fields of the identity model (the population).
        n_random: number of random-field identity coefficients.

    Attributes:
        template: (V, 3) float64 neutral of the mean identity (all coefficients 0), mm.
        faces: (F, 3) int64 triangles, counter-clockwise seen from the front.
        landmarks: (68,) int64 vertex indices, Multi-PIE 68-point order.
        regions: (V,) int16 part labels indexing ``region_names``.
        region_names: ("rest", "nose", "eyes", "mouth").
        identity_names: names of the identity coefficients (named ones then random fields).
        expression_names: the 53 ICT / ARKit expression names.
        mirror_index: (V,) int64, the vertex mirrored across the midline (x -> -x).
        jaw_weights: (V,) float64 skinning weights of the jaw rotation (0 upper face, 1 chin).
        n_surface: number of face-surface vertices (the eyeball vertices follow them).

    Raises:
        TypeError: ``resolution`` or ``seed`` not an int.
        ValueError: ``resolution`` outside 24..400, a negative ``seed`` or ``n_random`` outside
            0..200.
    """

    def __init__(self, resolution: int = 48, seed: int = 0, n_random: int = 20):
        if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)):
            raise TypeError(f"resolution must be an int, got {type(resolution).__name__}")
        if not 24 <= int(resolution) <= 400:
            raise ValueError(f"resolution must be between 24 and 400, got {resolution}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
            raise TypeError(f"seed must be an int, got {type(seed).__name__}")
        if seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        if isinstance(n_random, bool) or not isinstance(n_random, (int, np.integer)) \
                or not 0 <= int(n_random) <= 200:
            raise ValueError(f"n_random must be an int between 0 and 200, got {n_random!r}")
        self.resolution = int(resolution)
        self.seed = int(seed)
        self.n_random = int(n_random)
        self.region_names = REGION_NAMES
        self.expression_names = EXPRESSION_NAMES
        self.identity_names = NAMED_IDENTITY_PARAMETERS + tuple(
            f"random_{k:02d}" for k in range(self.n_random))
        self._build_topology()
        self._build_fields()
        self._build_landmarks()
        self._build_jaw_weights()
        self._build_lids()
        self._build_expression_terms()
        zero = np.zeros((1, self.n_identity))
        surf, eyes = self._neutral_surface(zero)
        self.template = np.ascontiguousarray(self._assemble(surf, eyes, self._zero_gaze(1))[0])
        lm = self.template[self.landmarks]
        self._wm0 = float(np.linalg.norm(lm[54] - lm[48]))
        self._build_regions()

    @property
    def n_identity(self) -> int:
        """Number of identity coefficients."""
        return len(self.identity_names)

    @property
    def n_expression(self) -> int:
        """Number of expressions."""
        return len(self.expression_names)

    @property
    def n_vertices(self) -> int:
        """Number of vertices V."""
        return self.n_surface + 2 * self._n_cap

    def sample_identity(self, n: int, rng) -> np.ndarray:
        """Draw identity coefficients from N(0, 1).

        Args:
            n: number of identities.
            rng: numpy Generator or int seed.

        Returns:
            (n, n_identity) float64.
        """
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise ValueError(f"n must be a non-negative int, got {n!r}")
        return _as_generator(rng).standard_normal((int(n), self.n_identity))

    def _check_identity(self, identity) -> tuple[np.ndarray, bool]:
        p = np.asarray(identity, dtype=np.float64)
        batched = p.ndim == 2
        if p.ndim == 1:
            p = p[None]
        if p.ndim != 2 or p.shape[1] != self.n_identity:
            raise ValueError(f"expected identity of shape ({self.n_identity},) or "
                             f"(B, {self.n_identity}), got {np.shape(identity)}")
        if not np.all(np.isfinite(p)):
            raise ValueError("identity coefficients contain NaN or inf")
        return p, batched

    def _check_weights(self, weights) -> tuple[np.ndarray, bool]:
        w = np.asarray(weights, dtype=np.float64)
        batched = w.ndim == 2
        if w.ndim == 1:
            w = w[None]
        if w.ndim != 2 or w.shape[1] != self.n_expression:
            raise ValueError(f"expected expression weights of shape ({self.n_expression},) or "
                             f"(B, {self.n_expression}), got {np.shape(weights)}")
        if not np.all(np.isfinite(w)):
            raise ValueError("expression weights contain NaN or inf")
        if w.size and (w.min() < 0.0 or w.max() > _MAX_WEIGHT):
            bad = np.argwhere((w < 0) | (w > _MAX_WEIGHT))[0]
            raise ValueError(f"expression weights must lie in [0, {_MAX_WEIGHT}] (1 is the full "
                             f"expression), got {w[bad[0], bad[1]]:g} for "
                             f"{self.expression_names[bad[1]]} (sample {bad[0]})")
        return w, batched

    def _neutral_surface(self, p: np.ndarray):
        """(B, n_surface, 3) neutral surfaces with lids resting on the eyeballs, and eye frames."""
        u = self._u[None] + p @ self._duT
        v = self._v[None] + p @ self._dvT
        h = self._h0[None] + p @ self._dhT
        # Wrap: arc length u along the base cross-section (scaled by the vertex's radius), depth h
        # along its normal (sin theta, 0, cos theta).
        radius = self._radius
        a = u * (1.0 / radius)
        sign = np.sign(a)
        a = np.abs(a)
        bx = np.interp(a, _SECTION[0], _SECTION[1]) * sign
        bz = np.interp(a, _SECTION[0], _SECTION[2])
        sn = np.interp(a, _SECTION[0], _SECTION[3]) * sign
        cs = np.interp(a, _SECTION[0], _SECTION[4])
        surf = np.stack([radius * bx + h * sn, v, radius * bz + h * cs], axis=-1)
        eyes = {}
        lm = self.landmarks
        for name, inner, outer in (("eye_R", 39, 36), ("eye_L", 42, 45)):
            pi, po = surf[:, lm[inner]], surf[:, lm[outer]]
            width = np.linalg.norm(po - pi, axis=1)
            lat = (po - pi) / width[:, None]
            up = np.array([0.0, 1.0, 0.0]) - lat[:, 1:2] * lat
            up /= np.linalg.norm(up, axis=1, keepdims=True)
            fwd = np.cross(lat, up)
            fwd *= np.sign(fwd[:, 2:3])
            ax, ayz = _EYE_AX * width, _EYE_AYZ * width
            rho_c = 1.0 + (_LID_CLEAR[1] + 2 * _LID_SOFT[1]) / ayz
            depth = ayz * np.sqrt(rho_c ** 2 - (0.5 * width / ax) ** 2)
            center = (pi + po) / 2.0 - depth[:, None] * fwd
            eye = _Eye(center, lat, up, fwd, ax, ayz, width)
            eyes[name] = eye
            surf = self._clamp_eye(surf, eye, self._lids[name]["support"], neutral=True)
        return surf, eyes

    @staticmethod
    def _local(points, eye: _Eye):
        d = points - eye.center[:, None, :]
        return (np.einsum("bsc,bc->bs", d, eye.lat), np.einsum("bsc,bc->bs", d, eye.up),
                np.einsum("bsc,bc->bs", d, eye.fwd))

    @staticmethod
    def _lid_profile(xi, eye: _Eye):
        """Clearance and clamp softness (mm) at lateral offsets ``xi`` (B, S) from the centre."""
        t = np.clip(1.0 - (2.0 * xi / eye.width[:, None]) ** 2, 0.0, 1.0)
        clear = _LID_CLEAR[1] + (_LID_CLEAR[0] - _LID_CLEAR[1]) * t
        soft = _LID_SOFT[1] + (_LID_SOFT[0] - _LID_SOFT[1]) * t
        return clear, soft

    def _clamp_eye(self, surf, eye: _Eye, support, neutral: bool):
        """Push surface vertices out of the eyeball's shell (see the module docstring).

        The ellipsoidal radius rho of a vertex is kept above ``1 + clear / ayz`` with a C1 blend
        of half-width ``soft / ayz``; the neutral keeps it above ``1 + (clear + soft) / ayz``, so
        the expression clamp leaves a neutral face untouched.
        """
        pts = surf[:, support]
        xi, eta, zeta = self._local(pts, eye)
        rho = np.sqrt((xi / eye.ax[:, None]) ** 2 + (eta / eye.ayz[:, None]) ** 2
                      + (zeta / eye.ayz[:, None]) ** 2)
        clear, soft = self._lid_profile(xi, eye)
        a = 1.0 + (clear + (soft if neutral else 0.0)) / eye.ayz[:, None]
        k = soft / eye.ayz[:, None]
        # The expression clamp starts 1e-9 below the neutral's bound so that it leaves a neutral
        # face bit for bit unchanged (its rho, recomputed, can be off by rounding).
        inside = rho < (a + k if neutral else a + k - 1e-9)
        if not inside.any():
            return surf
        new_rho = _softclamp(rho, a, k)
        # In front of the centre move along the eye's forward axis (the outline of the opening
        # seen from the front stays); behind it (never the case for skin) radially.
        q2 = (xi / eye.ax[:, None]) ** 2 + (eta / eye.ayz[:, None]) ** 2
        zeta_new = eye.ayz[:, None] * np.sqrt(np.clip(new_rho ** 2 - q2, 0.0, None))
        forward = (zeta >= 0) & (q2 < new_rho ** 2)
        d_fwd = np.where(inside & forward, zeta_new - zeta, 0.0)
        scale = np.where(inside & ~forward, new_rho / np.maximum(rho, 1e-12), 1.0)
        moved = (eye.center[:, None, :] + (pts - eye.center[:, None, :]) * scale[..., None]
                 + d_fwd[..., None] * eye.fwd[:, None, :])
        out = surf.copy()
        out[:, support] = np.where(inside[..., None], moved, pts)
        return out

    def _zero_gaze(self, b: int):
        return {"eye_R": np.zeros((b, 2)), "eye_L": np.zeros((b, 2))}

    def _eyeballs(self, eye: _Eye, gaze: np.ndarray) -> np.ndarray:
        """(B, n_cap, 3) eyeball cap with the cornea bulging in the gaze direction (yaw, pitch)."""
        th, ps = self._cap_theta, self._cap_psi
        loc = np.stack([np.sin(th) * np.cos(ps), np.sin(th) * np.sin(ps), np.cos(th)], axis=1)
        off = (eye.ax[:, None, None] * loc[None, :, 0:1] * eye.lat[:, None, :]
               + eye.ayz[:, None, None] * loc[None, :, 1:2] * eye.up[:, None, :]
               + eye.ayz[:, None, None] * loc[None, :, 2:3] * eye.fwd[:, None, :])
        yaw, pitch = gaze[:, 0], gaze[:, 1]
        g = np.stack([np.sin(yaw) * np.cos(pitch), np.sin(pitch), np.cos(yaw) * np.cos(pitch)],
                     axis=1)
        # Behind the equator the cap flares out (hidden behind the skin) so that nothing is seen
        # through the lid corners but the eyeball.
        flare = 1.0 + 0.5 * (np.clip(th - np.pi / 2, 0.0, None) / np.radians(25.0)) ** 2
        off = off * flare[None, :, None]
        dirs = off / np.linalg.norm(off, axis=-1, keepdims=True)
        cosang = np.einsum("bsc,bc->bs", dirs, g)
        bump = (_CORNEA_H / eye.ayz)[:, None] * np.exp(-(1.0 - cosang) / _CORNEA_SIGMA ** 2)
        return eye.center[:, None, :] + off * (1.0 + bump)[..., None]

    def _assemble(self, surf, eyes, gaze) -> np.ndarray:
        return np.concatenate([surf, self._eyeballs(eyes["eye_R"], gaze["eye_R"]),
                               self._eyeballs(eyes["eye_L"], gaze["eye_L"])], axis=1)

    def neutral(self, identity) -> np.ndarray:
        """Neutral faces of identities.

        Args:
            identity: (n_identity,) or (B, n_identity) float coefficients (N(0, 1) prior).

        Returns:
            (V, 3) or (B, V, 3) float64 vertices (mm).

        Raises:
            ValueError: wrong shape or non-finite coefficients.
        """
        p, batched = self._check_identity(identity)
        out = np.empty((len(p), self.n_vertices, 3))
        for s0 in range(0, len(p), _CHUNK):
            pc = p[s0:s0 + _CHUNK]
            surf, eyes = self._neutral_surface(pc)
            out[s0:s0 + _CHUNK] = self._assemble(surf, eyes, self._zero_gaze(len(pc)))
        return out if batched else out[0]

    def _normals(self, surf, layout: str = "bn") -> np.ndarray:
        """Unit area-weighted vertex normals of the face surface: (B, n, 3), or (n, B, 3) for
        ``layout="nb"``."""
        f = self._surf_faces
        comp = [np.ascontiguousarray(surf[..., c].T) for c in range(3)]        # 3 x (n, B)
        e1 = [x[f[:, 1]] - x[f[:, 0]] for x in comp]                           # 3 x (F, B)
        e2 = [x[f[:, 2]] - x[f[:, 0]] for x in comp]
        fn = (e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2],
              e1[0] * e2[1] - e1[1] * e2[0])
        vn = [self._vf @ c for c in fn]                                        # 3 x (n, B)
        inv = 1.0 / np.maximum(np.sqrt(vn[0] ** 2 + vn[1] ** 2 + vn[2] ** 2), 1e-12)
        out = np.stack([c * inv for c in vn], axis=-1)                         # (n, B, 3)
        return out if layout == "nb" else out.transpose(1, 0, 2)

    def _features(self, surf, eyes) -> _Feats:
        lm = surf[:, self.landmarks]
        F = _Feats()
        F.Wm = np.linalg.norm(lm[:, 54] - lm[:, 48], axis=1)
        F.Fw = np.linalg.norm(lm[:, 16] - lm[:, 0], axis=1)
        F.Ln = lm[:, 27, 1] - lm[:, 33, 1]
        F.We = np.stack([eyes["eye_R"].width, eyes["eye_L"].width], axis=1)
        F.Dbe = np.stack([lm[:, 19, 1] - lm[:, 37, 1], lm[:, 24, 1] - lm[:, 44, 1]], axis=1)
        F.mouth_center = (lm[:, 48] + lm[:, 54] + lm[:, 51] + lm[:, 57]) / 4.0
        F.lip_center = (lm[:, 62] + lm[:, 66]) / 2.0
        F.lip_side = np.stack([(lm[:, 60] + lm[:, 62]) / 2.0, (lm[:, 64] + lm[:, 62]) / 2.0],
                              axis=1)
        span = np.linalg.norm(lm[:, 15] - lm[:, 1], axis=1)
        F.hinge_axis = (lm[:, 16] - lm[:, 0]) / F.Fw[:, None]
        F.hinge = (lm[:, 1] + lm[:, 15]) / 2.0 + np.stack(
            [np.zeros_like(span), -0.05 * span, -0.28 * span], axis=1)
        return F

    def face(self, identity, expression_weights) -> np.ndarray:
        """Expressive faces: identities with weighted expressions applied.

        Args:
            identity: (n_identity,) or (B, n_identity) coefficients.
            expression_weights: (n_expression,) or (B, n_expression) weights, 0 = none,
                1 = the full expression (values up to 1.5 are accepted as extrapolation).
                A single identity or weight vector is broadcast against a batch of the other.

        Returns:
            (V, 3) if both inputs are single, else (B, V, 3) float64 vertices (mm). All
            weights 0 give ``neutral(identity)`` exactly.

        Raises:
            ValueError: wrong shapes, mismatched batch sizes, non-finite values, weights
                outside [0, 1.5].
        """
        p, bp = self._check_identity(identity)
        w, bw = self._check_weights(expression_weights)
        if len(p) != len(w):
            if len(p) == 1:
                p = np.repeat(p, len(w), axis=0)
            elif len(w) == 1:
                w = np.repeat(w, len(p), axis=0)
            else:
                raise ValueError(f"identity batch {len(p)} and expression batch {len(w)} differ")
        out = np.empty((len(p), self.n_vertices, 3))
        for s0 in range(0, len(p), _CHUNK):
            out[s0:s0 + _CHUNK] = self._face_chunk(p[s0:s0 + _CHUNK], w[s0:s0 + _CHUNK])
        return out if (bp or bw) else out[0]

    def _face_chunk(self, p, w) -> np.ndarray:
        surf0, eyes = self._neutral_surface(p)
        if not w.any():
            return self._assemble(surf0, eyes, self._zero_gaze(len(p)))
        F = self._features(surf0, eyes)
        surf = surf0 + self._displacements(surf0, F, w)
        surf = self._rotations(surf, F, w)
        for name, sfx in (("eye_R", "_R"), ("eye_L", "_L")):
            surf = self._eyelids(surf, eyes[name], self._lids[name], w, sfx)
            surf = self._clamp_eye(surf, eyes[name], self._lids[name]["support"], neutral=False)
        return self._assemble(surf, eyes, self._gaze(w))

    @staticmethod
    def _gaze(w) -> dict[str, np.ndarray]:
        """(yaw, pitch) of each eye's gaze in rad, (B, 2), from the eyeLook* weights."""
        gaze = {}
        for name, sfx, sgn in (("eye_R", "_R", -1.0), ("eye_L", "_L", 1.0)):
            yaw = _GAZE_YAW * sgn * (w[:, _EXP["eyeLookOut" + sfx]] - w[:, _EXP["eyeLookIn" + sfx]])
            pitch = _GAZE_PITCH * (w[:, _EXP["eyeLookUp" + sfx]] - w[:, _EXP["eyeLookDown" + sfx]])
            gaze[name] = np.stack([yaw, pitch], axis=1)
        return gaze

    def vertex_colors(self, identity=None, expression_weights=None) -> np.ndarray:
        """Display colours: skin, white eyeballs with a dark iris and pupil where the eye looks.

        Args:
            identity: (n_identity,) coefficients (default the mean identity).
            expression_weights: (n_expression,) weights (default none); only the eyeLook*
                weights matter (they turn the iris).

        Returns:
            (V, 3) float64 RGB in [0, 1], for :func:`facefactor.viz.render_mesh`.
        """
        p, _ = self._check_identity(np.zeros(self.n_identity) if identity is None else identity)
        w, _ = self._check_weights(np.zeros(self.n_expression) if expression_weights is None
                                   else expression_weights)
        if len(p) != 1 or len(w) != 1:
            raise ValueError("vertex_colors takes one identity and one weight vector")
        _, eyes = self._neutral_surface(p)
        gaze = self._gaze(w)
        colors = np.empty((self.n_vertices, 3))
        colors[: self.n_surface] = (0.85, 0.72, 0.62)
        th, ps = self._cap_theta, self._cap_psi
        loc = np.stack([np.sin(th) * np.cos(ps), np.sin(th) * np.sin(ps), np.cos(th)], axis=1)
        for k, name in enumerate(("eye_R", "eye_L")):
            eye = eyes[name]
            d = (eye.ax[0] * loc[:, 0:1] * eye.lat[0] + eye.ayz[0] * loc[:, 1:2] * eye.up[0]
                 + eye.ayz[0] * loc[:, 2:3] * eye.fwd[0])
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            yaw, pitch = gaze[name][0]
            g = np.array([math.sin(yaw) * math.cos(pitch), math.sin(pitch),
                          math.cos(yaw) * math.cos(pitch)])
            ang = np.arccos(np.clip(d @ g, -1.0, 1.0))
            iris = np.clip((0.42 - ang) / 0.08, 0.0, 1.0)[:, None]
            pupil = np.clip((0.2 - ang) / 0.06, 0.0, 1.0)[:, None]
            c = (1 - iris) * np.array([0.93, 0.92, 0.88]) + iris * np.array([0.35, 0.24, 0.16])
            c = (1 - pupil) * c + pupil * np.array([0.06, 0.05, 0.05])
            off = self.n_surface + k * self._n_cap
            colors[off:off + self._n_cap] = c
        return colors
