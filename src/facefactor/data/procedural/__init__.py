"""A built-in procedural face: a parametric face mask with identities, 53 expressions, landmarks
and parts, written from formulas in this package (no third-party data).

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

from facefactor.data.procedural._common import EXPRESSION_NAMES, NAMED_IDENTITY_PARAMETERS, REGION_NAMES
from facefactor.data.procedural.face import ProceduralFace

__all__ = [
    "ProceduralFace",
    "EXPRESSION_NAMES",
    "NAMED_IDENTITY_PARAMETERS",
    "REGION_NAMES",
]
