"""Tests of the built-in procedural face (facefactor.data.procedural)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from facefactor.data.procedural import (
    EXPRESSION_NAMES,
    NAMED_IDENTITY_PARAMETERS,
    REGION_NAMES,
    ProceduralFace,
)

_REPO = Path(__file__).resolve().parents[2]

# Multi-PIE 68 landmarks: index -> index of the mirrored point.
_MIRROR_68 = (
    list(range(16, -1, -1)) + list(range(26, 16, -1)) + [27, 28, 29, 30] + [35, 34, 33, 32, 31]
    + [45, 44, 43, 42, 47, 46] + [39, 38, 37, 36, 41, 40]
    + [54, 53, 52, 51, 50, 49, 48, 59, 58, 57, 56, 55] + [64, 63, 62, 61, 60, 67, 66, 65]
)


@pytest.fixture(scope="module")
def model() -> ProceduralFace:
    return ProceduralFace()


@pytest.fixture(scope="module")
def ids(model) -> np.ndarray:
    return model.sample_identity(24, np.random.default_rng(7))


def _weights(model, **named) -> np.ndarray:
    w = np.zeros(model.n_expression)
    for name, value in named.items():
        w[model.expression_names.index(name)] = value
    return w


def _areas(verts, faces):
    e1 = verts[..., faces[:, 1], :] - verts[..., faces[:, 0], :]
    e2 = verts[..., faces[:, 2], :] - verts[..., faces[:, 0], :]
    return 0.5 * np.linalg.norm(np.cross(e1, e2), axis=-1)


def _face_normals(verts, faces):
    n = np.cross(verts[..., faces[:, 1], :] - verts[..., faces[:, 0], :],
                 verts[..., faces[:, 2], :] - verts[..., faces[:, 0], :])
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


# ----------------------------------------------------------------------------- structure


def test_shapes_and_dtypes(model):
    v = model.n_vertices
    assert 2000 <= v <= 3000
    assert model.template.shape == (v, 3) and model.template.dtype == np.float64
    assert model.faces.ndim == 2 and model.faces.shape[1] == 3 and model.faces.dtype == np.int64
    assert model.landmarks.shape == (68,) and model.landmarks.dtype == np.int64
    assert model.regions.shape == (v,) and model.regions.dtype == np.int16
    assert model.region_names == REGION_NAMES == ("rest", "nose", "eyes", "mouth")
    assert model.mirror_index.shape == (v,) and model.jaw_weights.shape == (v,)
    assert len(NAMED_IDENTITY_PARAMETERS) >= 10
    assert model.identity_names[: len(NAMED_IDENTITY_PARAMETERS)] == NAMED_IDENTITY_PARAMETERS
    assert model.n_identity == len(NAMED_IDENTITY_PARAMETERS) + 20
    assert len(model.expression_names) == model.n_expression == 53
    assert model.neutral(np.zeros(model.n_identity)).shape == (v, 3)
    assert model.neutral(np.zeros((2, model.n_identity))).shape == (2, v, 3)
    assert model.face(np.zeros(model.n_identity), np.zeros(53)).shape == (v, 3)
    assert model.face(np.zeros((3, model.n_identity)), np.zeros(53)).shape == (3, v, 3)


def test_template_dimensions(model):
    t = model.template
    lm = t[model.landmarks]
    width, height = np.ptp(t[:, 0]), np.ptp(t[:, 1])
    assert 130 < width < 160 and 140 < height < 165
    assert abs(t[:, 0].mean()) < 1e-9                      # symmetric about x = 0
    tip = lm[30]
    assert tip[2] == pytest.approx(t[:, 2].max())           # the nose tip is the front-most point
    assert 24 < tip[2] - lm[39, 2] < 40                     # projects ~25-30 mm past the eyes
    assert 40 < np.linalg.norm(lm[54] - lm[48]) < 60        # mouth width


def test_expression_names_match_ict_vocabulary():
    required = ["jawOpen", "mouthSmile_L", "mouthSmile_R", "mouthFrown_L", "mouthFrown_R",
                "mouthPucker", "mouthFunnel", "browInnerUp_L", "browInnerUp_R", "browOuterUp_L",
                "browOuterUp_R", "browDown_L", "browDown_R", "eyeBlink_L", "eyeBlink_R",
                "cheekPuff_L", "cheekPuff_R", "mouthLeft", "mouthRight", "noseSneer_L",
                "noseSneer_R"]
    assert set(required) <= set(EXPRESSION_NAMES)
    assert len(set(EXPRESSION_NAMES)) == len(EXPRESSION_NAMES)
    path = Path(os.environ.get("FACEFACTOR_ICT",
                               _REPO.parent / "shared" / "data" / "ict-face" / "ict_face.npz"))
    if not path.is_file():
        pytest.skip(f"ICT data not found at {path}")
    with np.load(path) as data:
        ict = [str(n) for n in data["expression_names"]]
    assert list(EXPRESSION_NAMES) == ict


def test_faces_valid_and_no_degenerate_triangles(model, ids):
    f = model.faces
    assert f.min() >= 0 and f.max() < model.n_vertices
    assert not np.any((f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2]))
    assert len(np.unique(np.sort(f, axis=1), axis=0)) == len(f)
    assert np.array_equal(np.unique(f), np.arange(model.n_vertices))   # no isolated vertex
    assert _areas(model.template, f).min() > 0.1
    # Counter-clockwise seen from the front: every face-surface triangle faces +z.
    surface = f.max(axis=1) < model.n_surface
    assert np.all(_face_normals(model.template, f[surface])[:, 2] > 0)
    neutrals = model.neutral(ids)
    assert _areas(neutrals, f).min() > 1e-3
    # No triangle of a sampled identity turns over (> 90 degrees from the template's).
    cos = np.sum(_face_normals(neutrals, f) * _face_normals(model.template, f)[None], axis=-1)
    assert cos.min() > 0.0


def test_every_expression_keeps_triangles(model, ids):
    x = model.face(ids[0], np.eye(model.n_expression))
    assert _areas(x, model.faces).min() > 1e-3
    assert np.all(np.isfinite(x))


def test_landmarks_valid_ordered_and_mirrored(model):
    lm = model.landmarks
    assert len(np.unique(lm)) == 68
    assert lm.min() >= 0 and lm.max() < model.n_surface
    t = model.template[lm]
    mirrored = model.mirror_index[lm]
    assert np.array_equal(mirrored, lm[_MIRROR_68])
    # Multi-PIE order: the subject's right (x < 0) first; jaw goes down to the chin (8).
    assert np.all(t[0:3, 0] < -60) and np.all(np.diff(t[2:9, 0]) > 0) and abs(t[8, 0]) < 1e-9
    assert np.all(np.diff(t[0:9, 1]) < 0)
    assert t[36, 0] < t[39, 0] < 0 < t[42, 0] < t[45, 0]          # eye corners
    assert t[37, 1] > t[41, 1] and t[38, 1] > t[40, 1]              # upper lid above lower lid
    assert t[17, 0] < t[21, 0] < 0 and t[19, 1] > t[37, 1] + 10     # brows above the eyes
    assert t[27, 1] > t[28, 1] > t[29, 1] > t[30, 1] > t[33, 1]     # nose bridge downwards
    assert t[48, 0] < t[60, 0] < 0 < t[64, 0] < t[54, 0]            # mouth corners
    assert t[51, 1] > t[62, 1] > t[66, 1] > t[57, 1]                # lips top to bottom
    assert t[33, 1] > t[51, 1] and t[57, 1] > t[8, 1]


def test_mirror_symmetry(model):
    t = model.template
    assert np.array_equal(model.mirror_index[model.mirror_index], np.arange(model.n_vertices))
    np.testing.assert_allclose(t[model.mirror_index] * [-1, 1, 1], t, atol=1e-9)
    zero = np.zeros(model.n_identity)
    for left, right in (("mouthSmile_L", "mouthSmile_R"), ("eyeBlink_L", "eyeBlink_R"),
                        ("browInnerUp_L", "browInnerUp_R"), ("mouthLeft", "mouthRight"),
                        ("eyeLookIn_L", "eyeLookIn_R"), ("jawLeft", "jawRight")):
        xl = model.face(zero, _weights(model, **{left: 1.0}))
        xr = model.face(zero, _weights(model, **{right: 1.0}))
        np.testing.assert_allclose(xl[model.mirror_index] * [-1, 1, 1], xr, atol=1e-6,
                                   err_msg=f"{left} mirrored != {right}")


def test_left_means_subjects_left(model):
    zero = np.zeros(model.n_identity)
    t = model.template
    for name in ("mouthSmile_L", "browOuterUp_L", "cheekPuff_L", "eyeBlink_L", "noseSneer_L"):
        d = np.linalg.norm(model.face(zero, _weights(model, **{name: 1.0})) - t, axis=1)
        assert d[t[:, 0] > 0].sum() > 5 * d[t[:, 0] < 0].sum(), name
    x = model.face(zero, _weights(model, mouthLeft=1.0))
    assert x[model.landmarks[62], 0] > t[model.landmarks[62], 0] + 5      # mouth moves to +x
    x = model.face(zero, _weights(model, jawLeft=1.0))
    assert x[model.landmarks[8], 0] > t[model.landmarks[8], 0] + 5


def test_regions(model):
    reg = model.regions
    assert set(np.unique(reg)) == {0, 1, 2, 3}
    lm = model.landmarks
    names = model.region_names
    assert names[reg[lm[30]]] == "nose" and names[reg[lm[31]]] == "nose"
    assert names[reg[lm[62]]] == "mouth" and names[reg[lm[48]]] == "mouth"
    assert names[reg[lm[37]]] == "eyes" and names[reg[lm[19]]] == "eyes"
    assert names[reg[lm[0]]] == "rest" and names[reg[lm[8]]] == "rest"
    assert np.all(reg[model.n_surface:] == names.index("eyes"))      # eyeballs
    frac = np.bincount(reg) / len(reg)
    assert np.all(frac[1:] > 0.04) and frac[0] > 0.5
    # Parts are symmetric.
    assert np.array_equal(reg[model.mirror_index], reg)


# ----------------------------------------------------------------------------- determinism


def test_deterministic_and_seeded():
    a, b = ProceduralFace(resolution=32, seed=3), ProceduralFace(resolution=32, seed=3)
    p = a.sample_identity(3, 11)
    w = np.random.default_rng(0).uniform(0, 1, (3, a.n_expression))
    assert a.template.tobytes() == b.template.tobytes()
    assert a.faces.tobytes() == b.faces.tobytes()
    assert a.face(p, w).tobytes() == b.face(p, w).tobytes()
    assert np.array_equal(a.sample_identity(4, 5), b.sample_identity(4, np.random.default_rng(5)))
    c = ProceduralFace(resolution=32, seed=4)
    assert np.array_equal(c.template, a.template)          # the mean face has no random field
    assert not np.allclose(c.neutral(p), a.neutral(p))     # the population differs
    named_only = p.copy()
    named_only[:, len(NAMED_IDENTITY_PARAMETERS):] = 0
    np.testing.assert_allclose(c.neutral(named_only), a.neutral(named_only), atol=1e-12)


def test_sample_identity_is_standard_normal(model):
    p = model.sample_identity(4000, np.random.default_rng(0))
    assert p.shape == (4000, model.n_identity)
    assert np.abs(p.mean(axis=0)).max() < 0.08
    assert np.abs(p.std(axis=0) - 1).max() < 0.08
    with pytest.raises(TypeError, match="rng"):
        model.sample_identity(3, "seed")
    with pytest.raises(ValueError, match="non-negative"):
        model.sample_identity(-1, 0)


def test_batched_equals_single_across_chunks(model):
    p = model.sample_identity(130, np.random.default_rng(2))        # more than one chunk of 128
    rng = np.random.default_rng(3)
    w = rng.uniform(0, 1, (130, model.n_expression)) * (rng.uniform(size=(130, 53)) < 0.15)
    batch = model.face(p, w)
    neutral = model.neutral(p)
    for i in (0, 77, 128, 129):
        np.testing.assert_allclose(batch[i], model.face(p[i], w[i]), atol=1e-9)
        np.testing.assert_allclose(neutral[i], model.neutral(p[i]), atol=1e-12)
    # A single weight vector is broadcast over a batch of identities and vice versa.
    np.testing.assert_allclose(model.face(p[:3], w[5])[1], model.face(p[1], w[5]), atol=1e-9)
    np.testing.assert_allclose(model.face(p[4], w[:3])[2], model.face(p[4], w[2]), atol=1e-9)


def test_zero_weights_give_the_neutral_exactly(model, ids):
    zero = np.zeros((len(ids), model.n_expression))
    assert np.array_equal(model.face(ids, zero), model.neutral(ids))
    assert np.array_equal(model.face(ids[0], zero[0]), model.neutral(ids[0]))
    # Also inside a batch where the other samples do have expressions (compared with the neutral
    # of the same batch: BLAS may sum in another order for another batch size).
    w = zero.copy()
    w[1:, :] = np.random.default_rng(1).uniform(0, 1, (len(ids) - 1, model.n_expression))
    out = model.face(ids, w)
    assert np.array_equal(out[0], model.neutral(ids)[0])
    np.testing.assert_allclose(out[0], model.neutral(ids[0]), atol=1e-9)


# ----------------------------------------------------------------------------- identity


def _identity(model, name, value):
    p = np.zeros(model.n_identity)
    p[model.identity_names.index(name)] = value
    return model.neutral(p)


def _nearest(model, x, y):
    t = model.template[: model.n_surface]
    return int(np.argmin((t[:, 0] - x) ** 2 + (t[:, 1] - y) ** 2))


_IDENTITY_EFFECTS = {
    # name: (feature of a neutral (V, 3), landmarks lm -> float, expected sign)
    "face_width": lambda m, v, lm: lm[16, 0] - lm[0, 0],
    "face_height": lambda m, v, lm: lm[27, 1] - lm[8, 1],
    "jaw_width": lambda m, v, lm: lm[11, 0] - lm[5, 0],
    "chin": lambda m, v, lm: lm[8, 2],
    "cheeks": lambda m, v, lm: v[_nearest(m, 46.0, 5.0), 2],
    "brow_ridge": lambda m, v, lm: lm[19, 2] + lm[24, 2],
    "eye_spacing": lambda m, v, lm: (lm[42, 0] + lm[45, 0] - lm[36, 0] - lm[39, 0]) / 2,
    "eye_size": lambda m, v, lm: np.linalg.norm(lm[45] - lm[42]),
    "eye_height": lambda m, v, lm: lm[37, 1],
    "nose_length": lambda m, v, lm: lm[27, 1] - lm[33, 1],
    "nose_width": lambda m, v, lm: lm[35, 0] - lm[31, 0],
    "nose_projection": lambda m, v, lm: lm[30, 2],
    "nose_bridge": lambda m, v, lm: lm[28, 2],
    "mouth_width": lambda m, v, lm: lm[54, 0] - lm[48, 0],
    "mouth_height": lambda m, v, lm: lm[62, 1],
    "lip_thickness": lambda m, v, lm: lm[51, 1] - lm[57, 1],
}


def test_every_named_parameter_is_tested():
    assert set(_IDENTITY_EFFECTS) == set(NAMED_IDENTITY_PARAMETERS)


@pytest.mark.parametrize("name", NAMED_IDENTITY_PARAMETERS)
def test_identity_parameter_changes_its_feature(model, name):
    feature = _IDENTITY_EFFECTS[name]
    values = []
    for c in (-2.0, 0.0, 2.0):
        v = _identity(model, name, c)
        values.append(feature(model, v, v[model.landmarks]))
    lo, mid, hi = values
    assert lo < mid < hi, f"{name}: {values}"
    assert hi - lo > 1.0, f"{name} moves its feature by only {hi - lo:.2f} mm over 4 sd"


def test_nose_projection_raises_the_tip(model):
    base = model.template[model.landmarks[30], 2]
    tip = _identity(model, "nose_projection", 1.0)[model.landmarks[30], 2]
    assert tip - base == pytest.approx(3.0, abs=0.5)        # 3 mm per standard deviation


# ----------------------------------------------------------------------------- expressions


def test_each_expression_moves_its_part(model):
    x = model.face(np.zeros(model.n_identity), np.eye(model.n_expression))
    d = np.linalg.norm(x - model.template[None], axis=-1)
    reg = model.regions
    names = model.region_names
    for k, name in enumerate(model.expression_names):
        assert d[k].max() > 0.8, f"{name} barely moves ({d[k].max():.2f} mm)"
        part = names[reg[np.argmax(d[k])]]
        if name.startswith(("brow", "eye")):
            assert part == "eyes", (name, part)
        elif name.startswith(("mouth", "jaw")):
            assert part in ("mouth", "rest") and x[k, np.argmax(d[k]), 1] < -15, (name, part)
        elif name.startswith("nose"):
            assert part in ("nose", "mouth"), (name, part)


def test_jaw_open_is_a_rotation_about_the_identity_hinge(model, ids):
    p = ids[3]
    n = model.neutral(p)
    lm = n[model.landmarks]
    x = model.face(p, _weights(model, jawOpen=1.0))
    rigid = np.flatnonzero(model.jaw_weights >= 1.0)
    assert len(rigid) > 200
    # Naive reference: one rotation about the documented hinge by 0.28 rad x Wm / Wm(template).
    span = np.linalg.norm(lm[15] - lm[1])
    hinge = (lm[1] + lm[15]) / 2 + np.array([0.0, -0.05 * span, -0.28 * span])
    axis = (lm[16] - lm[0]) / np.linalg.norm(lm[16] - lm[0])
    tl = model.template[model.landmarks]
    angle = 0.28 * np.linalg.norm(lm[54] - lm[48]) / np.linalg.norm(tl[54] - tl[48])
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rot = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
    expected = (n[rigid] - hinge) @ rot.T + hinge
    np.testing.assert_allclose(x[rigid], expected, atol=1e-9)
    # Distances inside the lower face are preserved, the chin moves down and back.
    i, j = rigid[:100], rigid[100:200]
    np.testing.assert_allclose(np.linalg.norm(x[i] - x[j], axis=1),
                               np.linalg.norm(n[i] - n[j], axis=1), atol=1e-9)
    chin = model.landmarks[8]
    assert x[chin, 1] < n[chin, 1] - 12 and x[chin, 2] < n[chin, 2]
    # The upper face stays.
    upper = np.flatnonzero(model.template[:, 1] > 0)
    np.testing.assert_array_equal(x[upper], n[upper])


def test_jaw_open_opens_the_lips_monotonically_and_nonlinearly(model, ids):
    p = ids[5]
    weights = np.linspace(0, 1, 6)
    x = model.face(p, np.stack([_weights(model, jawOpen=w) for w in weights]))
    lm = model.landmarks
    gap = np.linalg.norm(x[:, lm[66]] - x[:, lm[62]], axis=1)
    assert np.all(np.diff(gap) > 0) and gap[-1] > 15.0
    # A rotation is not linear in the weight: the half-way face is not half the offset.
    half = model.face(p, _weights(model, jawOpen=0.5))
    lin = (x[0] + x[-1]) / 2
    assert np.abs(half - lin).max() > 0.5


def test_expression_offsets_depend_on_the_identity(model, ids):
    """Nonlinearity: offsets differ between identities by more than 0.3 mm (jawOpen)."""
    w = _weights(model, jawOpen=1.0)
    offsets = model.face(ids, w) - model.neutral(ids)
    dev = np.linalg.norm(offsets - offsets.mean(axis=0, keepdims=True), axis=-1).mean()
    assert dev > 0.3
    for name in ("mouthSmile_L", "mouthPucker", "cheekPuff_R", "browInnerUp_L"):
        off = model.face(ids[:8], _weights(model, **{name: 1.0})) - model.neutral(ids[:8])
        assert np.linalg.norm(off - off.mean(axis=0), axis=-1).max() > 0.1, name


def test_blink_closes_the_eye_and_saturates(model, ids):
    lm = model.landmarks
    p = ids[1]
    n = model.neutral(p)
    x = model.face(p, _weights(model, eyeBlink_L=1.0))
    for up, low in ((43, 47), (44, 46)):
        assert np.linalg.norm(n[lm[up]] - n[lm[low]]) > 4.0
        assert np.linalg.norm(x[lm[up]] - x[lm[low]]) < 0.8
    # The other eye stays open, and more than 1 closes no further.
    np.testing.assert_array_equal(x[lm[37]], n[lm[37]])
    np.testing.assert_array_equal(model.face(p, _weights(model, eyeBlink_L=1.5)), x)


def test_closed_eyes_hide_the_eyeballs(model):
    from facefactor.viz import render_mesh

    def eyeball_pixels(w):
        x = model.face(np.zeros(model.n_identity), w)
        colors = np.zeros((model.n_vertices, 3))
        colors[model.n_surface:] = 1.0
        img = render_mesh(x, model.faces, colors=colors, size=(192, 192), light=(0, 0, 1),
                          background=(0, 0, 0))
        return int((img[..., 1] > 120).sum())

    open_px = eyeball_pixels(np.zeros(model.n_expression))
    closed_px = eyeball_pixels(_weights(model, eyeBlink_L=1.0, eyeBlink_R=1.0))
    assert open_px > 100 and closed_px < 0.05 * open_px


def test_gaze_turns_the_cornea(model):
    zero = np.zeros(model.n_identity)
    n = model.template
    x = model.face(zero, _weights(model, eyeLookUp_L=1.0))
    half = (model.n_vertices - model.n_surface) // 2
    right = slice(model.n_surface, model.n_surface + half)
    left = slice(model.n_surface + half, None)
    np.testing.assert_array_equal(x[right], n[right])       # only the left eye turns
    # The most protruding eyeball point (the cornea) moves up.
    assert x[left][np.argmax(x[left, 2]), 1] > n[left][np.argmax(n[left, 2]), 1] + 1
    colors = model.vertex_colors(zero, _weights(model, eyeLookUp_L=1.0))
    assert colors.shape == (model.n_vertices, 3) and 0 <= colors.min() <= colors.max() <= 1


# ----------------------------------------------------------------------------- bad input


def test_bad_input_raises(model):
    zero = np.zeros(model.n_identity)
    with pytest.raises(ValueError, match=r"identity of shape \(36,\)"):
        model.neutral(np.zeros(5))
    with pytest.raises(ValueError, match="NaN"):
        model.neutral(np.full(model.n_identity, np.nan))
    with pytest.raises(ValueError, match=r"expression weights of shape \(53,\)"):
        model.face(zero, np.zeros(10))
    with pytest.raises(ValueError, match="jawOpen"):
        model.face(zero, _weights(model, jawOpen=2.0))
    with pytest.raises(ValueError, match="mouthPucker"):
        model.face(zero, _weights(model, mouthPucker=-0.1))
    with pytest.raises(ValueError, match="batch 3 and expression batch 2"):
        model.face(np.zeros((3, model.n_identity)), np.zeros((2, 53)))
    with pytest.raises(ValueError, match="resolution"):
        ProceduralFace(resolution=8)
    with pytest.raises(TypeError, match="resolution"):
        ProceduralFace(resolution=48.0)
    with pytest.raises(TypeError, match="seed"):
        ProceduralFace(seed="0")
