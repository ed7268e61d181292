"""parts-sdf's parts (Gu 2024, §4.1.4, Fig. 4.18, Figs. 5.11-5.13): on tiny blob "faces" whose
subjects differ in a nose bump and in their overall shape, with part-swapped composites, a tiny
model trained with the dense sequential targets moves the nose when its nose code moves and the
rest when its rest code moves; the per-vertex targets of each module; part editing towards another
subject's nose moves the nose towards it and the rest less; the scaled targets of part editing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("igl", reason="SDF samples need libigl (the sdf extra)")

from facefactor.apps.parts import (
    PART_NAMES,
    disentanglement,
    edit_part,
    part_directions,
    part_target,
    project_to_surface,
)
from facefactor.config import resolve_config
from facefactor.models import CapabilityError, Codes
from facefactor.models.parts_sdf import PartsSdf, PartsSdfConfig
from facefactor.models.parts_sdf_losses import region_stage_groups
from facefactor.models.parts_sdf_train import SdfFaceSet, _concat_samples, mesh_sdf_samples, train_on_faces

TINY = Path(__file__).resolve().parents[2] / "configs" / "parts-sdf-tiny.yaml"

pytestmark = pytest.mark.usefixtures("one_torch_thread")

#: part centres on the unit sphere (front = +z) and their angular radii
CAPS = {"nose": ((0.0, 0.0, 1.0), 0.45), "eyes": ((0.0, 0.55, 0.83), 0.35), "mouth": ((0.0, -0.6, 0.8), 0.35)}


def _sphere_parts() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    import trimesh

    ico = trimesh.creation.icosphere(3)
    u = np.asarray(ico.vertices)
    part = np.full(len(u), 3, dtype=np.int64)  # rest
    for k, name in enumerate(("nose", "eyes", "mouth")):
        c, r = CAPS[name]
        part[np.arccos(np.clip(u @ np.asarray(c), -1, 1)) < r] = k
    return u, np.asarray(ico.faces), part


def _face(u: np.ndarray, nose: float, rest: float) -> np.ndarray:
    """Radius 60 mm, scaled by ``rest`` across (x), with a smooth nose bump of ``nose`` mm."""
    ang = np.arccos(np.clip(u[:, 2], -1, 1))
    bump = nose * np.clip(1 - ang / CAPS["nose"][1], 0, None) ** 2
    return u * (60.0 + bump)[:, None] * np.array([rest, 1.0, 1.0])


SUBJECTS = [(0.0, 1.0), (14.0, 1.15), (7.0, 0.88)]


def _landmark_vertices(u: np.ndarray) -> np.ndarray:
    """(68,) vertex of each Multi-PIE landmark the modules use: five in each part (LANDMARK_SETS)."""
    from facefactor.models.parts_sdf import LANDMARK_SETS

    def near(d) -> int:
        d = np.asarray(d, float)
        return int(np.argmax(u @ (d / np.linalg.norm(d))))

    idx = np.zeros(68, dtype=np.int64)
    for name in ("nose", "eyes", "mouth"):
        c, r = CAPS[name]
        c = np.asarray(c)
        offs = [(0, 0, 0), (0.6 * r, 0, 0), (-0.6 * r, 0, 0), (0, 0.6 * r, 0), (0, -0.6 * r, 0)]
        for i, o in zip(LANDMARK_SETS[name], offs):
            idx[i] = near(c + np.asarray(o))
    for i, d in zip(LANDMARK_SETS["rest"], [(-1, 0, 0.2), (0, -1, 0.3), (1, 0, 0.2), (-0.4, 0.85, 0.3),
                                            (0.4, 0.85, 0.3)]):
        idx[i] = near(d)
    return idx


def _blob_faces() -> tuple[SdfFaceSet, np.ndarray, np.ndarray, np.ndarray]:
    u, tri, part = _sphere_parts()
    meshes, donors = [], []
    for s, (nose, rest) in enumerate(SUBJECTS):
        meshes.append(_face(u, nose, rest))
        donors.append([s] * 4)
    for a in range(len(SUBJECTS)):  # composites: a's nose, eyes and mouth, b's rest
        for b in range(len(SUBJECTS)):
            if a != b:
                meshes.append(_face(u, SUBJECTS[a][0], SUBJECTS[b][1]))
                donors.append([a, a, a, b])
    items = [mesh_sdf_samples(v, tri, 1200, 600, 300, center=np.zeros(3), radius=100.0, seed=k)
             for k, v in enumerate(meshes)]
    cat = _concat_samples(items)
    verts = np.asarray(meshes, dtype=np.float32)
    lm = verts[:, _landmark_vertices(u)]
    fs = SdfFaceSet(cat["points"], cat["sdf"], cat["normals"], cat["surface"], cat["offsets"],
                    donors=np.asarray(donors), scan=np.arange(len(meshes)), landmarks=lm, landmarks_neutral=lm,
                    vertices=verts, vertices_neutral=verts, vertex_part=part)
    return fs, verts, tri, part


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    fs, verts, tri, part = _blob_faces()
    cfg = resolve_config(PartsSdfConfig, TINY, ["train.epochs=40", "train.batch_size=3", "optimizer.lr=0.003",
                                               "data.points_per_face=384", "data.region_points=128",
                                               "loss.region_deform=300", "loss.reg=1",
                                               "network.hyper_scale_down=10", "network.part_radius=20"])
    model, codes = train_on_faces(fs, cfg, tmp_path_factory.mktemp("parts_run"), center=np.zeros(3), radius=100.0)
    return model, model.dict_to_codes(codes), verts, part


def test_region_groups_send_each_part_to_its_module() -> None:
    part = torch.tensor([0, 1, 2, 3, 0])
    assert region_stage_groups(("expression", "nose", "eyes", "mouth", "rest"), part).tolist() == [1, 2, 3, 4, 1]
    assert region_stage_groups(("expression", "identity"), part).tolist() == [1, 1, 1, 1, 1]


def test_face_set_refuses_vertices_without_parts() -> None:
    pts = np.zeros((4, 3), np.float32)
    base = dict(points=pts, sdf=np.zeros(4, np.float32), normals=pts, surface=np.ones(4, bool),
                offsets=np.array([0, 2, 4]), donors=np.zeros((2, 4), np.int64), scan=np.arange(2))
    with pytest.raises(ValueError, match="go together"):
        SdfFaceSet(**base, vertices=np.zeros((2, 5, 3), np.float32))
    with pytest.raises(ValueError, match="vertex_part"):
        SdfFaceSet(**base, vertices=np.zeros((2, 5, 3), np.float32), vertices_neutral=np.zeros((2, 5, 3), np.float32),
                   vertex_part=np.zeros(4, np.int64))


def test_each_part_code_moves_its_own_part(trained) -> None:
    model, codes, verts, part = trained
    names = np.asarray(PART_NAMES)[part]
    rows = disentanglement(model, codes, [(codes[0:1], verts[0]), (codes[1:2], verts[1])], part, components=1)
    by = {r["part"]: r for r in rows}
    # the subjects differ by up to 14 mm in the nose: the nose code moves the nose, not the rest
    assert by["nose"]["inside_mm"] > 0.5, by["nose"]
    assert by["nose"]["ratio"] > 5.0, by["nose"]
    # the rest code (the overall width) moves the rest more than the nose
    assert by["rest"]["rest_mm"] > by["rest"]["nose_mm"], by["rest"]
    assert set(names) == set(PART_NAMES)


def test_part_editing_moves_the_nose_towards_its_target_and_leaves_the_rest(trained) -> None:
    from facefactor.apps.parts import PartTarget

    model, codes, verts, part = trained
    base = codes[0:1]
    surface = project_to_surface(model, base, verts[0])
    # the base surface lies on the zero level set
    assert float(model.sdf(surface[None], base).detach().abs().mean()) < 0.05
    # the target: subject 1's nose (14 mm bump against none), a shape the nose code has seen
    other = project_to_surface(model, codes[1:2], verts[1])
    nose = torch.as_tensor(part == 0)
    target = PartTarget("nose", surface[nose], other[nose], "subject 1's nose")
    res = edit_part(model, base, surface, part, target, steps=100, lr=0.02)
    assert res.target_after_mm < 0.8 * res.target_before_mm, (res.target_before_mm, res.target_after_mm)
    assert res.motion_part_mm > 2.0 * res.motion_other_mm, res.motion_by_part_mm
    # only the nose code changed
    for p in PART_NAMES[1:]:
        assert torch.equal(res.codes.parts[p], base.parts[p])
    assert not torch.equal(res.codes.parts["nose"], base.parts["nose"])
    with pytest.raises(ValueError, match="codes of one face"):
        edit_part(model, codes[0:2], surface, part, target)


def test_part_target_scales_about_the_centroid() -> None:
    pts = torch.tensor([[0.0, 0, 0], [2.0, 1, 0], [4.0, 2, 0], [9.0, 9, 9]])
    t = part_target(pts, np.array(["nose", "nose", "nose", "rest"]), "nose", "width", 1.5)
    assert torch.allclose(t.target, torch.tensor([[-1.0, 0, 0], [2.0, 1, 0], [5.0, 2, 0]]))
    assert torch.equal(t.points, pts[:3]) and t.description == "nose x x 1.5"
    with pytest.raises(ValueError, match="axis 'w'"):
        part_target(pts, np.array(["nose"] * 4), "nose", "w", 1.2)
    with pytest.raises(ValueError, match="no points of part 'eyes'"):
        part_target(pts, np.array(["nose"] * 4), "eyes", "x", 1.2)
    with pytest.raises(ValueError, match="scale"):
        part_target(pts, np.array(["nose"] * 4), "nose", "x", 0.0)


def test_part_directions_and_non_parts_models() -> None:
    z = torch.tensor([[1.0, 0.0], [-1.0, 0.0], [3.0, 0.0], [-3.0, 0.0]])
    d, s = part_directions(Codes(parts={"nose": z}), "nose", 1)
    assert torch.allclose(d.abs(), torch.tensor([[1.0, 0.0]]))
    assert torch.allclose(s, torch.tensor([(20 / 3) ** 0.5]))
    cfg = resolve_config(PartsSdfConfig, TINY, [])
    imface = PartsSdf({"network": {**cfg.network.__dict__, "variant": "imface"}, "scale": 100.0})
    with pytest.raises(CapabilityError, match="no part codes"):
        disentanglement(imface, Codes(), [], np.zeros(3, np.int64))


def test_cli_edit_part(tmp_path, capsys) -> None:
    import json

    from facefactor.cli.main import main
    from facefactor.data import StoreWriter

    u, tri, part = _sphere_parts()
    store = tmp_path / "blobs"
    with StoreWriter(store, name="blobs", faces=tri, num_vertices=len(u)) as w:
        for s, (nose, rest) in enumerate(SUBJECTS):
            w.add(_face(u, nose, rest), identity=f"id{s}", expression="neutral", is_neutral=True)
        w.set_regions(part, ["nose", "eyes", "mouth", "rest"])
        w.add_split("default", train=np.arange(2), test=np.arange(2, 3))
    run = tmp_path / "run"
    assert main(["train", "parts-sdf", str(store), "--out", str(run), "--config", str(TINY), "train.epochs=2",
                 "data.n_surface=300", "data.n_near=100", "data.n_uniform=100", "data.points_per_face=128"]) == 0
    codes = run / "train_codes.safetensors"
    out = tmp_path / "edit"
    args = ["edit-part", str(run), str(codes), "--name", "id1/neutral", "--store", str(store), "--part", "nose",
            "--axis", "z", "--scale", "1.2", "--steps", "5", "--resolution", "12", "--out", str(out)]
    code = main(args)
    err = capsys.readouterr().err
    # two epochs do not always give a surface inside the grid: then one clear line, exit 1, nothing written
    if code == 0:
        doc = json.loads((out / "edit.json").read_text())
        assert doc["name"] == "id1/neutral" and doc["sample"] == 1 and doc["target"] == "nose z x 1.2"
        assert sorted(p.name for p in out.iterdir()) == ["after.ply", "before.ply", "codes.safetensors", "edit.json"]
        assert main(args) == 1 and "exists" in capsys.readouterr().err
    else:
        assert "no surface" in err and not out.exists()
    assert main(args[:3] + ["--name", "nobody"] + args[5:]) == 1
    assert "no face named 'nobody'" in capsys.readouterr().err
    assert main(args[:3] + ["--sample", "7"] + args[5:]) == 1
    assert "holds 3 samples" in capsys.readouterr().err


def test_part_reach_in_normalised_units_and_old_runs_without_it() -> None:
    new = PartsSdf({"network": {"part_radius": 20.0}, "scale": 100.0})
    assert [new.modules_[s].radius for s in ("expression", "nose", "eyes", "mouth", "rest")] == [0, 0.2, 0.2, 0.2, 0]
    # a model.json from before the reach existed loads as it was trained: no envelope
    old = PartsSdf({"network": {"exp_latent": 128}, "scale": 100.0})
    assert all(m.radius == 0 for m in old.modules_.values())
    with pytest.raises(ValueError, match="part_radius"):
        PartsSdf({"network": {"part_radius": -1.0}})
