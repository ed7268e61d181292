"""``fit`` and ``facefactor fit`` with trained runs of the nonlinear methods (DR-VAE, VAE-GAN,
SAE-cGAN; tiny configs trained here on a procedural store) and with an implicit model (parts-sdf,
which fits its codes to the scan's points and extracts a mesh)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from facefactor.apps.fit import fit
from facefactor.cli.main import main
from facefactor.data import Store
from facefactor.data.scans import make_raw_scan
from facefactor.geometry.sampling import MeshProjector
from facefactor.io import read_mesh
from facefactor.models import load_model

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
# the tiny configs, shortened further: the test needs a trained decoder, not a good one
SHORT = {"dr-vae": ["epochs=2"], "vae-gan": ["epochs=3", "dis_pretrain_epochs=1"],
         "sae-cgan": ["epochs=10", "gan_epochs=2"]}

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def store_path(tmp_path_factory, one_torch_thread) -> Path:
    from facefactor.data.synth import SynthConfig, synthesize

    path = tmp_path_factory.mktemp("fit_trained") / "store"
    synthesize(SynthConfig(preset="bu", source="procedural", ids=6, resolution=24), path, progress=lambda m: None)
    return path


@pytest.fixture(scope="module")
def runs(store_path, tmp_path_factory) -> dict[str, Path]:
    from facefactor.workflow import train_run

    root = tmp_path_factory.mktemp("fit_trained_runs")
    return {m: train_run(m, store_path, root / m, config_yaml=CONFIGS / f"{m}-tiny.yaml", overrides=o, seed=0)
            for m, o in SHORT.items()}


def _scan(store: Store, seed: int = 0):
    i = int(store.split("default").test[seed])
    truth = np.asarray(store.vertices[i], dtype=np.float64)
    sc = make_raw_scan(truth, store.faces, n_points=4000, landmarks=store.landmarks, seed=i, max_rotation=10.0,
                       max_translation=20.0)
    return truth, sc


def _scan_distance(verts: np.ndarray, faces: np.ndarray, points: np.ndarray) -> float:
    """Mean distance of the scan points to the surface ``verts`` (a naive reference)."""
    return float(np.linalg.norm(MeshProjector(verts, faces).project(points).points - points, axis=1).mean())


@pytest.mark.parametrize("method", sorted(SHORT))
def test_fit_of_a_trained_nonlinear_model_beats_the_mean_face(method, runs, store_path, tmp_path, capsys) -> None:
    store = Store.open(store_path)
    model = load_model(runs[method]).eval()
    truth, sc = _scan(store)
    res = fit(model, sc, landmarks=sc.landmarks, landmark_indices=store.landmarks)
    assert res.vertices.shape == truth.shape and np.all(np.isfinite(res.vertices))
    mean = store.mean_face(store.split("default").train)
    d_fit = _scan_distance(res.vertices, store.faces, sc.points)
    d_mean = _scan_distance(sc.to_scan(mean), store.faces, sc.points)  # the mean face in the true pose
    assert d_fit < 0.85 * d_mean, (d_fit, d_mean)
    assert res.residuals.mean() == pytest.approx(d_fit, rel=0.05)
    # the CLI on the same run writes every output, the codes of every kind the model has
    np.savetxt(tmp_path / "scan.xyz", sc.points)
    np.savetxt(tmp_path / "scan.lmk.txt", sc.landmarks)
    code = main(["fit", str(runs[method]), str(tmp_path / "scan.xyz"), "--landmarks", str(tmp_path / "scan.lmk.txt"),
                 "--out", str(tmp_path / "fit")])
    assert code == 0, capsys.readouterr().err
    doc = json.loads((tmp_path / "fit" / "codes.json").read_text())
    assert set(doc["codes"]) == set(res.codes.tensors())
    assert read_mesh(tmp_path / "fit" / "fitted.obj").vertices.shape == truth.shape
    assert torch.is_tensor(res.codes.tensors()["identity"])


def test_fit_cli_with_an_implicit_model(store_path, tmp_path_factory, tmp_path, capsys) -> None:
    """parts-sdf (tiny): ``facefactor fit RUN SCAN`` fits its codes to the scan's points and writes
    the extracted surface (its own topology), closer to the scan than the prior-mean surface."""
    from facefactor.workflow import train_run

    run = train_run("parts-sdf", store_path, tmp_path_factory.mktemp("fit_sdf") / "run",
                    config_yaml=CONFIGS / "parts-sdf-tiny.yaml", overrides=["train.epochs=3"], seed=0)
    store = Store.open(store_path)
    truth, sc = _scan(store)
    np.savetxt(tmp_path / "scan.xyz", sc.points)
    code = main(["fit", str(run), str(tmp_path / "scan.xyz"), "--iterations", "20", "--out", str(tmp_path / "fit")])
    out = capsys.readouterr()
    assert code == 0, out.err
    assert "20 iterations" in out.out and "\n" not in out.out.strip()
    mesh = read_mesh(tmp_path / "fit" / "fitted.obj")
    assert mesh.faces.shape[1] == 3 and mesh.vertices.shape[0] != truth.shape[0]
    model = load_model(run).eval()
    doc = json.loads((tmp_path / "fit" / "codes.json").read_text())
    assert {k: len(v) for k, v in doc["codes"].items()} == {k: int(v.shape[-1]) for k, v in
                                                            model.dict_to_codes({k: model.get_buffer(
                                                                f"code_mean_{k}")[None] for k in
                                                                model.code_sizes}).tensors().items()}
    d_fit = _scan_distance(mesh.vertices, mesh.faces, sc.points)
    assert np.load(tmp_path / "fit" / "residuals.npy").mean() == pytest.approx(d_fit, rel=0.05)
    mv, mf = model.extract_mesh(model.dict_to_codes({k: model.get_buffer(f"code_mean_{k}")[None]
                                                     for k in model.code_sizes}), resolution=96)
    assert d_fit < _scan_distance(sc.to_scan(mv), mf, sc.points)  # the prior-mean surface, true pose
    with pytest.raises(ValueError, match="implicit"):
        fit(model, sc, landmarks=sc.landmarks, landmark_indices=store.landmarks)
