"""Identity and expression regimes of the synthetic data: detailed, manifold, corrective."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from facefactor.data import Store
from facefactor.data.synth import ICTSource, SynthConfig, synthesize
from facefactor.data.synth_regimes import Correctives, identity_floor, rotate_about


def _digest(path: Path) -> dict[str, str]:
    return {str(f.relative_to(path)): hashlib.sha256(f.read_bytes()).hexdigest()
            for f in sorted(path.rglob("*")) if f.is_file()}


def _source(**kw) -> ICTSource:
    try:
        return ICTSource(**kw)
    except FileNotFoundError:
        pytest.skip("ICT data not available")


@pytest.fixture(scope="module")
def detailed():
    return _source(id_modes=100, identity="detailed")


@pytest.fixture(scope="module")
def manifold():
    return _source(id_modes=100, identity="manifold")


def test_rotate_about_matches_rotation_matrices():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(5, 3))
    hinge, axis = rng.normal(size=3), np.array([0.0, 0.6, 0.8])
    angle = rng.uniform(-1, 1, 5)
    out = rotate_about(v, hinge, axis, angle)
    for k in range(5):   # naive reference: the Rodrigues matrix, one vertex at a time
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        R = np.eye(3) + np.sin(angle[k]) * K + (1 - np.cos(angle[k])) * K @ K
        np.testing.assert_allclose(out[k], R @ (v[k] - hinge) + hinge, atol=1e-12)


@pytest.mark.parametrize("identity,expression", [("detailed", "standard"), ("manifold", "standard"),
                                                 ("linear", "corrective")])
def test_every_regime_regenerates_identical_bytes(tmp_path, identity, expression):
    _source()  # skip without ICT
    config = SynthConfig(preset="bu", ids=2, seed=3, identity=identity, expression=expression,
                         id_modes=40 if identity == "linear" else 100)
    a = synthesize(config, tmp_path / "a", progress=lambda _m: None)
    b = synthesize(config, tmp_path / "b", progress=lambda _m: None)
    da, db = _digest(a), _digest(b)
    da.pop("meta.json"), db.pop("meta.json")
    assert da == db and len(da) >= 8                 # every array, label and table, byte for byte
    ma, mb = (json.loads((p / "meta.json").read_text()) for p in (a, b))
    ma["provenance"].pop("created"), mb["provenance"].pop("created")   # the one timestamp
    assert ma == mb
    store = Store.open(a)
    assert store.meta["provenance"]["generator"]["config"]["identity"] == identity
    P = {"detailed": 400, "manifold": 12, "linear": 40}[identity]
    assert store.labels("identity_coeffs").shape == (50, P)


def test_detailed_floor_is_calibrated_and_beyond_the_ict_modes(detailed):
    floor = identity_floor(detailed.neutral, detailed.draw_identity, test=20)
    assert 0.8 <= floor["mean_mm"] <= 1.0
    # without the detail, the 100 ICT modes alone are far easier for the linear model
    ict_only = identity_floor(lambda p: detailed.template + np.tensordot(p[:100], detailed.model.identity_modes, 1),
                              detailed.draw_identity, test=20)
    assert ict_only["mean_mm"] < 0.7 * floor["mean_mm"]
    # the detail lies along the normal of the ICT neutral
    p = detailed.draw_identity(np.random.default_rng(1))
    base = detailed.template + np.tensordot(p[:100], detailed.model.identity_modes, 1)
    from facefactor.geometry.deformation import vertex_normals

    d = detailed.neutral(p) - base
    n = vertex_normals(base, detailed.faces)
    np.testing.assert_allclose(np.linalg.norm(np.cross(d, n), axis=1), 0.0, atol=1e-9)


def test_linear_regime_has_no_floor():
    src = _source(id_modes=40)
    assert identity_floor(src.neutral, src.draw_identity, train=60, test=5)["mean_mm"] < 1e-6


def test_manifold_is_a_smooth_function_of_its_traits_with_a_linear_floor(manifold):
    floor = identity_floor(manifold.neutral, manifold.draw_identity, test=20)
    assert floor["mean_mm"] > 0.7
    z = np.random.default_rng(2).standard_normal(12)
    a, b = manifold.neutral(z), manifold.neutral(z + 1e-4)
    assert 0 < np.abs(a - b).max() < 0.05                  # smooth: a small step moves little
    np.testing.assert_array_equal(a, manifold.neutral(z.copy()))


def test_correctives_are_products_of_co_active_weights():
    src = _source(expression="corrective")
    c: Correctives = src.correctives
    names = src.shape_names
    i, j = names.index("mouthSmile_L"), names.index("mouthSmile_R")
    w = np.zeros((3, len(names)))
    w[0, i] = 1.0                       # one shape alone: no corrective
    w[1, [i, j]] = [0.5, 1.0]
    w[2, [i, j]] = [1.0, 1.0]
    off = c.offsets(w)
    assert np.abs(off[0]).max() == 0.0
    np.testing.assert_allclose(off[2], 2 * off[1], atol=1e-12)   # bilinear in the two weights
    naive = c.gain[i, j] * np.sqrt(np.linalg.norm(src.model.expression_modes[i], axis=1)
                                   * np.linalg.norm(src.model.expression_modes[j], axis=1))[:, None] * c.normals
    np.testing.assert_allclose(off[2], naive, atol=1e-12)
    assert np.abs(off[2]).max() > 0.1


@pytest.mark.parametrize("kw,match", [({"identity": "curved"}, "--identity must be"),
                                      ({"expression": "wild"}, "--expression must be"),
                                      ({"identity": "detailed"}, "uses all 100 ICT identity modes"),
                                      ({"source": "procedural", "identity": "manifold", "id_modes": 100},
                                       "need --source ict"),
                                      ({"identity": "manifold", "id_modes": 100, "traits": 0}, "--traits")])
def test_bad_regime_options(kw, match):
    with pytest.raises(ValueError, match=match):
        SynthConfig(**kw).validate()


def test_cli_rejects_id_modes_with_a_nonlinear_regime(tmp_path, capsys):
    from facefactor.cli.main import main

    code = main(["data", "synth", "fw", str(tmp_path / "s"), "--identity", "manifold", "--id-modes", "40"])
    assert code != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "uses all 100 ICT identity modes" in err[0]
    assert not (tmp_path / "s").exists()
