"""Fitting a model to raw scans (facefactor.apps.fit) and registering them (facefactor.apps.register)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from facefactor.apps.fit import FitConfig, align_scan, code_prior, fit
from facefactor.apps.register import register_scan
from facefactor.data.scans import make_raw_scan
from facefactor.models import CapabilityError
from facefactor.models.linear import LinearConfig, LinearModel

N = 24  # grid side


def surface_faces(n: int = N) -> np.ndarray:
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    return np.concatenate([np.stack([a, a + n, a + 1], 1), np.stack([a + 1, a + n, a + n + 1], 1)]).astype(np.int64)


def surface_family(seed: int = 0, n_id: int = 12, n: int = N) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Smooth face-like height fields (mm): a dome plus random smooth bumps; neutrals + 2 'expressions'."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n), indexing="ij")
    u, v = u.ravel(), v.ravel()
    base = np.stack([60 * u, 70 * v, 35 * np.exp(-(u**2 + v**2))], 1)
    bumps = [np.exp(-((u - cu) ** 2 + (v - cv) ** 2) / 0.15) for cu, cv in rng.uniform(-0.7, 0.7, (6, 2))]
    exps = [np.exp(-((u - 0.0) ** 2 + (v + 0.5) ** 2) / 0.1), np.exp(-((u - 0.4) ** 2 + (v - 0.4) ** 2) / 0.1)]
    verts, ident, neutral = [], [], []
    for i in range(n_id):
        c = rng.normal(scale=4.0, size=len(bumps))
        face = base.copy()
        face[:, 2] += sum(ck * b for ck, b in zip(c, bumps))
        face[:, 0] *= 1 + 0.05 * rng.normal()
        for e in range(3):
            f = face.copy()
            if e:
                f[:, 2] += 5.0 * exps[e - 1] * rng.uniform(0.5, 1.5)
            verts.append(f)
            ident.append(f"id{i}")
            neutral.append(e == 0)
    return np.stack(verts), np.array(ident), np.array(neutral)


@pytest.fixture(scope="module")
def model() -> LinearModel:
    verts, ident, neutral = surface_family()
    cfg = LinearConfig(latent_id=6, latent_exp=2, solver="exact")
    return LinearModel.fit(verts, surface_faces(), ident, neutral, cfg).double().eval()


LANDMARKS = np.array([0, N - 1, N * (N - 1), N * N - 1, N * (N // 2) + N // 2, N * 5 + 7, N * 17 + 15])


def _face(model: LinearModel, seed: int) -> np.ndarray:
    with torch.no_grad():
        return model.decode(model.sample(1, generator=torch.Generator().manual_seed(seed)))[0].numpy()


def test_noiseless_resampled_face_comes_back(model: LinearModel) -> None:
    """A face of the model, resampled to other points, moved and rotated: within 0.2 mm per vertex."""
    truth = _face(model, 3)
    scan = make_raw_scan(truth, surface_faces(), n_points=6000, max_rotation=25, max_translation=40,
                         landmarks=LANDMARKS, seed=1)
    assert not np.allclose(scan.points[:10], truth[:10])  # another sampling, another frame
    res = fit(model, scan.points, landmarks=scan.landmarks, landmark_indices=LANDMARKS)
    err = np.linalg.norm(scan.from_scan(res.vertices) - truth, axis=1)
    assert err.mean() < 0.2, err.mean()
    assert res.residuals.shape == (scan.points.shape[0],)
    assert res.residuals.mean() < 0.1
    # the reported similarity takes model-frame vertices to the scan frame
    np.testing.assert_allclose(res.scale * res.model_vertices @ res.rotation.T + res.translation,
                               res.vertices, atol=1e-9)


def test_affine_decoder_jacobian_once_gives_the_same_fit(model: LinearModel, monkeypatch) -> None:
    """A linear model's Jacobian, computed at the first Gauss-Newton step only (``affine_decode``),
    gives the fit of the Jacobian recomputed at every step."""
    assert LinearModel.affine_decode
    truth = _face(model, 4)
    scan = make_raw_scan(truth, surface_faces(), n_points=3000, noise=0.2, max_rotation=10, seed=3)
    once = fit(model, scan.points, iterations=6)
    monkeypatch.setattr(LinearModel, "affine_decode", False)
    every = fit(model, scan.points, iterations=6)
    np.testing.assert_allclose(once.vertices, every.vertices, atol=1e-6)


def test_bilinear_exact_jacobian_gives_the_central_difference_fit(monkeypatch) -> None:
    """The bilinear model's analytic ``decode_jacobian`` (two contractions of the core) gives the fit
    of the central-difference Jacobian it replaces, and the fit comes back to the face."""
    from facefactor.models.bilinear import BilinearConfig, BilinearModel

    verts, ident, neutral = surface_family(seed=2)
    expr = np.tile(["e0", "e1", "e2"], len(verts) // 3)
    bil = BilinearModel.fit(verts, surface_faces(), ident, expr, neutral,
                            BilinearConfig(latent_id=6, latent_exp=3)).double().eval()
    with torch.no_grad():
        truth = bil.decode(bil.sample(1, generator=torch.Generator().manual_seed(5)))[0].numpy()
    scan = make_raw_scan(truth, surface_faces(), n_points=3000, max_rotation=10, seed=4)
    fast = fit(bil, scan.points, iterations=8)
    monkeypatch.delattr(BilinearModel, "decode_jacobian")
    slow = fit(bil, scan.points, iterations=8)
    np.testing.assert_allclose(fast.vertices, slow.vertices, atol=1e-5)
    np.testing.assert_allclose(fast.loss, slow.loss, rtol=1e-6)
    assert np.linalg.norm(scan.from_scan(fast.vertices) - truth, axis=1).mean() < 0.5


def test_fit_partial_noisy_scan_without_landmarks(model: LinearModel) -> None:
    truth = _face(model, 5)
    scan = make_raw_scan(truth, surface_faces(), resample="mesh", n_points=5000, front_only=True, holes=2,
                         hole_radius=8.0, noise=0.3, max_rotation=10, max_translation=20, seed=2)
    assert scan.faces is not None and scan.points.shape[0] < 5000
    res = fit(model, scan)
    err = np.linalg.norm(scan.from_scan(res.vertices) - truth, axis=1)
    assert res.alignment == "coarse"
    assert err.mean() < 2.0, err.mean()
    assert np.median(res.residuals) < 0.4  # noise 0.3 mm per coordinate


def _mean(model: LinearModel) -> np.ndarray:
    return model.mean.detach().numpy()


def test_fit_known_units_scan_in_metres(model: LinearModel) -> None:
    truth = _face(model, 7)
    scan = make_raw_scan(truth, surface_faces(), n_points=4000, scale_range=(0.001, 0.001),
                         landmarks=LANDMARKS, seed=3)
    res = fit(model, scan.points, landmarks=scan.landmarks, landmark_indices=LANDMARKS, units=1000.0)
    assert res.scale == pytest.approx(0.001, rel=1e-9)
    err = np.linalg.norm(scan.from_scan(res.vertices) - truth, axis=1)
    assert err.mean() < 0.3


def test_adam_lowers_the_energy(model: LinearModel) -> None:
    truth = _face(model, 9)
    scan = make_raw_scan(truth, surface_faces(), n_points=3000, landmarks=LANDMARKS, seed=4)
    res = fit(model, scan.points, landmarks=scan.landmarks, landmark_indices=LANDMARKS,
              optimizer="adam", iterations=60, prior_anneal=1.0)
    assert len(res.loss) == 60 and res.loss[-1] < 0.5 * res.loss[0]


def test_code_prior_matches_stored_gaussian(model: LinearModel) -> None:
    prior = code_prior(model)
    f = model.id_prior_factor.double()
    np.testing.assert_allclose((prior.factor["identity"] @ prior.factor["identity"].T).numpy(),
                               (f @ f.T).numpy(), atol=1e-8)
    np.testing.assert_allclose(prior.mean["identity"].numpy(), model.id_prior_mean.numpy())


def test_align_scan_recovers_a_similarity_from_landmarks(model: LinearModel) -> None:
    mean = _mean(model)
    scan = make_raw_scan(mean, surface_faces(), n_points=3000, max_rotation=60, scale_range=(0.5, 2.0),
                         max_translation=100, landmarks=LANDMARKS, seed=5)
    s, r, t, how, _ = align_scan(scan.points[:1500], mean, surface_faces(), landmarks=scan.landmarks,
                                 landmark_indices=LANDMARKS)
    assert how == "landmarks"
    assert s == pytest.approx(1.0 / scan.scale, rel=1e-6)
    np.testing.assert_allclose(r, scan.rotation.T, atol=1e-6)


def test_fit_bad_input(model: LinearModel) -> None:
    with pytest.raises(ValueError, match=r"expected points of shape \(P, 3\)"):
        fit(model, np.zeros((10, 2)))
    with pytest.raises(ValueError, match="without the template's landmark vertex indices"):
        fit(model, np.random.default_rng(0).normal(size=(50, 3)), landmarks=np.zeros((7, 3)))
    with pytest.raises(ValueError, match="optimizer"):
        fit(model, np.random.default_rng(0).normal(size=(50, 3)), optimizer="sgd")


def test_fit_needs_a_prior() -> None:
    from facefactor.models.base import FaceModel

    class NoPrior(FaceModel):
        capabilities = frozenset({"reconstruct"})

    with pytest.raises(CapabilityError, match="cannot sample"):
        code_prior(NoPrior({"num_vertices": 4}))


def test_register_scan_with_and_without_model(model: LinearModel) -> None:
    truth = _face(model, 11)
    truth = truth + np.stack([np.zeros(N * N), np.zeros(N * N), 1.5 * np.sin(truth[:, 0] / 9.0)], 1)  # off-model detail
    scan = make_raw_scan(truth, surface_faces(), resample="mesh", n_points=6000, front_only=True, holes=1,
                         hole_radius=12.0, max_rotation=10, max_translation=10, landmarks=LANDMARKS, seed=6)
    plain = register_scan(scan, _mean(model), surface_faces(), landmarks=scan.landmarks,
                          landmark_indices=LANDMARKS)
    init = register_scan(scan, _mean(model), surface_faces(), model=model, landmarks=scan.landmarks,
                         landmark_indices=LANDMARKS)
    from facefactor.geometry import closest_points_on_mesh

    hole = np.linalg.norm(scan.from_scan(scan.points)[:, None] - truth[None], axis=2).min(0) > 5.0
    assert hole.sum() >= 3
    for res in (plain, init):
        # on the true surface where matched (surface distance, mm); the hole reported unmatched
        d = closest_points_on_mesh(scan.from_scan(res.vertices), truth, surface_faces()).distance
        assert np.median(d[res.matched]) < 0.3, np.median(d[res.matched])
        assert (~res.matched[hole]).mean() >= 0.6
        assert res.matched.mean() > 0.5
    assert init.fit is not None and plain.fit is None


def test_apps_take_a_raw_scan_with_fit(model: LinearModel, tmp_path, capsys) -> None:
    """``--fit``: an application command fits the model to a raw scan (a point cloud in its own
    pose) and works on the fitted face, in the model's frame; without it the scan is refused with
    the way to fit it; a face file in the model's topology is taken as it is."""
    from facefactor.cli.main import main
    from facefactor.io import read_mesh, write_mesh

    run = tmp_path / "run"
    model.save(run)
    codes = model.sample(2, generator=torch.Generator().manual_seed(11))
    with torch.no_grad():
        truth = model.decode(codes).numpy()
        neutral = model.identity_mesh(codes).numpy()
    scan = make_raw_scan(truth[0], surface_faces(), n_points=2000, max_rotation=20, max_translation=30,
                         scale_range=(0.9, 1.1), seed=5)
    xyz = tmp_path / "scan.xyz"
    np.savetxt(xyz, scan.points, fmt="%.5f")
    code = main(["neutralize", str(run), str(xyz), "--fit", "--out", str(tmp_path / "n.obj")])
    out = capsys.readouterr().out
    assert code == 0 and out.startswith(f"fitted {xyz}: mean residual ") and f"over {len(scan.points)} points" in out
    got = read_mesh(tmp_path / "n.obj")
    assert np.array_equal(got.faces, surface_faces())
    assert np.linalg.norm(got.vertices - neutral[0], axis=1).mean() < 0.2  # the scan's neutral, model frame
    # transfer: the identity of the scan, the expression of a face file in the topology (not fitted)
    face_b = write_mesh(tmp_path / "b.obj", truth[1], surface_faces())
    code = main(["transfer", str(run), "--identity", str(xyz), "--expression", str(face_b), "--fit",
                 "--out", str(tmp_path / "t.obj")])
    out = capsys.readouterr().out
    assert code == 0 and out.count("fitted ") == 1 and "b.obj" not in out.splitlines()[0]
    want = model.decode(codes.with_(expression=codes.expression[1:])[:1]).detach().numpy()[0]
    assert np.linalg.norm(read_mesh(tmp_path / "t.obj").vertices - want, axis=1).mean() < 0.2
    # without --fit: one line naming the file and how to fit it, nothing written
    code = main(["neutralize", str(run), str(xyz), "--out", str(tmp_path / "n2.obj")])
    err = capsys.readouterr().err
    assert code == 1 and err.count("\n") == 1 and "a point cloud (.xyz)" in err and "--fit" in err
    assert not (tmp_path / "n2.obj").exists()
    other = write_mesh(tmp_path / "other.obj", scan.points[:100], np.array([[0, 1, 2]]))
    code = main(["neutralize", str(run), str(other), "--out", str(tmp_path / "n3.obj")])
    err = capsys.readouterr().err
    assert code == 1 and "100 vertices, but model" in err and "--fit" in err
