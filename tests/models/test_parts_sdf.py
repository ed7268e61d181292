"""parts-sdf (Gu 2024, ch. 4): losses on an analytic sphere, the cascade against a naive module,
a tiny config that trains on ellipsoids (loss falls; the extracted surface of a training face beats
a sphere), save/reload, code fitting (eq. 4.12), code files, the CLI, bad input."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("igl", reason="SDF samples need libigl (the sdf extra)")
pytest.importorskip("skimage", reason="marching cubes needs scikit-image (the sdf extra)")

from facefactor.cli.main import main
from facefactor.config import resolve_config
from facefactor.data import StoreWriter
from facefactor.metrics.surface import surface_metrics
from facefactor.models import Codes, load_model
from facefactor.models.parts_sdf import PartsSdf, PartsSdfConfig
from facefactor.models.parts_sdf_losses import (
    eikonal_loss,
    landmark_stage_groups,
    landmark_targets,
    latent_reg_loss,
    normal_loss,
    parts_sdf_loss,
)
from facefactor.models.parts_sdf_train import (
    SdfFaceSet,
    _concat_samples,
    fit_codes,
    load_codes,
    save_codes,
    train_on_faces,
)
from facefactor.nn.landmarks import relative_coordinates
from facefactor.nn.siren import siren_forward

TINY = Path(__file__).resolve().parents[2] / "configs" / "parts-sdf-tiny.yaml"


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _tiny_config(**overrides: str) -> PartsSdfConfig:
    return resolve_config(PartsSdfConfig, TINY, [f"{k}={v}" for k, v in overrides.items()])


def _model(variant: str = "parts", landmarks: str = "parts", seed: int = 0) -> PartsSdf:
    torch.manual_seed(seed)
    cfg = _tiny_config()
    net = {**cfg.network.__dict__, "variant": variant, "landmarks": landmarks}
    return PartsSdf({"network": net, "center": [1.0, 2.0, 3.0], "scale": 100.0})


# -- losses ---------------------------------------------------------------------------------
def test_eikonal_and_normal_losses_vanish_on_an_exact_sphere_sdf() -> None:
    x = torch.randn(2, 50, 3, dtype=torch.float64, requires_grad=True)
    sdf = x.norm(dim=-1) - 0.5
    (g,) = torch.autograd.grad(sdf.sum(), x)
    assert float(eikonal_loss(g)) == pytest.approx(0.0, abs=1e-12)
    n = x.detach() / x.detach().norm(dim=-1, keepdim=True)
    mask = torch.ones(2, 50, dtype=torch.bool)
    assert float(normal_loss(g, n, mask)) == pytest.approx(0.0, abs=1e-12)
    assert float(normal_loss(g, -n, mask)) == pytest.approx(2.0)
    assert float(eikonal_loss(2 * g)) == pytest.approx(1.0)
    assert float(normal_loss(g, n, torch.zeros_like(mask))) == 0.0


def test_latent_reg_is_the_mean_squared_entry_summed_over_codes() -> None:
    z = {"a": torch.full((2, 4), 2.0), "b": torch.full((2, 3), 1.0)}
    assert float(latent_reg_loss(z)) == pytest.approx(4.0 + 1.0)


def test_landmark_targets_follow_the_sequential_swaps() -> None:
    stages = ("expression", "nose", "eyes", "mouth", "rest")
    sets = {"expression": [0, 1], "nose": [1, 2], "eyes": [3], "mouth": [2, 4], "rest": [5]}
    groups = landmark_stage_groups(stages, sets, 7, "parts")
    # a landmark is on the template after the first part module that predicts it; others at the end
    assert groups == [4, 1, 1, 2, 3, 4, 4]
    assert landmark_stage_groups(stages, sets, 7, "global") == [4] * 7
    neutral = torch.zeros(1, 7, 3)
    template = torch.ones(7, 3)
    assert torch.equal(landmark_targets(neutral, template, groups, 0, True), neutral)
    after_eyes = landmark_targets(neutral, template, groups, 2, True)[0, :, 0]
    assert after_eyes.tolist() == [0, 1, 1, 1, 0, 0, 0]
    assert torch.equal(landmark_targets(neutral, template, groups, 4, True)[0], template)


# -- the cascade ------------------------------------------------------------------------------
def test_deform_module_matches_a_naive_per_landmark_computation() -> None:
    model = _model()
    mod = model.modules_["nose"]
    torch.manual_seed(1)
    x, z = torch.randn(2, 6, 3) * 0.3, torch.randn(2, 8)
    v, eps, lmk = mod(x, z)
    assert v.shape == (2, 6, 3) and eps is None and lmk.shape == (2, 5, 3)
    w, b = mod.deform.hyper(z)
    for i in range(2):
        rel = torch.cat([x[i] - lmk[i, k] for k in range(5)], dim=-1)
        out = siren_forward(rel[None], [t[i:i + 1] for t in w], [t[i:i + 1] for t in b])[0]
        weights = mod.weights_net(x[i])
        ref = sum(weights[:, k:k + 1] * out[:, 3 * k:3 * k + 3] for k in range(5))
        # the part module's reach: 20 mm (the default) of the 100 mm scale, from the nearest landmark
        near = torch.stack([(x[i] - lmk[i, k]).norm(dim=-1) for k in range(5)]).min(0).values
        ref = ref * torch.exp(-0.5 * (near / 0.2) ** 2)[:, None]
        assert mod.radius == pytest.approx(0.2)
        assert torch.allclose(v[i], ref, atol=1e-6)
    assert torch.allclose(relative_coordinates(x, lmk)[0, 0, :3], x[0, 0] - lmk[0, 0])
    # RemNet also gives the SDF correction, and reaches everywhere
    assert model.modules_["rest"].radius == 0 and model.modules_["expression"].radius == 0
    _, eps, _ = model.modules_["rest"](x, torch.randn(2, 8))
    assert eps is not None and eps.shape == (2, 6)


@pytest.mark.parametrize("variant", ["parts", "imface", "deepsdf"])
def test_sdf_shapes_units_and_identity_start(variant: str) -> None:
    model = _model(variant)
    codes = model.sample(3, generator=torch.Generator().manual_seed(0))
    pts = torch.randn(3, 40, 3) * 30
    s = model.sdf(pts, codes)
    assert s.shape == (3, 40)
    tr = model.trace(model.normalise(pts), model.codes_to_dict(codes))
    assert torch.allclose(s, tr.sdf * 100.0)
    assert len(tr.points) == {"parts": 5, "imface": 2, "deepsdf": 0}[variant]
    if variant != "deepsdf":
        # the cascade starts near the identity map (the Deform-Nets' last layers are scaled down)
        moved = (tr.points[-1] - model.normalise(pts)).detach().norm(dim=-1).max()
        assert float(moved) < 0.05


def test_codes_mapping_and_bad_codes() -> None:
    model = _model()
    codes = model.sample(2)
    assert codes.expression.shape == (2, 8) and sorted(codes.parts) == ["eyes", "mouth", "nose", "rest"]
    with pytest.raises(ValueError, match="needs a 'rest' code"):
        model.sdf(torch.zeros(2, 4, 3), codes.with_(parts={k: v for k, v in codes.parts.items() if k != "rest"}))
    with pytest.raises(ValueError, match=r"code 'expression': expected shape \(B, 8\)"):
        model.sdf(torch.zeros(2, 4, 3), codes.with_(expression=torch.zeros(2, 5)))
    with pytest.raises(ValueError, match=r"expected points of shape \(B, P, 3\)"):
        model.sdf(torch.zeros(4, 3), codes)
    with pytest.raises(ValueError, match="takes the codes of one face"):
        model.extract_mesh(codes, resolution=8)
    with pytest.raises(ValueError, match="variant: expected one of"):
        PartsSdf({"network": {"variant": "nope"}})
    assert model.supports("implicit") and not model.supports("reconstruct")


# -- training on ellipsoids ---------------------------------------------------------------------
AXES = [(60.0, 80.0, 45.0), (70.0, 70.0, 55.0)]


def _ellipsoid_samples(a: np.ndarray, n_surface: int, n_off: int, seed: int) -> dict[str, np.ndarray]:
    """SDF samples of the ellipsoid sum (x_i / a_i)^2 = 1: surface points with the implicit's
    normalised gradient as normals; off-surface points (near and uniform in the 100 mm ball) with
    the distance to the nearest of 40,000 surface points, signed by the implicit."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)

    def on_surface(n: int) -> tuple[np.ndarray, np.ndarray]:
        u = rng.normal(size=(n, 3))
        p = u / np.linalg.norm(u, axis=1, keepdims=True) * a
        g = p / a ** 2
        return p, g / np.linalg.norm(g, axis=1, keepdims=True)

    sp, sn = on_surface(n_surface)
    dense, _ = on_surface(40000)
    near = on_surface(n_off // 2)[0] + rng.normal(scale=3.0, size=(n_off // 2, 3))
    u = rng.normal(size=(n_off - n_off // 2, 3))
    u *= (100 * rng.random(len(u)) ** (1 / 3) / np.linalg.norm(u, axis=1))[:, None]
    off = np.concatenate([near, u])
    dist = cKDTree(dense).query(off)[0]
    sign = np.where(((off / a) ** 2).sum(1) < 1, -1.0, 1.0)
    return {"points": np.concatenate([sp, off]).astype(np.float32),
            "sdf": np.concatenate([np.zeros(n_surface), sign * dist]).astype(np.float32),
            "normals": np.concatenate([sn, np.zeros_like(off)]).astype(np.float32),
            "surface": np.concatenate([np.ones(n_surface, bool), np.zeros(len(off), bool)])}


def _ellipsoids() -> tuple[SdfFaceSet, list[np.ndarray], np.ndarray]:
    import trimesh

    ico = trimesh.creation.icosphere(3)
    lm_idx = np.random.default_rng(0).choice(len(ico.vertices), 68, replace=False)
    items, meshes, lms = [], [], []
    for k, a in enumerate(AXES):
        v = ico.vertices * np.array(a)
        meshes.append(v)
        items.append(_ellipsoid_samples(np.array(a), 3000, 2000, seed=k))
        lms.append(v[lm_idx])
    cat = _concat_samples(items)
    lm = np.asarray(lms, dtype=np.float32)
    fs = SdfFaceSet(cat["points"], cat["sdf"], cat["normals"], cat["surface"], cat["offsets"],
                    donors=np.repeat(np.arange(2)[:, None], 4, 1), scan=np.arange(2), landmarks=lm,
                    landmarks_neutral=lm)
    return fs, meshes, np.asarray(ico.faces)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    fs, meshes, faces = _ellipsoids()
    # the ellipsoids have no parts (their landmarks are random vertices): every module reaches everywhere
    cfg = _tiny_config(**{"train.epochs": 70, "train.batch_size": 2, "optimizer.lr": 0.003,
                          "data.points_per_face": 384, "network.part_radius": 0})
    run = tmp_path_factory.mktemp("parts_sdf_run")
    model, codes = train_on_faces(fs, cfg, run, center=np.zeros(3), radius=100.0)
    return model, codes, fs, meshes, faces, run


def test_tiny_training_lowers_the_loss_and_beats_a_sphere(trained) -> None:
    import trimesh

    model, codes, _, meshes, faces, run = trained
    rows = list(csv.DictReader(open(run / "log.csv")))
    first = float(rows[0]["train/loss"])
    last = np.mean([float(r["train/loss"]) for r in rows[-5:]])
    assert last < 0.3 * first
    # the Landmarks-Nets learn where their landmarks are
    assert float(rows[-1]["train/landmark_gen_mm"]) < 0.2 * float(rows[0]["train/landmark_gen_mm"])
    c0 = model.dict_to_codes({k: v[:1] for k, v in codes.items()})
    verts, tri = model.extract_mesh(c0, resolution=32)
    fit = surface_metrics(verts, tri, meshes[0], faces, n=4000)
    # the best sphere-like guess: the ball of the ellipsoid's mean radius
    sph = trimesh.creation.icosphere(3)
    ball = surface_metrics(sph.vertices * np.mean(AXES[0]), sph.faces, meshes[0], faces, n=4000)
    assert fit.scd < 0.5 * ball.scd, (fit.scd, ball.scd)
    assert fit.fscore[1] > 0.8


def test_save_reload_gives_identical_sdf(trained, tmp_path) -> None:
    model, codes, *_ = trained
    model.save(tmp_path / "m")
    again = load_model(tmp_path / "m")
    c = model.dict_to_codes({k: v[:2] for k, v in codes.items()})
    pts = torch.randn(2, 30, 3) * 40
    assert torch.equal(model.sdf(pts, c), again.sdf(pts, c))
    # the sampling prior is the training codes' statistics
    assert torch.allclose(again.code_mean_nose, codes["nose"].mean(0))


def test_fitting_codes_with_the_network_frozen_lowers_the_loss(trained) -> None:
    model, _, fs, *_ = trained
    a, b = fs.offsets[1], fs.offsets[2]
    before = [p.detach().clone() for p in model.parameters()]
    cfg = _tiny_config().fit
    codes, history = fit_codes(model, fs.points[a:b], fs.sdf[a:b], fs.normals[a:b], fs.surface[a:b], cfg)
    assert codes.batch_size == 1
    assert np.mean(history[-5:]) < np.mean(history[:5])
    assert all(torch.equal(p, q) for p, q in zip(before, model.parameters()))
    assert all(p.requires_grad for p in model.parameters())
    with pytest.raises(ValueError, match=r"expected points of shape \(N, 3\)"):
        fit_codes(model, np.zeros((4, 2)), np.zeros(4), np.zeros((4, 2)), np.zeros(4, bool), cfg)


def test_loss_logs_and_variants_run(trained) -> None:
    model, codes, fs, *_ = trained
    from facefactor.models.parts_sdf_train import SdfFaceDataset

    rows = fs.code_rows("parts")
    ds = SdfFaceDataset(fs, rows, 64, 0.5, model.landmark_ids)
    item = ds[0]
    assert item["points"].shape == (64, 3) and int(item["surface"].sum()) == 32
    batch = {k: (v[None] if torch.is_tensor(v) else v) for k, v in item.items()}
    z = {k: v[:1] for k, v in codes.items()}
    loss, logs = parts_sdf_loss(model, z, batch, _tiny_config().loss)
    assert math.isfinite(float(loss.detach())) and "landmark_gen_mm" in logs
    assert set(fs.code_rows("imface")) == {"expression", "identity"}
    assert fs.code_rows("deepsdf")["latent"].tolist() == [0, 1]


def test_code_files_round_trip(tmp_path) -> None:
    codes = Codes(expression=torch.randn(3, 4), parts={"nose": torch.randn(3, 2)})
    save_codes(tmp_path / "c.safetensors", codes, ["a", "b", "c"])
    back, names = load_codes(tmp_path / "c.safetensors")
    assert names == ["a", "b", "c"] and torch.equal(back.parts["nose"], codes.parts["nose"])
    (tmp_path / "bad.safetensors").write_text("nope")
    with pytest.raises(ValueError, match="not a safetensors codes file"):
        load_codes(tmp_path / "bad.safetensors")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_codes(tmp_path / "missing.safetensors")


# -- the CLI on a tiny mesh store -------------------------------------------------------------
def _store(path: Path) -> Path:
    import trimesh

    ico = trimesh.creation.icosphere(2)
    rng = np.random.default_rng(0)
    with StoreWriter(path, name="blobs", faces=np.asarray(ico.faces), num_vertices=len(ico.vertices)) as w:
        for i in range(3):
            axes = np.array([60.0, 75.0, 50.0]) + rng.normal(size=3) * 5
            for e in range(2):
                v = ico.vertices * axes * (1 + 0.1 * e * np.array([1.0, 0.0, 0.0]))
                w.add(v, identity=f"id{i}", expression=f"e{e}", is_neutral=e == 0)
        w.add_split("default", train=np.arange(4), test=np.arange(4, 6))
    return path


def test_cli_train_and_decode(tmp_path, capsys) -> None:
    store = _store(tmp_path / "store")
    run = tmp_path / "run"
    assert main(["train", "parts-sdf", str(store), "--out", str(run), "--config", str(TINY), "train.epochs=3"]) == 0
    assert (run / "model.safetensors").is_file() and (run / "train_codes.safetensors").is_file()
    codes, names = load_codes(run / "train_codes.safetensors")
    assert codes.batch_size == 4 and names[0] == "id0/e0"
    assert sorted(codes.parts) == ["eyes", "mouth", "nose", "rest"]
    out = tmp_path / "face.ply"
    code = main(["decode", str(run), str(run / "train_codes.safetensors"), "--resolution", "16", "--out", str(out),
                 "--name", "id1/e0"])
    # three epochs do not always give a surface inside the grid: then one clear line, exit 1
    err = capsys.readouterr().err
    assert (code == 0 and out.is_file()) or (code == 1 and "no surface" in err)
    assert main(["decode", str(run), str(run / "train_codes.safetensors"), "--out", str(out), "--index", "9"]) == 1
    assert "holds 4 faces" in capsys.readouterr().err
    assert main(["decode", str(run), str(run / "train_codes.safetensors"), "--out", str(tmp_path / "x.stl")]) == 1
    assert main(["train", "parts-sdf", str(store), "--out", str(tmp_path / "r2"), "--config", str(TINY),
                 f"data.swap_sdf={tmp_path / 'nothing'}"]) == 1
    assert "nothing" in capsys.readouterr().err


def test_donors_of_composites_and_sequential_targets() -> None:
    from facefactor.models.parts_sdf_train import TEMPLATE_DONOR as T
    from facefactor.models.parts_sdf_train import _donors

    assert _donors("x", "2_smile") == ["x"] * 4
    assert _donors("a+b", "swap") == ["a", "a", "a", "b"]
    assert _donors("a+b", "seq_nose") == [T, "a", "a", "b"]
    assert _donors("a+b", "seq_mouth") == [T, T, T, "b"]


def test_training_faces_from_an_sdf_store_and_a_swap_store(tmp_path) -> None:
    from facefactor.data import Store
    from facefactor.data.sdf_store import SDFConfig, write_sdf_store
    from facefactor.models.parts_sdf_train import SdfTrainingStore, faces_from_store

    store_path = _store(tmp_path / "store")
    write_sdf_store(Store.open(store_path), tmp_path / "s.sdf", SDFConfig(surface=300, near=100, uniform=50))
    st = SdfTrainingStore.open(tmp_path / "s.sdf")
    assert st.sdf is not None and len(st) == 6 and "default" in st.splits
    cfg = _tiny_config(**{"data.n_surface": 200, "data.n_near": 100, "data.n_uniform": 50})
    fs, center, radius = faces_from_store(st, [0, 1, 2, 3], cfg)
    assert fs.num_faces == 4 and np.diff(fs.offsets).tolist() == [350] * 4
    assert int(fs.surface[:350].sum()) == 200
    assert np.allclose(center, st.sdf.meta["ball"]["center"]) and radius == st.sdf.meta["ball"]["radius"]
    # identities id0, id1 train: codes per subject, one expression code per scan
    rows = fs.code_rows("parts")
    assert rows["nose"].tolist() == [0, 0, 1, 1] and rows["expression"].tolist() == [0, 1, 2, 3]
    # composites of a non-training subject are refused
    src = Store.open(store_path)
    with StoreWriter(tmp_path / "swap", name="swap", faces=src.faces, num_vertices=src.num_vertices) as w:
        w.add(np.asarray(src.vertices[0]), identity="id0+id2", expression="swap", is_neutral=True)
    with pytest.raises(ValueError, match="not among the training identities"):
        faces_from_store(st, [0, 1, 2, 3], cfg, swaps=SdfTrainingStore.open(tmp_path / "swap"))
    # the CLI trains on the SDF directory
    run = tmp_path / "run"
    assert main(["train", "parts-sdf", str(tmp_path / "s.sdf"), "--out", str(run), "--config", str(TINY),
                 "train.epochs=1", "data.n_surface=200", "data.n_near=100", "data.n_uniform=50"]) == 0
    _, names = load_codes(run / "train_codes.safetensors")
    assert names == ["id0/e0", "id0/e1", "id1/e0", "id1/e1"]
