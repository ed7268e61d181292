"""Constants and small helpers of the procedural face, shared by its modules."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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
