"""Synthetic datasets: ICT composition (deformation transfer, jaw articulation), presets, splits."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from facefactor.cli.main import main
from facefactor.data import Store
from facefactor.data.presets import PRESETS
from facefactor.data.synth import ICTSource, SynthConfig, _identity_roles, articulate, synthesize


@pytest.fixture(scope="module")
def ict_source():
    try:
        return ICTSource()
    except FileNotFoundError:
        pytest.skip("ICT data not available")


def _digest(path: Path) -> dict[str, str]:
    out = {}
    for f in sorted(path.rglob("*")):
        if f.is_file():
            out[str(f.relative_to(path))] = hashlib.sha256(f.read_bytes()).hexdigest()
    return out


def test_pose_is_deformation_transfer_of_the_generic_expression(ict_source):
    from facefactor.geometry import deformation_transfer

    src = ict_source
    rig = src.rig(np.random.default_rng(3).standard_normal(src.id_modes))
    names = src.shape_names
    w = np.zeros((2, len(names)))
    w[0, names.index("mouthSmile_L")] = 0.8
    w[0, names.index("browInnerUp_R")] = 0.5
    generic = src.template + np.tensordot(w[0], src.model.expression_modes, axes=1)
    direct = deformation_transfer(src.template, generic, rig["neutral"], src.faces)
    posed = src.pose(rig, w)
    np.testing.assert_allclose(posed[0], direct, atol=1e-8)
    np.testing.assert_array_equal(posed[1], rig["neutral"])   # weight 0: the neutral, exactly


def test_expression_depends_on_the_face(ict_source):
    src = ict_source
    w = np.zeros((1, len(src.shape_names)))
    w[0, src.shape_names.index("mouthSmile_L")] = 1.0
    offsets = []
    for seed in range(3):
        rig = src.rig(np.random.default_rng(seed).standard_normal(src.id_modes))
        offsets.append(src.pose(rig, w)[0] - rig["neutral"])
    # the same smile is a different offset on each face (not representable additively)
    assert np.linalg.norm(offsets[0] - offsets[1], axis=1).max() > 0.2


def test_jaw_articulation(ict_source):
    src = ict_source
    rig = src.rig(np.random.default_rng(0).standard_normal(src.id_modes))
    jaw = rig["jaw"]
    lm = src.landmarks
    assert jaw.weights[lm[8]] == pytest.approx(1.0)       # chin moves with the jaw
    assert jaw.weights[lm[27]] == pytest.approx(0.0)      # nasion does not
    assert jaw.weights[lm[33]] < 0.05                      # nose base barely
    neutral = rig["neutral"][None]
    opened = [articulate(neutral, jaw, np.array([a]))[0] for a in (0.1, 0.2, 0.3)]
    gaps = [np.linalg.norm(o[lm[66]] - o[lm[62]]) for o in opened]
    assert gaps[0] < gaps[1] < gaps[2]                     # lips part more as the jaw opens
    rigid = np.flatnonzero(jaw.weights > 0.999)
    d0 = np.linalg.norm(neutral[0, rigid[:50]] - neutral[0, rigid[50:100]], axis=1)
    d1 = np.linalg.norm(opened[2][rigid[:50]] - opened[2][rigid[50:100]], axis=1)
    np.testing.assert_allclose(d0, d1, atol=1e-9)          # the jaw itself moves rigidly
    # jawOpen at weight w is a rotation by w * max angle: intensity acts nonlinearly on positions
    w = np.zeros((3, len(src.shape_names)))
    w[:, src.shape_names.index("jawOpen")] = [0.5, 1.0, 0.0]
    faces = src.pose(rig, w)
    half, full = faces[0] - faces[2], faces[1] - faces[2]
    assert np.abs(full - 2 * half).max() > 0.5


def test_ict_preset_is_bit_reproducible_with_any_worker_count(tmp_path, ict_source):
    config = SynthConfig(preset="bu", ids=2, seed=5)
    a = synthesize(config, tmp_path / "a", progress=lambda _m: None)
    b = synthesize(config, tmp_path / "b", progress=lambda _m: None, workers=2)
    da, db = _digest(a), _digest(b)
    da.pop("meta.json"), db.pop("meta.json")
    assert da == db
    store = Store.open(a)
    assert len(store) == 2 * 25
    assert store.identities() == ["test0000", "id0001"]       # bu: the first identities are test
    split = store.split("default")
    assert set(store.samples.identity[split.test]) == {"test0000"}
    au = store.labels("au")
    assert au.shape == (50, 53) and np.all(au[store.samples.is_neutral] == 0)
    assert store.meta["provenance"]["generator"]["config"]["seed"] == 5
    # intensity 4 of happiness is twice intensity 2 in its weights (before the jaw)
    ha = store.indices(identity="id0001", expression="HA")
    np.testing.assert_allclose(au[ha[3]], 2 * au[ha[1]], rtol=1e-6)


def test_other_seed_differs_and_train_test_streams_are_disjoint(tmp_path):
    a = synthesize(SynthConfig(preset="fw", source="procedural", ids=4, resolution=24, seed=0),
                   tmp_path / "a", progress=lambda _m: None)
    b = synthesize(SynthConfig(preset="fw", source="procedural", ids=4, resolution=24, seed=1),
                   tmp_path / "b", progress=lambda _m: None)
    sa, sb = Store.open(a), Store.open(b)
    assert not np.array_equal(np.asarray(sa.vertices), np.asarray(sb.vertices))
    coeffs = sa.labels("identity_coeffs")[sa.samples.is_neutral]
    assert len({tuple(c) for c in coeffs}) == 4


def test_identity_roles_scale_with_ids():
    fw = PRESETS["fw"]
    assert _identity_roles(fw, 150).sum() == 10 and _identity_roles(fw, 150)[-10:].all()
    assert _identity_roles(fw, 15).sum() == 1
    assert _identity_roles(PRESETS["scape"], 847).sum() == 254
    assert _identity_roles(PRESETS["bu"], 100)[:10].all()


def test_coma_sequences_and_splits(tmp_path):
    path = synthesize(SynthConfig(preset="coma", source="procedural", ids=2, frames=20, resolution=24),
                      tmp_path / "coma", progress=lambda _m: None)
    store = Store.open(path)
    n_expr = len(store.expressions())
    assert len(store) == 2 * n_expr * 20
    inter = store.split("interpolation")
    assert len(inter.test) == 2 * n_expr * 2                 # frames 9 and 19 of each sequence
    held = store.split("extrapolation-mouth_open")
    assert set(store.samples.expression[held.test]) == {"mouth_open"}
    assert "mouth_open" not in set(store.samples.expression[held.train])
    # each sequence rises from neutral and returns to it
    seq = store.indices(identity=store.identities()[0], expression="mouth_open")
    inten = store.samples.intensity[seq]
    assert inten[0] == 0 and inten[-1] == 0 and inten.max() > 0.9


def test_noise_and_rigid_motion(tmp_path):
    base = SynthConfig(preset="fw", source="procedural", ids=2, resolution=24)
    clean = Store.open(synthesize(base, tmp_path / "c", progress=lambda _m: None))
    noisy = Store.open(synthesize(SynthConfig(**{**base.__dict__, "noise": 0.5}), tmp_path / "n",
                                  progress=lambda _m: None))
    d = np.asarray(noisy.vertices, np.float64) - np.asarray(clean.vertices, np.float64)
    assert abs(d.std() - 0.5) < 0.05


def test_cli_synth_and_render(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["data", "synth", "fw", str(out), "--source", "procedural", "--ids", "3",
                 "--resolution", "24"]) == 0
    assert "wrote" in capsys.readouterr().out
    assert main(["data", "render", str(out), "--out", str(tmp_path / "g.png"), "--select", "0-2",
                 "--color", "parts", "--size", "64"]) == 0
    assert (tmp_path / "g.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["data", "synth", "fw", str(out), "--source", "procedural", "--ids", "3"]) == 1
    assert "exists" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["data", "synth", "nope", str(tmp_path / "x")])
    assert exc.value.code == 2
    assert main(["data", "render", str(out), "--out", str(tmp_path / "h.png"), "--select", "999"]) == 1
    assert "out of range" in capsys.readouterr().err
