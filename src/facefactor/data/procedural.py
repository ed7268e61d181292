"""A built-in procedural face: a parametric face mask with identities, 53 expressions, landmarks
and parts, written from formulas in this module (no third-party data).

:class:`ProceduralFace` makes a smooth open face surface (a front-facing mask, forehead to chin)
with eye openings filled by eyeballs, a mouth that opens, identity parameters and the 53
ARKit-style expressions of the ICT face model (same names, same order), so the dataset presets can
share one expression vocabulary between the ICT source and this one. Everything is vectorised over
a batch of identities; all weights 0 give the neutral exactly.

Units and axes: millimetres; +x to the subject's left (the viewer's right in a front view), +y
up, +z towards the viewer. x = 0 is the midline; the mask spans y in [-78, 75]; z = 0 is the base
surface at the midline (forehead / cheek level), so the nose tip's z is its projection.

Template (mean identity, ``resolution=48``): 2,954 vertices (2,632 on the face surface, 2 x 161
on the eyeballs), 5,592 triangles; 146 mm wide (x in [-72.9, 72.9]), 153 mm tall, z in
[-43.4, 31.4]; nose tip z = 31.4 at y = -4.4, nasion (0, 33.2, 2.4), subnasale (0, -15, 15.9),
chin (0, -74.8, 1.2); mouth 50.9 mm wide (landmarks 48-54; 45.7 between the inner corners),
eye openings 27.3 mm wide, pupil distance 64.3 mm, jaw-landmark span 141.9 mm.

Construction
------------
1. Grid. ``2 * (resolution // 2) + 1`` columns (49: a midline column) and
   ``round(1.1 * resolution)`` rows (53). Vertex (s, t) of the grid sits at height v and at arc
   length u = U(v) g(s) from the midline. Rows are uniform in three bands - chin to mouth
   (14 rows), mouth to eyes (24, 1.25x denser), eyes to forehead (14) - so one row lies exactly on
   the eye line v = 30 and one on the mouth line v = -33.5. U(v), the half arc width of the mask,
   is a monotone cubic (PCHIP) through (v, U) = (-78, 33), (-70, 44), (-55, 60), (-40, 73),
   (-20, 84), (0, 90), (20, 93), (40, 92), (60, 87), (75, 81). g(s) = (s + 0.6 s^3) / 1.6
   (denser in the middle) bent by a PCHIP through the nearest columns so that the eye corners lie
   at arc 19 and 48.5 on the eye row and the mouth corners at 21.5 on the mouth row. The bottom
   row's corners are lifted by 5 s^2 (1 - (v + 78) / 60)^2 mm to round the chin. Quads are split
   along the diagonal with the better worst triangle (quality 4 sqrt(3) area / sum of squared
   edges) on the left half and mirrored on the right, so the mesh is mirror-symmetric
   (``mirror_index``).
2. Openings. The eyes and the mouth are cuts in the grid: on the eye row between the corner
   columns and on the mouth row between the mouth corners, every vertex is duplicated (35
   duplicates); the triangles below use the duplicate (lower sheet: lower lid / lower lip), those
   above the original (upper sheet), the corners are shared. In the canonical plane the eye cuts
   are opened to an almond: the upper sheet moves up by 5.0 (1 - xi^2)^0.7 and the lower down by
   3.8 (1 - xi^2)^0.7 mm (xi = -1..1 corner to corner), the rows beside following with a Gaussian
   of 5 mm; the mouth cut is opened by 0.3 (1 - xi^2) mm (lips at rest, barely apart, as in the
   ICT neutral). Jaw opening rotates the lower sheet away: the mouth opens.
3. Depth h(u, v), mm along the normal of the base surface (Gaussians G(centre; sigma_u, sigma_v)
   in the (u, v) plane, mirrored for both sides where it applies):
   forehead slope -0.012 (v - 45)^2 above v = 45 and under-chin -0.02 (-62 - v)^2 below -62;
   brow ridge 3.0 along an arch v = 49 + 5 (1 - ((|u| - ue - 2) / 28)^2) (sigma 5 mm, fading
   21 mm from the eye centre ue = 33.75) and glabella 2.0 G((0, 47); 10, 6); eye sockets
   -7 G((ue, 30); 13, 10) and lid crease -1.5 G((ue, 39); 10, 2.5); nose ridge D(v)
   exp(-|u / W(v)|^2.4 / 1.2) with the profile D(v) and half width W(v) given at v = 38, 33, 20,
   8, 2, -1, -5, -9, -12.5, -15.5, -18 as D = 0, 2.5, 7.5, 16, 22.5, 24.5, 23, 18, 11, 3.5, 0 and
   W = 7, 7, 7.5, 8.5, 9, 9.5, 10.5, 11.5, 12, 12, 12 (PCHIP); alae 5.5 G((11.5, -9); 4.5, 4)
   with a -1.2 groove around them; muzzle (dental arch) 14 G((0, -28.5); 26, 22); lips: upper
   vermilion 2.6 and lower 3.8 mm bumps across each lip whose heights (8 and 9.5 mm) shrink towards
   the corners as sqrt(1 - (u / 23.5)^2), a 0.7 mm ridge on the upper lip border, a -1.6 mm groove
   along the contact line; philtrum -0.9, mentolabial sulcus -2.5 G((0, -48.5); 16, 4), chin boss
   6 G((0, -64); 15, 9), mouth corners -1.5; cheekbones 3.5 G((47, 10); 18, 13); temples
   -3 G((70, 45); 12, 14).
4. Wrap. The (u, v, h) sheet is wrapped onto a base surface whose horizontal cross-section is a
   planar curve of curvature (0.6 + 2.0 a^2) / R at arc length a R (flatter than a circle in front,
   turning back fast at the sides), R = 62 + 23 smoothstep((v + 78) / 80) mm (62 at the chin, 85
   above the mouth): x = R X(u / R) + h sin(theta), z = R Z(u / R) + h cos(theta), y = v, with the
   curve (X, Z) and its normal angle theta tabulated once (4,001 samples, linear interpolation).
5. Eyes. Each eyeball is an ellipsoid in a frame from the identity's own eye corners: lateral
   axis from the inner to the outer corner, up orthogonal to it, forward out of the face; semi-axes
   0.58 W (lateral) and 0.40 W (up, forward) for the corner distance W (28.4 mm: 16.5 and 11.4 mm),
   centre behind the corners' midpoint so that the corners lie on the lids' rest surface. Its mesh
   is a cap of 8 rings x 20 sectors + a centre vertex (rings from resolution / 6) out to 115
   degrees from the forward axis, flared outwards behind the equator (radius x (1 + 0.5 ((theta -
   90 deg) / 25 deg)^2)) so nothing but eyeball is seen through the lid corners, with a cornea:
   the radius grows by 1.3 mm exp(-(1 - cos angle) / 0.32^2) around the gaze direction. The lids
   rest on the eyeball: surface vertices within 30 mm of an eye centre are kept outside the
   ellipsoid's shell, ellipsoidal radius rho >= 1 + (clear + soft) / 0.40 W, by a C1 soft clamp
   (``r`` above ``a + soft``, ``a`` below ``a - soft``, quadratic between) that moves them along
   the forward axis; clear is 1.9 mm at the middle of the eye and 0.3 mm at the corners, soft 0.8
   and 0.25 mm (blended by 1 - (2 xi / W)^2).

Landmarks (Multi-PIE 68, indices on the template, fixed for all faces)
------------------------------------------------------------------------
Jaw 0-16: equally spaced by arc length along the ring of vertices one inside the boundary, from
the subject's right at eye height (v = 33) round the chin to the left. Brows 17-21 (outer to inner,
subject's right): nearest vertices to the eye centre + (26, 17), (17, 24), (6, 27), (-6, 26.5),
(-17, 23.5) mm (lateral arc, height); 22-26 mirrored. Nose: 30 the highest midline vertex within
|v| < 8 (the tip), 27 the midline vertex nearest v = 33, 28 / 29 at 1/3 and 2/3 from 27 to 30, 33
nearest v = -14.5, 31 / 32 nearest (-12, -11) / (-6, -13.5), 34 / 35 mirrored. Eyes: corners are
the cut's end vertices (36 outer, 39 inner of the right eye), 37 / 38 the upper-sheet vertices at
1/3 and 2/3 of the cut, 40 / 41 the lower-sheet ones; 42-47 mirrored in the Multi-PIE order. Mouth:
60 / 64 the ends of the mouth cut, 48 / 54 one column outside them, 49-53 and 55-59 the vertices
nearest the lip borders at (-16, +6.5), (-7, +9.5), (0, +9) and (-17, -6.5), (-8, -9.5), (0, -10) mm
from the mouth line (mirrored), 61-63 and 65-67 the upper / lower sheet vertices at u = -10, 0, 10.

Parts
-----
``regions`` (``region_names`` rest, nose, eyes, mouth): in the unwrapped template plane (u, v)
(arc lengths, i.e. distances along the surface), a vertex belongs to a part if it lies inside or
within a margin of the part's landmark polygon: nose 27-35-34-33-32-31 (margin 5 mm); eyes the
polygon of brow and lower lid 17-21, 39, 40, 41, 36 and its mirror (margin 5 mm; the eye part
includes the brows, like FLAME's eye region) plus all eyeball vertices; mouth the outer lip contour
48-59 (margin 6 mm). Where margins overlap, the part with the smallest signed distance minus margin
wins; the rest is "rest". At resolution 48: rest 1,888, nose 181, eyes 648, mouth 237 vertices.

Identity
--------
Coefficients are N(0, 1) (``sample_identity``); the neutral is linear in them in the unwrapped
plane (the wrap, the eye frames and the lid clamp make it nonlinear in 3D). Per unit coefficient
(G = Gaussian as above, s = column parameter in [-1, 1], ue = 33.75 eye centre, vm = -33.5):

    face_width      u += 0.05 u (0.35 + 0.65 s^2)            (5 % wider, mostly at the sides)
    face_height     v += 0.04 v
    jaw_width       u += 0.07 u s^2 smoothstep((vm + 20 - v) / 45)
    chin            h += 4 G((0, -64); 17, 10); v -= 2 smoothstep((vm - 8 - v) / 25)
    cheeks          h += 3 G((46, 5); 18, 15)
    brow_ridge      h += 2.5 x (brow ridge + glabella) / 3
    eye_spacing     u += 1.8 sign(u) G((ue, 30); 16, 13)     (pupil distance +3.6 mm)
    eye_size        (u, v) += 0.08 (offset from the eye centre) G((ue, 30); 15, 11)
    eye_height      v += 2.5 exp(-((v - 38) / 16)^2 / 2)
    nose_length     v -= 2.5 (nose tip, base and alae; the nasion stays)
    nose_width      u += 0.11 u G((0, -6); 20, 14)
    nose_projection h += 3 x (nose ridge) / 24.5 + 0.3 x alae   (tip +3 mm)
    nose_bridge     h += 2 exp(-(u / 7)^2 / 2) exp(-((v - 20) / 9)^2 / 2)
    mouth_width     u += 0.09 u G((0, vm); 30, 14)
    mouth_height    v += 2.5 G((0, vm); 40, 16)
    lip_thickness   v += 0.18 (v - vm) G((0, vm); 19.4, 10); h += 1.2 x lips / 3.8
    random_00..     h += 0.4 mm x field_k: ``n_random`` (20) smooth fields, orthonormalised (QR,
                    then unit RMS over the vertices) seeded combinations of the 24 cosine modes
                    cos(pi a (s + 1) / 2) cos(pi b (t + 1) / 2), 0 <= a, b <= 4, weighted
                    1 / (1 + a^2 + b^2), windowed by 0.15 + 0.85 (1 - s^2)(1 - t^2) so the
                    outline moves little; ``seed`` draws the combinations (the population).

Over 200 sampled identities the named part moves vertices by 3.3 mm RMS from the template and the
random part by 1.8 mm RMS; no triangle of a sampled neutral turns over.

Expressions
-----------
Weights are 0 (none) to 1 (full); up to 1.5 is accepted as extrapolation (lid closures and
mouthClose saturate at 1). ``face`` applies, in this order:

1. Displacement terms, each weight x amplitude x falloff. Falloffs are compact C2 bumps
   (1 - r^2 / 9)^4 (r in sigmas, 0 beyond 3 sigmas, within 0.04 of a Gaussian) placed on the
   template plane; amplitudes are sizes of the identity's own neutral: mouth width Wm (landmarks
   48-54), eye width We, brow-to-eye distance Dbe (19-37, 24-44), face width Fw (0-16), nose length
   Ln (27-33). Kinds: "world" (a vector), "tangent" (a vector projected on the identity's tangent
   plane: the brows slide over the forehead), "normal" (along the identity's vertex normal:
   puffs and bulges), "scale" (k (p - c): moves towards a centre c of the identity, e.g. pucker).
   Main amplitudes at weight 1 (the code table ``_build_expression_terms`` has all of them):
   browDown (-0.10 We medial, -0.22 Dbe) + forward bulge 0.05 Dbe; browInnerUp +0.28 Dbe;
   browOuterUp +0.26 Dbe; cheekPuff 0.065 Fw (9 mm) along the normal; cheekSquint +0.16 We up
   and 0.06 We out; mouthSmile corner (+-0.14, 0.15, -0.05) Wm and cheek 0.07 Wm out; mouthFrown
   (+-0.03, -0.13) Wm; mouthDimple (+-0.06, 0.01, -0.05) Wm; mouthStretch (+-0.13, -0.07, -0.03) Wm;
   mouthLowerDown -0.12 Wm, mouthUpperUp +0.11 Wm on one side of one lip; mouthPress squeezes
   the lips 35 % towards the lip line; mouthPucker pulls 40 % towards the mouth centre and 0.20 Wm
   forward; mouthFunnel 22 % inwards, 0.12 Wm forward, upper lip up 0.06 Wm and lower down 0.07 Wm;
   mouthRoll* rolls a lip in (0.05 Wm towards the line, 0.06-0.07 Wm back);
   mouthShrugUpper / Lower raise a lip / the chin;
   noseSneer raises the ala 0.12 Ln and the upper lip 0.07 Ln; jawForward 0.05 Fw forward;
   mouthClose squeezes the lips 12 %.
2. Rotations (angle-weighted skinning: each vertex is rotated by weight x skin x angle, so skinned
   parts move rigidly and intensity acts through sin / cos):
   jawOpen rotates the lower face about the identity's hinge, the axis through landmarks 0 -> 16,
   placed at mid(1, 15) + (0, -0.05 S, -0.28 S) with S = |lm15 - lm1| (behind the face, below the
   ear), by 0.28 rad (16 degrees) x Wm / Wm(template) (a wide mouth opens wider). Skin: harmonic
   interpolation on the template graph (uniform Laplacian) of 1 below v = -46.5 - 0.3 max(0,
   |u| - 28) and 0 above v = -24.5 + 0.4 max(0, |u| - 28), with the mouth cut's lower sheet fixed
   at 0.5 + 0.5 sqrt(1 - xi^2) and the upper at 0.5 - 0.5 sqrt(1 - xi^2), then a smoothstep (C1 at
   the constraints); mouthClose takes back 80 % of the lower lip's rotation (skin x
   G((0, vm); 30, 10)). jawLeft / jawRight rotate the same region (skin solved with the mouth cut
   sewn shut, so both lips follow) by +-0.11 rad about the vertical through the hinge;
   mouthLeft / mouthRight rotate the mouth region (skin G((0, vm - 3); 22, 14)) about a vertical
   axis 0.45 Fw behind the mouth centre, so the lips slide 0.2 Wm along the face.
3. Eyelids rotate about the eyeball's lateral axis (distances to it are kept, so lids glide over
   the eyeball): the upper lid (vertices above the cut, weight 1 at the margin falling smoothly to
   0 at 9 mm above) and the lower lid (7 mm) by fractions of each cut column's opening angle
   (measured on the current face): upper closure 0.78 eyeBlink + 0.08 eyeSquint + 0.32 eyeLookDown
   - 0.40 eyeWide - 0.20 eyeLookUp, lower 0.26 eyeBlink + 0.38 eyeSquint + 0.12 cheekSquint
   + 0.05 eyeLookUp - 0.05 eyeLookDown - 0.08 eyeWide; a total above 0.9 saturates softly at 1
   (the margins touching).
4. Gaze: eyeLookOut / In turn the cornea by 0.45 rad sideways, eyeLookUp / Down by 0.42 rad.
5. The lid clamp again with the clearance (not clearance + softness), which leaves a neutral face
   unchanged: nothing an expression does pushes the lids into the eyeballs.

Nonlinearity (50 sampled identities, resolution 48): the mean over vertices and identities of the
distance between an identity's offset and the expression's mean offset is 0.48 mm for jawOpen at
weight 1 (the hinge, the lever arms and the angle are the identity's own), 0.10 for jawLeft,
0.03-0.07 mm for the smile, pucker, cheek puff and mouthLeft (amplitudes scaled by the identity's
sizes, directions by its normals), 0.03 on average over the 53 expressions (most vertices of a
face do not move in a given expression). Per-identity expression styles (gains, asymmetry) are
left to the dataset presets, which scale the weights.

Speed (shared, loaded 2-core machine, one thread, best of 3): ``neutral`` of 1,000 identities
0.5-1.0 s of CPU time, ``face`` of 1,000 identities with one random expression each 1.9-2.0 s (wall
time 2-3x more under that load). Work is done in chunks of 128 identities. Results are bit for bit
the same for the same call; the same identity in batches of another size can differ by ~1e-14 mm
(BLAS summation order).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.interpolate import PchipInterpolator

__all__ = [
    "ProceduralFace",
    "EXPRESSION_NAMES",
    "NAMED_IDENTITY_PARAMETERS",
    "REGION_NAMES",
]

REGION_NAMES = ("rest", "nose", "eyes", "mouth")

#: The named identity parameters, in order; ``n_random`` random-field coefficients follow them.
NAMED_IDENTITY_PARAMETERS = (
    "face_width", "face_height", "jaw_width", "chin", "cheeks", "brow_ridge",
    "eye_spacing", "eye_size", "eye_height", "nose_length", "nose_width", "nose_projection",
    "nose_bridge", "mouth_width", "mouth_height", "lip_thickness",
)

#: The expressions: the 53 ARKit-style names of the ICT face model, in the ICT order.
EXPRESSION_NAMES = (
    "browDown_L", "browDown_R", "browInnerUp_L", "browInnerUp_R", "browOuterUp_L",
    "browOuterUp_R", "cheekPuff_L", "cheekPuff_R", "cheekSquint_L", "cheekSquint_R",
    "eyeBlink_L", "eyeBlink_R", "eyeLookDown_L", "eyeLookDown_R", "eyeLookIn_L", "eyeLookIn_R",
    "eyeLookOut_L", "eyeLookOut_R", "eyeLookUp_L", "eyeLookUp_R", "eyeSquint_L", "eyeSquint_R",
    "eyeWide_L", "eyeWide_R", "jawForward", "jawLeft", "jawOpen", "jawRight", "mouthClose",
    "mouthDimple_L", "mouthDimple_R", "mouthFrown_L", "mouthFrown_R", "mouthFunnel",
    "mouthLeft", "mouthLowerDown_L", "mouthLowerDown_R", "mouthPress_L", "mouthPress_R",
    "mouthPucker", "mouthRight", "mouthRollLower", "mouthRollUpper", "mouthShrugLower",
    "mouthShrugUpper", "mouthSmile_L", "mouthSmile_R", "mouthStretch_L", "mouthStretch_R",
    "mouthUpperUp_L", "mouthUpperUp_R", "noseSneer_L", "noseSneer_R",
)
_EXP = {name: k for k, name in enumerate(EXPRESSION_NAMES)}

# ----------------------------------------------------------------------------- layout (mm)
_V_BOTTOM, _V_TOP = -78.0, 75.0          # chin bottom and forehead top of the mask (midline)
_V_EYE, _V_MOUTH = 30.0, -33.5           # rows of the eye slits and of the mouth slit
_EYE_INNER, _EYE_OUTER = 19.0, 48.5      # arc length from the midline of the eye corners
_MOUTH_CORNER = 21.5                     # arc length of the mouth corners
# Brow landmarks 17..21 (outer to inner): (lateral arc offset from the eye centre, height above
# the eye line), mm; 22..26 are their mirror images.
_BROW_LANDMARKS = ((26.0, 17.0), (17.0, 24.0), (6.0, 27.0), (-6.0, 26.5), (-17.0, 23.5))
_EYE_OPEN_UP, _EYE_OPEN_DOWN = 5.0, 3.8  # opening of the upper / lower lid margin at the centre
_LIP_GAP = 0.3                           # neutral lip gap at the centre of the mouth
# Half arc width of the mask against height: (v, U(v)).
_OUTLINE = np.array([(-78, 33), (-70, 44), (-55, 60), (-40, 73), (-20, 84), (0, 90), (20, 93),
                     (40, 92), (60, 87), (75, 81)], dtype=np.float64)
_RADIUS_TOP, _RADIUS_CHIN = 85.0, 62.0   # scale of the base cross-section (upper face, chin)
# Base cross-section: a planar curve of unit scale with curvature 0.6 + 2.0 a^2 at arc length a
# (flatter than a circle in front, turning faster at the sides), tabulated as
# (a, x(a), z(a), sin theta(a), cos theta(a)) with theta the angle of its normal from +z.
_SECTION_K0, _SECTION_K2 = 0.6, 2.0


def _section_table(n: int = 4001, a_max: float = 2.5) -> np.ndarray:
    a = np.linspace(0.0, a_max, n)
    theta = _SECTION_K0 * a + _SECTION_K2 * a ** 3 / 3.0
    da = a[1] - a[0]
    c, s = np.cos(theta), np.sin(theta)
    x = np.concatenate([[0.0], np.cumsum((c[1:] + c[:-1]) / 2.0) * da])
    z = -np.concatenate([[0.0], np.cumsum((s[1:] + s[:-1]) / 2.0) * da])
    return np.stack([a, x, z, s, c])


_SECTION = _section_table()
_COL_DENSITY = 0.6                       # column mapping u ~ (s + 0.6 s^3) / 1.6
_CHIN_LIFT, _CHIN_LIFT_RANGE = 5.0, 60.0
# Nose: height above the surrounding surface along the midline and half width, against v.
_NOSE_V = np.array([38.0, 33.0, 20.0, 8.0, 2.0, -1.0, -5.0, -9.0, -12.5, -15.5, -18.0])
_NOSE_D = np.array([0.0, 2.5, 7.5, 16.0, 22.5, 24.5, 23.0, 18.0, 11.0, 3.5, 0.0])
_NOSE_W = np.array([7.0, 7.0, 7.5, 8.5, 9.0, 9.5, 10.5, 11.5, 12.0, 12.0, 12.0])
# Eyes, in units of the identity's eye width W (corner to corner).
_EYE_AX, _EYE_AYZ = 0.58, 0.40           # eyeball semi-axes (lateral, up/forward)
# Lid clearance over the eyeball (mm) and softness of the clamp (mm): (centre, corners), blended
# by (1 - (2 xi / W)^2) across the eye.
_LID_CLEAR, _LID_SOFT = (1.9, 0.3), (0.8, 0.25)
_CORNEA_H, _CORNEA_SIGMA = 1.3, 0.32     # cornea bulge height (mm) and angular radius (rad)
_GAZE_YAW, _GAZE_PITCH = 0.45, 0.42      # rad at eyeLook* weight 1
# Jaw.
_JAW_ANGLE = 0.28                         # rad of jaw rotation at jawOpen = 1 (16 degrees)
_JAW_SIDE_ANGLE = 0.11                    # rad about the vertical at jawLeft / jawRight = 1
_MAX_WEIGHT = 1.5
_FALLOFF_CUT = 0.0                        # expression falloffs are exactly 0 outside
_CHUNK = 128                              # identities processed at a time
_RANDOM_SD = 0.4                          # mm RMS of each random depth field per unit coefficient


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _dot3(a, b):
    """Dot product over a last axis of size 3 (faster than np.sum for this shape)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _softclamp(r, a, k):
    """C1 lower clamp: ``r`` for r >= a + k, ``a`` for r <= a - k, a quadratic blend between."""
    blend = a + (r - a + k) ** 2 / (4.0 * k)
    out = np.where(r >= a + k, r, np.where(r <= a - k, a, blend))
    return out


def _as_generator(rng) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool):
        return np.random.default_rng(int(rng))
    raise TypeError(f"expected rng as a numpy Generator or an int seed, got {type(rng).__name__}")


def _rotate_about(p, pivot, axis, angle):
    """Rotate points about axes through pivots (Rodrigues), written as p + offset.

    Args:
        p: (B, S, 3) points.
        pivot: (B, 3) points on the axes.
        axis: (B, 3) unit axis directions.
        angle: (B, S) angles (rad, right-handed about ``axis``).

    Returns:
        (B, S, 3) rotated points; exactly ``p`` where the angle is 0.
    """
    r = p - pivot[:, None, :]
    a = axis[:, None, :]
    s = np.sin(angle)[..., None]
    c1 = (1.0 - np.cos(angle))[..., None]
    axr = np.cross(np.broadcast_to(a, r.shape), r)
    axaxr = np.cross(np.broadcast_to(a, r.shape), axr)
    return p + s * axr + c1 * axaxr


@dataclass
class _Eye:
    """Per-identity eye frame (batched)."""

    center: np.ndarray   # (B, 3)
    lat: np.ndarray      # (B, 3) unit, lateral (inner -> outer corner)
    up: np.ndarray       # (B, 3) unit
    fwd: np.ndarray      # (B, 3) unit, out of the face
    ax: np.ndarray       # (B,) lateral semi-axis
    ayz: np.ndarray      # (B,) up / forward semi-axis
    width: np.ndarray    # (B,)


class _Feats:
    """Sizes and points of a batch of neutral faces that the expressions are scaled by."""


class ProceduralFace:
    """A parametric face mask with identity parameters, 53 ARKit-named expressions, landmarks and
    part labels, built from formulas in this module (no third-party data). See the module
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

    # ------------------------------------------------------------------ sizes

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

    # ------------------------------------------------------------------ construction

    def _build_topology(self) -> None:
        nc = 2 * (self.resolution // 2) + 1
        nr = int(round(1.1 * self.resolution))
        self._nc, self._nr = nc, nr
        # Rows: piecewise uniform in v so that two rows lie exactly on the eye and mouth lines;
        # the band between mouth and eyes is 1.25x denser.
        lb, lf, lt = _V_MOUTH - _V_BOTTOM, _V_EYE - _V_MOUTH, _V_TOP - _V_EYE
        n_int = nr - 1
        nb = max(2, int(round(n_int * lb / (lb + 1.25 * lf + lt))))
        nt = max(2, int(round(n_int * lt / (lb + 1.25 * lf + lt))))
        nf = n_int - nb - nt
        rows = np.concatenate([np.linspace(_V_BOTTOM, _V_MOUTH, nb + 1)[:-1],
                               np.linspace(_V_MOUTH, _V_EYE, nf + 1)[:-1],
                               np.linspace(_V_EYE, _V_TOP, nt + 1)])
        self._row_mouth, self._row_eye = nb, nb + nf
        t = np.linspace(-1.0, 1.0, nr)
        s = np.linspace(-1.0, 1.0, nc)
        ss, rr = np.meshgrid(s, rows)           # (nr, nc)
        _, tt = np.meshgrid(s, t)
        outline = PchipInterpolator(_OUTLINE[:, 0], _OUTLINE[:, 1])
        # Column mapping g(s) (u = U(v) g(s)): the cubic (s + 0.6 s^3) / 1.6 (denser in the
        # middle), then bent through the nearest columns so that the eye corners (on the eye row)
        # and mouth corners (on the mouth row) lie exactly at their target arc lengths.
        g0 = (s + _COL_DENSITY * s ** 3) / (1.0 + _COL_DENSITY)
        knots = {0.0: 0.0, 1.0: 1.0}
        targets = ((_EYE_INNER, _V_EYE), (_EYE_OUTER, _V_EYE), (_MOUTH_CORNER, _V_MOUTH))
        for target, row_v in targets:
            want = target / float(outline(row_v))
            col = int(np.argmin(np.abs(g0 - want)))
            if 0.0 < s[col] < 1.0 and s[col] not in knots:
                knots[float(s[col])] = want
        ks = np.array(sorted(knots))
        kg = np.array([knots[k] for k in ks])
        if np.any(np.diff(kg) <= 0):
            raise ValueError(
                f"resolution {self.resolution} too coarse for the eye and mouth layout")
        bend = PchipInterpolator(np.concatenate([-ks[:0:-1], ks]), np.concatenate([-kg[:0:-1], kg]))
        g = bend(ss)
        u = outline(rr) * g
        lift = _CHIN_LIFT * ss ** 2 * np.clip(1.0 - (rr - _V_BOTTOM) / _CHIN_LIFT_RANGE, 0, 1) ** 2
        v = rr + lift
        n_grid = nr * nc
        grid_s, grid_t = ss.reshape(-1), tt.reshape(-1)
        grid_u, grid_v = u.reshape(-1), v.reshape(-1)

        def nearest_col(row: int, target: float) -> int:
            return int(np.argmin(np.abs(u[row] - target)))

        je, jm = self._row_eye, self._row_mouth
        r_out, r_in = nearest_col(je, -_EYE_OUTER), nearest_col(je, -_EYE_INNER)
        m_c = nearest_col(jm, -_MOUTH_CORNER)
        mid = nc // 2
        if not (1 <= r_out < r_in - 2 and r_in < mid - 1 and 1 <= m_c < mid - 2):
            raise ValueError(f"resolution {self.resolution} too coarse for the eye and mouth slits")
        # Slits: (row, first corner column, last corner column); interior columns are cut.
        self._slits = {
            "eye_R": (je, r_out, r_in),
            "eye_L": (je, nc - 1 - r_in, nc - 1 - r_out),
            "mouth": (jm, m_c, nc - 1 - m_c),
        }
        idx_up = np.arange(n_grid).reshape(nr, nc)
        idx_low = idx_up.copy()
        dup_src = []
        for name in ("eye_R", "eye_L", "mouth"):
            row, c0, c1 = self._slits[name]
            for col in range(c0 + 1, c1):
                idx_low[row, col] = n_grid + len(dup_src)
                dup_src.append(row * nc + col)
        dup_src = np.array(dup_src, dtype=np.int64)
        self.n_surface = n_grid + len(dup_src)
        self._dup_src = dup_src
        self._is_dup = np.zeros(self.n_surface, dtype=bool)
        self._is_dup[n_grid:] = True
        src = np.concatenate([np.arange(n_grid), dup_src])
        self._grid_of = src                      # grid vertex each surface vertex comes from
        self._col = src % nc
        self._row = src // nc
        self._s = grid_s[src]
        self._t = grid_t[src]
        u_all = grid_u[src].copy()
        v_all = grid_v[src].copy()
        # Faces: quads split with mirror-symmetric diagonals; the top corners of a quad take the
        # lower-sheet (duplicate) vertex of a slit, the bottom corners the upper-sheet original.
        jj, ii = np.meshgrid(np.arange(nr - 1), np.arange(nc - 1), indexing="ij")
        a = idx_up[jj, ii]
        b = idx_up[jj, ii + 1]
        c = idx_low[jj + 1, ii + 1]
        d = idx_low[jj + 1, ii]
        # Diagonal of each quad: the one giving the better worst triangle (quality 4 sqrt(3) area
        # over the sum of squared edges, in the canonical plane) on the left half, mirrored on
        # the right half so that the mesh is mirror-symmetric.
        pu, pv = grid_u.reshape(nr, nc), grid_v.reshape(nr, nc)
        corner = [(pu[jj, ii], pv[jj, ii]), (pu[jj, ii + 1], pv[jj, ii + 1]),
                  (pu[jj + 1, ii + 1], pv[jj + 1, ii + 1]), (pu[jj + 1, ii], pv[jj + 1, ii])]

        def quality(i0, i1, i2):
            (x0, y0), (x1, y1), (x2, y2) = corner[i0], corner[i1], corner[i2]
            area = 0.5 * ((x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0))
            edges = (x1 - x0) ** 2 + (y1 - y0) ** 2 + (x2 - x1) ** 2 + (y2 - y1) ** 2 \
                + (x0 - x2) ** 2 + (y0 - y2) ** 2
            return 4.0 * math.sqrt(3.0) * area / edges

        q_ac = np.minimum(quality(0, 1, 2), quality(0, 2, 3))
        q_bd = np.minimum(quality(0, 1, 3), quality(1, 2, 3))
        use_ac = q_ac >= q_bd
        right = ii >= mid
        use_ac[right] = ~use_ac[:, ::-1][right]
        t1 = np.where(use_ac[..., None], np.stack([a, b, c], -1), np.stack([a, b, d], -1))
        t2 = np.where(use_ac[..., None], np.stack([a, c, d], -1), np.stack([b, c, d], -1))
        surf_faces = np.concatenate([t1.reshape(-1, 3), t2.reshape(-1, 3)])
        self._surf_faces = surf_faces.astype(np.int64)
        # Open the slits in the canonical plane: eyes to an almond, the mouth by a thin gap.
        for name, up_amp, low_amp, sig_up, sig_low, power in (
                ("eye_R", _EYE_OPEN_UP, _EYE_OPEN_DOWN, 5.0, 5.0, 0.7),
                ("eye_L", _EYE_OPEN_UP, _EYE_OPEN_DOWN, 5.0, 5.0, 0.7),
                ("mouth", _LIP_GAP / 2, _LIP_GAP / 2, 1.5, 1.5, 1.0)):
            row, c0, c1 = self._slits[name]
            u0, u1 = grid_u[row * nc + c0], grid_u[row * nc + c1]
            half = (u1 - u0) / 2.0
            xi = (u_all - (u0 + u1) / 2.0) / half
            shape = np.clip(1.0 - xi ** 2, 0.0, None) ** power
            vrow = rows[row]
            is_above = (self._row > row) | ((self._row == row) & ~self._is_dup)
            dv_up = up_amp * shape * np.exp(-0.5 * ((v_all - vrow) / sig_up) ** 2)
            dv_low = -low_amp * shape * np.exp(-0.5 * ((v_all - vrow) / sig_low) ** 2)
            v_all = v_all + np.where(is_above, dv_up, dv_low)
        self._u, self._v = u_all, v_all
        # Feature centres of the canonical layout.
        row, c0, c1 = self._slits["eye_L"]
        self._eye_u = (grid_u[row * nc + c0] + grid_u[row * nc + c1]) / 2.0
        self._eye_half = (grid_u[row * nc + c1] - grid_u[row * nc + c0]) / 2.0
        row, c0, c1 = self._slits["mouth"]
        self._mouth_u = grid_u[row * nc + c1]
        # Eyeball caps: a centre vertex and rings of sectors on the front of an ellipsoid.
        nk = max(4, int(round(self.resolution / 6)))
        ns = max(10, int(round(2.5 * nk)))
        self._cap_theta = np.concatenate([[0.0], np.repeat(np.radians(115.0) * np.arange(1, nk + 1)
                                                           / nk, ns)])
        self._cap_psi = np.concatenate([[0.0], np.tile(2 * np.pi * np.arange(ns) / ns, nk)])
        self._n_cap = 1 + nk * ns
        tris = []
        for m in range(ns):
            tris.append((0, 1 + m, 1 + (m + 1) % ns))
        for k in range(nk - 1):
            for m in range(ns):
                p0 = 1 + k * ns + m
                p1 = 1 + k * ns + (m + 1) % ns
                q0 = p0 + ns
                q1 = p1 + ns
                tris.append((p0, q0, q1))
                tris.append((p0, q1, p1))
        cap = np.array(tris, dtype=np.int64)
        # The left eye's frame (lateral, up, forward) is right-handed, the right eye's is mirrored.
        off_r = self.n_surface
        off_l = self.n_surface + self._n_cap
        self.faces = np.concatenate([self._surf_faces, cap[:, ::-1] + off_r, cap + off_l])
        # Mirror map.
        mirror_grid = (self._row * nc + (nc - 1 - self._col))
        mirror = np.empty(self.n_surface, dtype=np.int64)
        mirror[: n_grid] = mirror_grid[: n_grid]
        lookup = {(int(r), int(cc)): k for k, (r, cc) in enumerate(zip(self._row[n_grid:],
                                                                       self._col[n_grid:]))}
        for k in range(len(dup_src)):
            r, cc = int(self._row[n_grid + k]), int(self._col[n_grid + k])
            mirror[n_grid + k] = n_grid + lookup[(r, nc - 1 - cc)]
        caps = np.arange(self._n_cap)
        self.mirror_index = np.concatenate([mirror, caps + off_l, caps + off_r])
        # Sparse vertex-face incidence for normals of the surface.
        fs = self._surf_faces
        rows_i = fs.reshape(-1)
        cols_i = np.repeat(np.arange(len(fs)), 3)
        self._vf = sp.csr_matrix((np.ones(len(rows_i)), (rows_i, cols_i)),
                                 shape=(self.n_surface, len(fs)))

    def _gauss(self, cu, cv, su, sv):
        return np.exp(-0.5 * ((self._u - cu) / su) ** 2 - 0.5 * ((self._v - cv) / sv) ** 2)

    def _bump(self, cu, cv, su, sv):
        """Compact Gaussian-like falloff (1 - r^2 / 9)^4 for r = |((u - cu) / su, (v - cv) / sv)|
        < 3 (0 beyond): within 0.04 of exp(-r^2 / 2), C2 and zero outside three sigmas."""
        r2 = ((self._u - cu) / su) ** 2 + ((self._v - cv) / sv) ** 2
        return np.clip(1.0 - r2 / 9.0, 0.0, None) ** 4

    def _gauss_lr(self, cu, cv, su, sv):
        """Sum of a Gaussian bump and its mirror image (cu and -cu)."""
        return self._gauss(cu, cv, su, sv) + self._gauss(-cu, cv, su, sv)

    def _template_depth(self) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        u, v = self._u, self._v
        au = np.abs(u)
        parts: dict[str, np.ndarray] = {}
        # Midline profile: forehead slopes back above the brows, the chin curves under.
        prof = -0.012 * np.clip(v - 45.0, 0, None) ** 2 - 0.02 * np.clip(-62.0 - v, 0, None) ** 2
        parts["profile"] = prof
        # Brow ridge: an arched band over each eye, and the glabella between.
        ue = self._eye_u
        vb = 49.0 + 5.0 * np.clip(1.0 - ((au - ue - 2.0) / 28.0) ** 2, 0, None)
        band = np.exp(-0.5 * ((v - vb) / 5.0) ** 2) * np.exp(-0.5 * ((au - ue) / 21.0) ** 2)
        parts["brow"] = 3.0 * band + 2.0 * self._gauss(0.0, 47.0, 10.0, 6.0)
        # Eye sockets and the upper-lid crease.
        parts["sockets"] = (-7.0 * self._gauss_lr(self._eye_u, _V_EYE, 13.0, 10.0)
                            - 1.5 * self._gauss_lr(self._eye_u, _V_EYE + 9.0, 10.0, 2.5))
        # Nose: a ridge of height D(v) and half width W(v) with a rounded cross-section; alae.
        d_of = PchipInterpolator(_NOSE_V[::-1], _NOSE_D[::-1], extrapolate=False)
        w_of = PchipInterpolator(_NOSE_V[::-1], _NOSE_W[::-1], extrapolate=True)
        dv = np.nan_to_num(d_of(np.clip(v, _NOSE_V[-1], _NOSE_V[0])), nan=0.0)
        r = u / w_of(np.clip(v, _NOSE_V[-1], _NOSE_V[0]))
        nose = dv * np.exp(-np.abs(r) ** 2.4 / 1.2)
        alae = 5.5 * self._gauss_lr(11.5, -9.0, 4.5, 4.0)
        alar_groove = -1.2 * (np.exp(-0.5 * ((np.hypot((au - 11.5) / 7.0, (v + 9.0) / 6.0) - 1.0)
                                             / 0.18) ** 2))
        parts["nose"] = nose
        parts["alae"] = alae + alar_groove
        # Lower face: muzzle (dental arch), lips, contact groove, philtrum, chin, corners.
        vm = _V_MOUTH
        parts["muzzle"] = 14.0 * self._gauss(0.0, vm + 5.0, 26.0, 22.0)
        # Lips: the vermilion of each lip is a bump across the lip whose height shrinks towards
        # the corners as sqrt(1 - (u / corner)^2); a thin ridge marks the upper lip's border.
        ru = np.clip(1.0 - (u / (self._mouth_u + 2.0)) ** 2, 0.0, None)
        hu = 1.0 + 8.0 * np.sqrt(ru) * (1.0 - 0.12 * np.exp(-0.5 * (u / 3.0) ** 2))
        hl = 1.0 + 9.5 * np.sqrt(ru)
        xu = (v - vm) / hu
        xl = (vm - v) / hl
        upper = (2.6 * np.exp(-0.5 * ((xu - 0.55) / 0.32) ** 2)
                 + 0.7 * np.exp(-0.5 * ((xu - 1.0) / 0.12) ** 2)) * ru ** 0.5
        lower = 3.8 * np.exp(-0.5 * ((xl - 0.5) / 0.36) ** 2) * ru ** 0.5
        contact = -1.6 * np.exp(-0.5 * ((v - vm) / 1.3) ** 2) * ru ** 0.25
        parts["lips"] = upper + lower
        parts["lip_detail"] = contact
        philtrum = (-0.9 * np.exp(-0.5 * (u / 2.5) ** 2)
                    * np.exp(-0.5 * ((v - (vm + 14.0)) / 4.0) ** 2))
        sulcus = -2.5 * self._gauss(0.0, vm - 15.0, 16.0, 4.0)
        chin = 6.0 * self._gauss(0.0, -64.0, 15.0, 9.0)
        corners = -1.5 * self._gauss_lr(self._mouth_u + 0.5, vm, 3.5, 3.0)
        parts["mouth_detail"] = philtrum + sulcus + corners
        parts["chin"] = chin
        parts["cheeks"] = 3.5 * self._gauss_lr(47.0, 10.0, 18.0, 13.0)
        parts["temples"] = -3.0 * self._gauss_lr(70.0, 45.0, 12.0, 14.0)
        h = np.zeros_like(u)
        for value in parts.values():
            h = h + value
        return h, parts

    def _build_fields(self) -> None:
        """Template depth and the linear identity fields (du, dv, dh per unit coefficient)."""
        u, v, s = self._u, self._v, self._s
        h0, parts = self._template_depth()
        self._h0 = h0
        vm, ve, ue = _V_MOUTH, _V_EYE, self._eye_u
        n = self.n_surface
        k_named = len(NAMED_IDENTITY_PARAMETERS)
        du = np.zeros((n, k_named + self.n_random))
        dv = np.zeros_like(du)
        dh = np.zeros_like(du)
        col = {name: k for k, name in enumerate(NAMED_IDENTITY_PARAMETERS)}
        sign = np.sign(u)
        eye_blob = self._gauss_lr(ue, ve, 16.0, 13.0)
        du[:, col["face_width"]] = 0.05 * u * (0.35 + 0.65 * s ** 2)
        dv[:, col["face_height"]] = 0.04 * v
        low = _smoothstep((vm + 20.0 - v) / 45.0)
        du[:, col["jaw_width"]] = 0.07 * u * s ** 2 * low
        dh[:, col["chin"]] = 4.0 * self._gauss(0.0, -64.0, 17.0, 10.0)
        dv[:, col["chin"]] = -2.0 * _smoothstep((vm - 8.0 - v) / 25.0)
        dh[:, col["cheeks"]] = 3.0 * self._gauss_lr(46.0, 5.0, 18.0, 15.0)
        dh[:, col["brow_ridge"]] = 2.5 * parts["brow"] / 3.0
        du[:, col["eye_spacing"]] = 1.8 * sign * eye_blob
        side_u = u - sign * ue
        eye_local = self._gauss_lr(ue, ve, 15.0, 11.0)
        du[:, col["eye_size"]] = 0.08 * side_u * eye_local
        dv[:, col["eye_size"]] = 0.08 * (v - ve) * eye_local
        dv[:, col["eye_height"]] = 2.5 * np.exp(-0.5 * ((v - (ve + 8.0)) / 16.0) ** 2)
        n_len = (_smoothstep((33.0 - v) / 28.0)
                 * np.exp(-0.5 * (np.clip(-16.0 - v, 0, None) / 9.0) ** 2)
                 * np.exp(-0.5 * (u / 24.0) ** 2))
        dv[:, col["nose_length"]] = -2.5 * n_len
        du[:, col["nose_width"]] = 0.11 * u * self._gauss(0.0, -6.0, 20.0, 14.0)
        dh[:, col["nose_projection"]] = (3.0 / _NOSE_D.max()) * parts["nose"] + 0.3 * parts["alae"]
        dh[:, col["nose_bridge"]] = 2.0 * np.exp(-0.5 * (u / 7.0) ** 2) * np.exp(
            -0.5 * ((v - 20.0) / 9.0) ** 2)
        du[:, col["mouth_width"]] = 0.09 * u * self._gauss(0.0, vm, 30.0, 14.0)
        dv[:, col["mouth_height"]] = 2.5 * self._gauss(0.0, vm, 40.0, 16.0)
        lips_blob = self._gauss(0.0, vm, self._mouth_u * 0.9, 10.0)
        dv[:, col["lip_thickness"]] = 0.18 * (v - vm) * lips_blob
        dh[:, col["lip_thickness"]] = 1.2 * parts["lips"] / 3.8
        # Random smooth fields: orthonormalised seeded combinations of low cosine modes of the
        # grid parameters (s, t), applied as depth (mm); the same on both sheets of a slit.
        if self.n_random:
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0x6661636520]))
            modes = []
            for a in range(5):
                for b in range(5):
                    if a == 0 and b == 0:
                        continue
                    modes.append(np.cos(np.pi * a * (self._s + 1) / 2)
                                 * np.cos(np.pi * b * (self._t + 1) / 2) / (1.0 + a * a + b * b))
            window = 0.15 + 0.85 * (1.0 - self._s ** 2) * (1.0 - self._t ** 2)
            modes = np.stack(modes, axis=1) * window[:, None]  # (n, 24)
            coef = rng.standard_normal((modes.shape[1], self.n_random))
            fields = modes @ coef
            q, _ = np.linalg.qr(fields)
            q = q * math.sqrt(n)                            # unit RMS per field
            dh[:, k_named:] = _RANDOM_SD * q
        self._du, self._dv, self._dh = du, dv, dh
        # Radius of the base cylinder at each vertex (from the template height).
        self._radius = _RADIUS_CHIN + (_RADIUS_TOP - _RADIUS_CHIN) * _smoothstep(
            (self._v - _V_BOTTOM) / 80.0)
        self._duT = np.ascontiguousarray(du.T)
        self._dvT = np.ascontiguousarray(dv.T)
        self._dhT = np.ascontiguousarray(dh.T)

    def _build_landmarks(self) -> None:
        nc, n_grid = self._nc, self._nr * self._nc
        u, v = self._u, self._v
        h = self._h0
        orig = np.arange(n_grid)

        def nearest(target_u, target_v, pool):
            d = (u[pool] - target_u) ** 2 + (v[pool] - target_v) ** 2
            return int(pool[np.argmin(d)])

        def mirror(k):
            return int(self.mirror_index[k])

        lm = np.zeros(68, dtype=np.int64)
        # Jaw line 0..16: equally spaced along the ring one vertex inside the boundary, from the
        # subject's right at eye height, round the chin, to the left.
        j_top = int(np.argmin(np.abs(self._v[orig.reshape(self._nr, nc)[:, 1]] - (_V_EYE + 3.0))))
        path = ([r * nc + 1 for r in range(j_top, 0, -1)]
                + [1 * nc + c for c in range(1, nc // 2 + 1)])
        pts = np.stack([u[path], v[path]], axis=1)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        for k in range(9):
            lm[k] = path[int(np.argmin(np.abs(arc - arc[-1] * k / 8.0)))]
        for k in range(9, 17):
            lm[k] = mirror(lm[16 - k])
        # Brows 17..21 (right, outer to inner), 22..26 mirrored.
        brow = [(-self._eye_u - du, _V_EYE + dv) for du, dv in _BROW_LANDMARKS]
        for k, (tu, tv) in enumerate(brow):
            lm[17 + k] = nearest(tu, tv, orig)
            lm[26 - k] = mirror(lm[17 + k])
        # Nose bridge 27..30 on the midline, tip at the highest point; base 31..35.
        mid = orig[(self._col[orig] == nc // 2)]
        tip_pool = mid[(v[mid] > -8) & (v[mid] < 8)]
        lm[30] = int(tip_pool[np.argmax(h[tip_pool])])
        lm[27] = nearest(0.0, 33.0, mid)
        for k, f in ((28, 1 / 3), (29, 2 / 3)):
            lm[k] = nearest(0.0, v[lm[27]] + f * (v[lm[30]] - v[lm[27]]), mid)
        lm[33] = nearest(0.0, -14.5, mid)
        lm[31] = nearest(-12.0, -11.0, orig)
        lm[32] = nearest(-6.0, -13.5, orig)
        lm[34], lm[35] = mirror(lm[32]), mirror(lm[31])
        # Eyes: corners are the slit ends, lids the slit vertices at 1/3 and 2/3.
        def slit_cols(name):
            row, c0, c1 = self._slits[name]
            return row, c0, c1

        def up_vertex(row, col):
            return row * nc + col

        def low_vertex(row, col):
            k = np.flatnonzero((self._grid_of == row * nc + col) & self._is_dup)
            return int(k[0]) if len(k) else row * nc + col

        row, c0, c1 = slit_cols("eye_R")            # c0 outer (more negative u), c1 inner
        span = c1 - c0
        lm[36], lm[39] = up_vertex(row, c0), up_vertex(row, c1)
        lm[37] = up_vertex(row, c0 + int(round(span / 3)))
        lm[38] = up_vertex(row, c0 + int(round(2 * span / 3)))
        lm[40] = low_vertex(row, c0 + int(round(2 * span / 3)))
        lm[41] = low_vertex(row, c0 + int(round(span / 3)))
        for a, b in ((42, 39), (43, 38), (44, 37), (45, 36), (46, 41), (47, 40)):
            lm[a] = mirror(lm[b])
        # Mouth: outer corners one column outside the slit ends, inner corners the ends.
        row, c0, c1 = slit_cols("mouth")
        lm[60], lm[64] = up_vertex(row, c0), up_vertex(row, c1)
        lm[48], lm[54] = up_vertex(row, c0 - 1), up_vertex(row, c1 + 1)
        vm = _V_MOUTH
        upper_pool = orig[v[orig] > vm + 1.0]
        lower_pool = orig[v[orig] < vm - 1.0]
        lm[49] = nearest(-16.0, vm + 6.5, upper_pool)
        lm[50] = nearest(-7.0, vm + 9.5, upper_pool)
        lm[51] = nearest(0.0, vm + 9.0, upper_pool[self._col[upper_pool] == nc // 2])
        lm[52], lm[53] = mirror(lm[50]), mirror(lm[49])
        lm[59] = nearest(-17.0, vm - 6.5, lower_pool)
        lm[58] = nearest(-8.0, vm - 9.5, lower_pool)
        lm[57] = nearest(0.0, vm - 10.0, lower_pool[self._col[lower_pool] == nc // 2])
        lm[56], lm[55] = mirror(lm[58]), mirror(lm[59])
        cols = np.arange(c0 + 1, c1)
        cu = u[row * nc + cols]
        c61 = cols[np.argmin(np.abs(cu + 10.0))]
        lm[61], lm[62], lm[63] = (up_vertex(row, c61), up_vertex(row, nc // 2),
                                  up_vertex(row, nc - 1 - c61))
        lm[65], lm[66], lm[67] = (low_vertex(row, nc - 1 - c61), low_vertex(row, nc // 2),
                                  low_vertex(row, c61))
        self.landmarks = lm

    def _build_jaw_weights(self) -> None:
        """Harmonic interpolation on the template graph, then a smoothstep (C1 at constraints)."""
        n = self.n_surface
        f = self._surf_faces
        e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        e = np.unique(np.sort(e, axis=1), axis=0)
        adj = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
        adj = (adj + adj.T).tocsr()
        lap = sp.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj
        vm = _V_MOUTH
        fixed = np.zeros(n, dtype=bool)
        value = np.zeros(n)
        lateral = np.clip(np.abs(self._u) - 28.0, 0.0, None)
        below = self._v < vm - 13.0 - 0.3 * lateral
        above = self._v > vm + 9.0 + 0.4 * lateral
        fixed |= below | above
        value[below] = 1.0
        row, c0, c1 = self._slits["mouth"]
        on_slit = (self._row == row) & (self._col > c0) & (self._col < c1)
        xi = self._u / self._mouth_u
        open_shape = np.sqrt(np.clip(1.0 - xi ** 2, 0.0, None))
        lower_sheet = on_slit & self._is_dup
        upper_sheet = on_slit & ~self._is_dup
        fixed |= on_slit
        value[lower_sheet] = 0.5 + 0.5 * open_shape[lower_sheet]
        value[upper_sheet] = 0.5 - 0.5 * open_shape[upper_sheet]
        def harmonic(lap, fixed, value):
            free = ~fixed
            w = value.copy()
            w[free] = spla.spsolve(lap[free][:, free].tocsc(), -lap[free][:, fixed] @ value[fixed])
            return _smoothstep(w)

        self._w_jaw = harmonic(lap, fixed, value)
        # Sideways and forward jaw motion carry both lips alike: the same solve on the graph
        # with the mouth slit sewn shut (each lower-sheet vertex joined to its original).
        dups = np.flatnonzero(self._is_dup)
        sew = sp.coo_matrix((np.ones(len(dups)), (dups, self._grid_of[dups])), shape=(n, n))
        adj_sewn = (adj + sew + sew.T).tocsr()
        lap_sewn = sp.diags(np.asarray(adj_sewn.sum(axis=1)).ravel()) - adj_sewn
        self._w_jaw_side = harmonic(lap_sewn, below | above, np.where(below, 1.0, 0.0))
        self.jaw_weights = np.concatenate([self._w_jaw, np.zeros(2 * self._n_cap)])

    def _build_lids(self) -> None:
        """Eyelid skinning: which vertices rotate with the upper / lower lid, and how much."""
        nc = self._nc
        self._lids = {}
        for name in ("eye_R", "eye_L"):
            row, c0, c1 = self._slits[name]
            cols = np.arange(c0, c1 + 1)
            upper_margin = row * nc + cols
            lower_margin = np.array([
                int(np.flatnonzero((self._grid_of == row * nc + c) & self._is_dup)[0])
                if c0 < c < c1 else row * nc + c for c in cols])
            u_cols = self._u[upper_margin]
            side = 1.0 if name == "eye_L" else -1.0
            center = side * self._eye_u
            xi_cols = (u_cols - center) / self._eye_half
            xi = (self._u - center) / self._eye_half
            inside = np.abs(xi) < 1.0
            above = (self._row > row) | ((self._row == row) & ~self._is_dup)
            v_up = np.interp(xi, xi_cols, self._v[upper_margin])
            v_low = np.interp(xi, xi_cols, self._v[lower_margin])
            # Upper lid: weight 1 at the margin falling to 0 at 9 mm above it; lower lid: 7 mm.
            w_up = np.where(inside & above, 1.0 - _smoothstep((self._v - v_up) / 9.0), 0.0)
            w_low = np.where(inside & ~above, 1.0 - _smoothstep((v_low - self._v) / 7.0), 0.0)
            sel_up = np.flatnonzero(w_up > 1e-9)
            sel_low = np.flatnonzero(w_low > 1e-9)
            # Interpolation matrix from per-column opening angles to every lid vertex.
            def interp_matrix(sel):
                x = xi[sel]
                order = np.argsort(xi_cols)
                xs = xi_cols[order]
                m = np.zeros((len(sel), len(cols)))
                pos = np.clip(np.searchsorted(xs, x) - 1, 0, len(xs) - 2)
                t = np.clip((x - xs[pos]) / (xs[pos + 1] - xs[pos]), 0.0, 1.0)
                m[np.arange(len(sel)), order[pos]] = 1.0 - t
                m[np.arange(len(sel)), order[pos + 1]] += t
                return m
            support = np.flatnonzero(np.hypot(self._u - center, self._v - _V_EYE) < 30.0)
            self._lids[name] = dict(
                upper_margin=upper_margin, lower_margin=lower_margin,
                sel_up=sel_up, w_up=w_up[sel_up], m_up=interp_matrix(sel_up),
                sel_low=sel_low, w_low=w_low[sel_low], m_low=interp_matrix(sel_low),
                support=support)

    # ------------------------------------------------------------------ expression terms

    def _build_expression_terms(self) -> None:
        """Displacement terms: (expression, kind, template falloff (n,), amplitude function).

        kinds: "tangent" (world vector projected on the tangent plane of the identity's neutral),
        "normal" (scalar along its vertex normal), "world" (world vector), "scale" (diagonal
        3-vector k: displacement k * (p - centre) with an identity-dependent centre).
        """
        G = self._bump
        vm = _V_MOUTH
        uc, ue = self._mouth_u, self._eye_u
        wj = self._w_jaw
        up_lip, low_lip = 1.0 - wj, wj
        terms = []

        def add(name, kind, falloff, amp, center=None):
            falloff = np.asarray(falloff, dtype=np.float64)
            support = np.flatnonzero(falloff > _FALLOFF_CUT)
            terms.append((_EXP[name], kind, support, falloff[support], amp, center))

        def v3(F, x, y, z):
            return np.stack(np.broadcast_arrays(x, y, z), axis=-1)

        for side, sfx in ((1.0, "_L"), (-1.0, "_R")):
            k = 1 if side > 0 else 0
            # Brows (scaled by the brow-to-eye distance Dbe and eye width We of that side).
            add("browDown" + sfx, "tangent", G(side * ue, 53.0, 16.0, 8.0),
                lambda F, s=side, k=k: v3(F, -s * 0.10 * F.We[:, k], -0.22 * F.Dbe[:, k], 0.0))
            add("browDown" + sfx, "tangent", G(side * (ue - 19.0), 48.0, 7.0, 7.0),
                lambda F, s=side, k=k: v3(F, -s * 0.05 * F.We[:, k], -0.18 * F.Dbe[:, k], 0.0))
            add("browDown" + sfx, "normal", G(side * 24.0, 52.0, 14.0, 7.0),
                lambda F, k=k: 0.05 * F.Dbe[:, k])
            add("browInnerUp" + sfx, "tangent", G(side * (ue - 16.0), 52.0, 9.0, 10.0),
                lambda F, s=side, k=k: v3(F, s * 0.02 * F.We[:, k], 0.28 * F.Dbe[:, k], 0.0))
            add("browInnerUp" + sfx, "tangent", G(side * (ue - 20.0), 63.0, 12.0, 10.0),
                lambda F, k=k: v3(F, 0.0, 0.12 * F.Dbe[:, k], 0.0))
            add("browOuterUp" + sfx, "tangent", G(side * (ue + 15.0), 52.0, 12.0, 10.0),
                lambda F, s=side, k=k: v3(F, s * 0.03 * F.We[:, k], 0.26 * F.Dbe[:, k], 0.0))
            # Cheeks.
            add("cheekPuff" + sfx, "normal", G(side * 42.0, -24.0, 17.0, 16.0),
                lambda F: 0.065 * F.Fw)
            add("cheekPuff" + sfx, "tangent", G(side * uc, vm, 6.0, 6.0),
                lambda F, s=side: v3(F, s * 0.04 * F.Wm, 0.0, 0.0))
            add("cheekSquint" + sfx, "tangent", G(side * (ue + 6.0), 12.0, 14.0, 9.0),
                lambda F, k=k: v3(F, 0.0, 0.16 * F.We[:, k], 0.0))
            add("cheekSquint" + sfx, "normal", G(side * (ue + 6.0), 12.0, 14.0, 9.0),
                lambda F, k=k: 0.06 * F.We[:, k])
            add("eyeSquint" + sfx, "tangent", G(side * (ue + 2.0), 18.0, 11.0, 6.0),
                lambda F, k=k: v3(F, 0.0, 0.06 * F.We[:, k], 0.0))
            # Mouth corners (scaled by the mouth width Wm).
            corner = G(side * uc, vm, 0.42 * uc, 0.46 * uc)
            add("mouthSmile" + sfx, "world", corner,
                lambda F, s=side: v3(F, s * 0.14 * F.Wm, 0.15 * F.Wm, 0.0))
            add("mouthSmile" + sfx, "world", corner,
                lambda F: v3(F, 0.0, 0.0, -0.05 * F.Wm))
            add("mouthSmile" + sfx, "normal", G(side * (uc + 12.0), vm + 16.0, 14.0, 12.0),
                lambda F: 0.07 * F.Wm)
            add("mouthSmile" + sfx, "world", G(side * (uc + 12.0), vm + 16.0, 14.0, 12.0),
                lambda F: v3(F, 0.0, 0.06 * F.Wm, 0.0))
            add("mouthFrown" + sfx, "world", G(side * uc, vm, 9.0, 9.0),
                lambda F, s=side: v3(F, s * 0.03 * F.Wm, -0.13 * F.Wm, 0.0))
            add("mouthFrown" + sfx, "world", G(side * (uc + 4.0), vm - 12.0, 10.0, 10.0),
                lambda F, s=side: v3(F, s * 0.02 * F.Wm, -0.06 * F.Wm, 0.0))
            add("mouthDimple" + sfx, "world", G(side * uc, vm, 7.0, 7.0),
                lambda F, s=side: v3(F, s * 0.06 * F.Wm, 0.01 * F.Wm, 0.0))
            add("mouthDimple" + sfx, "world", G(side * uc, vm, 7.0, 7.0),
                lambda F: v3(F, 0.0, 0.0, -0.05 * F.Wm))
            add("mouthDimple" + sfx, "normal", G(side * (uc + 9.0), vm + 1.0, 4.0, 4.0),
                lambda F: -0.03 * F.Wm)
            add("mouthStretch" + sfx, "world", G(side * uc, vm, 10.0, 10.0),
                lambda F, s=side: v3(F, s * 0.13 * F.Wm, -0.07 * F.Wm, 0.0))
            add("mouthStretch" + sfx, "world", G(side * uc, vm, 10.0, 10.0),
                lambda F: v3(F, 0.0, 0.0, -0.03 * F.Wm))
            add("mouthStretch" + sfx, "world", low_lip * G(side * 0.4 * uc, vm - 4.0, 12.0, 8.0),
                lambda F: v3(F, 0.0, -0.05 * F.Wm, 0.0))
            lowside = low_lip * G(side * 0.44 * uc, vm - 4.0, 0.56 * uc, 8.0)
            add("mouthLowerDown" + sfx, "world", lowside,
                lambda F: v3(F, 0.0, -0.12 * F.Wm, 0.0))
            add("mouthLowerDown" + sfx, "world", lowside,
                lambda F: v3(F, 0.0, 0.0, 0.02 * F.Wm))
            upside = up_lip * G(side * 0.44 * uc, vm + 4.0, 0.56 * uc, 9.0)
            add("mouthUpperUp" + sfx, "world", upside,
                lambda F: v3(F, 0.0, 0.11 * F.Wm, 0.0))
            add("mouthUpperUp" + sfx, "world", upside,
                lambda F: v3(F, 0.0, 0.0, 0.02 * F.Wm))
            add("mouthUpperUp" + sfx, "world", G(side * 20.0, -12.0, 8.0, 8.0),
                lambda F: v3(F, 0.0, 0.04 * F.Wm, 0.0))
            press = G(side * 0.5 * uc, vm, 0.6 * uc, 8.0)
            add("mouthPress" + sfx, "scale", press, lambda F: v3(F, 0.0, -0.35, 0.0),
                lambda F, k=k: F.lip_side[:, k])
            add("mouthPress" + sfx, "world", press, lambda F: v3(F, 0.0, 0.0, -0.03 * F.Wm))
            # Nose.
            add("noseSneer" + sfx, "world", G(side * 12.0, -6.0, 7.0, 9.0),
                lambda F: v3(F, 0.0, 0.12 * F.Ln, 0.0))
            add("noseSneer" + sfx, "world", G(side * 16.0, -18.0, 9.0, 8.0),
                lambda F: v3(F, 0.0, 0.07 * F.Ln, 0.0))
            add("noseSneer" + sfx, "normal", G(side * 9.0, 12.0, 5.0, 8.0),
                lambda F: 0.04 * F.Ln)
            add("noseSneer" + sfx, "world", G(side * (ue - 19.0), 47.0, 7.0, 6.0),
                lambda F: v3(F, 0.0, -0.03 * F.Ln, 0.0))
        lips = G(0.0, vm, 0.9 * uc, 10.0)
        add("mouthPucker", "scale", G(0.0, vm, 1.2 * uc, 12.0), lambda F: v3(F, -0.40, -0.08, 0.0),
            lambda F: F.mouth_center)
        add("mouthPucker", "world", G(0.0, vm, 0.8 * uc, 9.0),
            lambda F: v3(F, 0.0, 0.0, 0.20 * F.Wm))
        add("mouthFunnel", "world", G(0.0, vm, uc, 10.0), lambda F: v3(F, 0.0, 0.0, 0.12 * F.Wm))
        add("mouthFunnel", "scale", G(0.0, vm, 1.1 * uc, 11.0), lambda F: v3(F, -0.22, 0.0, 0.0),
            lambda F: F.mouth_center)
        add("mouthFunnel", "world", up_lip * G(0.0, vm + 3.0, 0.7 * uc, 6.0),
            lambda F: v3(F, 0.0, 0.06 * F.Wm, 0.03 * F.Wm))
        add("mouthFunnel", "world", low_lip * G(0.0, vm - 3.0, 0.7 * uc, 6.0),
            lambda F: v3(F, 0.0, -0.07 * F.Wm, 0.03 * F.Wm))
        add("mouthClose", "scale", lips, lambda F: v3(F, 0.0, -0.12, 0.0), lambda F: F.lip_center)
        add("mouthClose", "world", lips, lambda F: v3(F, 0.0, 0.0, -0.02 * F.Wm))
        add("mouthRollLower", "world", low_lip * G(0.0, vm - 4.0, 0.9 * uc, 5.0),
            lambda F: v3(F, 0.0, 0.05 * F.Wm, -0.07 * F.Wm))
        add("mouthRollUpper", "world", up_lip * G(0.0, vm + 4.0, 0.9 * uc, 5.0),
            lambda F: v3(F, 0.0, -0.05 * F.Wm, -0.06 * F.Wm))
        add("mouthShrugLower", "world", low_lip * G(0.0, vm - 10.0, 0.8 * uc, 12.0),
            lambda F: v3(F, 0.0, 0.08 * F.Wm, 0.0))
        add("mouthShrugLower", "world", low_lip * G(0.0, vm - 10.0, 0.8 * uc, 12.0),
            lambda F: v3(F, 0.0, 0.0, 0.04 * F.Wm))
        add("mouthShrugUpper", "world", up_lip * G(0.0, vm + 5.0, 0.8 * uc, 7.0),
            lambda F: v3(F, 0.0, 0.06 * F.Wm, 0.0))
        add("mouthShrugUpper", "world", up_lip * G(0.0, vm + 5.0, 0.8 * uc, 7.0),
            lambda F: v3(F, 0.0, 0.0, 0.03 * F.Wm))
        add("jawForward", "world", self._w_jaw_side, lambda F: v3(F, 0.0, 0.0, 0.05 * F.Fw))
        self._terms = terms
        self._mouth_skin = G(0.0, vm - 3.0, 22.0, 14.0)
        self._mouth_support = np.flatnonzero(self._mouth_skin > _FALLOFF_CUT)
        self._jaw_support = np.flatnonzero(wj > 0)
        self._jaw_side_support = np.flatnonzero(self._w_jaw_side > 0)
        self._close_skin = wj * G(0.0, vm, 30.0, 10.0)

    # ------------------------------------------------------------------ regions

    def _build_regions(self) -> None:
        """Parts from landmark polygons in the unwrapped template plane (u, v) (arc lengths)."""
        lm = self.landmarks
        pts = np.stack([self._u, self._v], axis=1)

        def signed_distance(poly):
            q = np.stack([self._u[poly], self._v[poly]], axis=1)
            a = q
            b = np.roll(q, -1, axis=0)
            ab = b - a
            ap = pts[:, None, :] - a[None, :, :]
            t = np.clip((ap * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
            d = np.linalg.norm(ap - t[..., None] * ab, axis=-1).min(axis=1)
            # Even-odd rule.
            x, y = pts[:, 0, None], pts[:, 1, None]
            cond = (a[None, :, 1] > y) != (b[None, :, 1] > y)
            xint = a[None, :, 0] + (y - a[None, :, 1]) * ab[None, :, 0] / np.where(
                ab[None, :, 1] == 0, 1e-12, ab[None, :, 1])
            inside = (cond & (x < xint)).sum(axis=1) % 2 == 1
            return np.where(inside, -d, d)

        polys = {
            1: ([lm[[27, 35, 34, 33, 32, 31]]], 5.0),
            2: ([lm[[17, 18, 19, 20, 21, 39, 40, 41, 36]],
                 lm[[22, 23, 24, 25, 26, 45, 46, 47, 42]]], 5.0),
            3: ([lm[48:60]], 6.0),
        }
        score = np.full((len(pts), 4), np.inf)
        for label, (poly_list, margin) in polys.items():
            sd = np.min([signed_distance(p) for p in poly_list], axis=0)
            score[:, label] = np.where(sd < margin, sd - margin, np.inf)
        best = np.argmin(score, axis=1)
        best[~np.isfinite(score.min(axis=1))] = 0
        regions = np.concatenate([best, np.full(2 * self._n_cap, 2)]).astype(np.int16)
        self.regions = regions

    # ------------------------------------------------------------------ identity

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

    # ------------------------------------------------------------------ expressions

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

    def _displacements(self, surf0, F, w) -> np.ndarray:
        """Sum of the displacement terms of the expressions used in the batch, (B, n, 3).

        Per kind, the active terms' falloffs form a matrix (n, H) multiplied with their weighted
        amplitudes (H, B x 3); samples whose weight is 0 get exact zeros. Work is done in the
        (n, B, 3) layout.
        """
        b, n = surf0.shape[:2]
        active = [t for t in self._terms if np.any(w[:, t[0]] != 0)]
        if not active:
            return np.zeros((b, n, 3))
        groups: dict[str, list] = {"tangent": [], "normal": [], "world": [], "scale": []}
        for t in active:
            groups[t[1]].append(t)

        def falloffs(terms):
            m = np.zeros((n, len(terms)))
            for h, t in enumerate(terms):
                m[t[2], h] = t[3]
            return m

        def vectors(terms):
            return np.stack([np.broadcast_to(t[4](F), (b, 3)) * w[:, t[0], None]
                             for t in terms], axis=0)                     # (H, B, 3)

        def apply(m, a):
            return (m @ a.reshape(len(a), b * 3)).reshape(n, b, 3)

        disp = np.zeros((n, b, 3))
        normals = None
        if groups["tangent"] or groups["normal"]:
            normals = self._normals(surf0, layout="nb")
        if groups["world"]:
            disp += apply(falloffs(groups["world"]), vectors(groups["world"]))
        if groups["tangent"]:
            d = apply(falloffs(groups["tangent"]), vectors(groups["tangent"]))
            disp += d - _dot3(d, normals)[..., None] * normals
        if groups["normal"]:
            amp = np.stack([np.broadcast_to(t[4](F), (b,)) * w[:, t[0]]
                            for t in groups["normal"]], axis=0)             # (H, B)
            disp += (falloffs(groups["normal"]) @ amp)[..., None] * normals
        if groups["scale"]:
            m = falloffs(groups["scale"])
            k = vectors(groups["scale"])
            ctr = np.stack([t[5](F) for t in groups["scale"]], axis=0)     # (H, B, 3)
            disp += apply(m, k) * surf0.transpose(1, 0, 2) - apply(m, k * ctr)
        return disp.transpose(1, 0, 2)

    def _rotations(self, surf, F, w) -> np.ndarray:
        """Jaw opening (with mouthClose's counter-rotation of the lower lip), jaw sideways and
        mouth sideways: skinned rotations, each only where its angle is non-zero."""
        b = len(surf)
        wj = self._w_jaw
        sel_jaw = self._jaw_support
        y_axis = np.broadcast_to(np.array([0.0, 1.0, 0.0]), (b, 3))
        jaw_open = w[:, _EXP["jawOpen"]]
        close = np.minimum(w[:, _EXP["mouthClose"]], 1.0)
        jaw_side = w[:, _EXP["jawLeft"]] - w[:, _EXP["jawRight"]]
        mouth_side = w[:, _EXP["mouthLeft"]] - w[:, _EXP["mouthRight"]]
        radius = 0.45 * F.Fw
        mouth_pivot = F.mouth_center - np.stack([np.zeros(b), np.zeros(b), radius], axis=1)
        steps = (
            (jaw_open, sel_jaw, F.hinge, F.hinge_axis,
             lambda r: _JAW_ANGLE * (F.Wm[r] / self._wm0 * jaw_open[r])[:, None] * (
                 wj[sel_jaw][None] - 0.8 * close[r, None] * self._close_skin[sel_jaw][None])),
            (jaw_side, self._jaw_side_support, F.hinge, y_axis,
             lambda r: _JAW_SIDE_ANGLE * jaw_side[r, None]
             * self._w_jaw_side[self._jaw_side_support][None]),
            (mouth_side, self._mouth_support, mouth_pivot, y_axis,
             lambda r: (0.2 * F.Wm[r] / radius[r] * mouth_side[r])[:, None]
             * self._mouth_skin[self._mouth_support][None]),
        )
        for driver, sel, pivot, axis, angle_fn in steps:
            rows = np.flatnonzero(driver != 0)
            if not len(rows):
                continue
            idx = (rows[:, None], sel[None, :])
            surf = surf.copy()
            surf[idx] = _rotate_about(surf[idx], pivot[rows], axis[rows], angle_fn(rows))
        return surf

    def _eyelids(self, surf, eye: _Eye, lid, w, sfx) -> np.ndarray:
        """Rotate the lids about the eyeball's lateral axis; closures saturate at touching."""
        blink = np.minimum(w[:, _EXP["eyeBlink" + sfx]], 1.0)
        squint = np.minimum(w[:, _EXP["eyeSquint" + sfx]], 1.0)
        wide = w[:, _EXP["eyeWide" + sfx]]
        down = w[:, _EXP["eyeLookDown" + sfx]]
        up = w[:, _EXP["eyeLookUp" + sfx]]
        cheek = np.minimum(w[:, _EXP["cheekSquint" + sfx]], 1.0)
        c_up = 0.78 * blink + 0.08 * squint + 0.32 * down - 0.40 * wide - 0.20 * up
        c_low = 0.26 * blink + 0.38 * squint + 0.12 * cheek + 0.05 * up - 0.05 * down - 0.08 * wide
        if not (np.any(c_up != 0) or np.any(c_low != 0)):
            return surf
        total = c_up + c_low
        # Soft saturation of the total closure at 1 (the margins touching): x for x <= 0.9.
        sat = np.where(total > 0.9, 1.0 - 0.1 * np.exp(-(total - 0.9) / 0.1), total)
        factor = np.where(total > 0.9, sat / np.where(total > 0, total, 1.0), 1.0)
        c_up, c_low = c_up * factor, c_low * factor
        # Opening angle per slit column, from the identity's neutral margins (before expressions
        # move them) - here from the current surface, whose margins only the lids move.
        _, eu, zu = self._local(surf[:, lid["upper_margin"]], eye)
        _, el, zl = self._local(surf[:, lid["lower_margin"]], eye)
        alpha = np.arctan2(eu, zu) - np.arctan2(el, zl)                      # (B, cols)
        out = surf.copy()
        for sel, wv, m, c, sign in ((lid["sel_up"], lid["w_up"], lid["m_up"], c_up, -1.0),
                                    (lid["sel_low"], lid["w_low"], lid["m_low"], c_low, 1.0)):
            if not np.any(c != 0):
                continue
            ang = sign * c[:, None] * (alpha @ m.T) * wv[None]                # (B, S)
            _, eta, zeta = self._local(surf[:, sel], eye)
            # Turn the direction angle atan2(eta, zeta) by ang: exactly no move where ang = 0.
            sin, cos1 = np.sin(ang), np.cos(ang) - 1.0
            d_eta = eta * cos1 + zeta * sin
            d_zeta = zeta * cos1 - eta * sin
            out[:, sel] = surf[:, sel] + d_eta[..., None] * eye.up[:, None] + d_zeta[..., None] \
                * eye.fwd[:, None]
        return out
