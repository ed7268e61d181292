"""Recognition: 100% on a separable toy, store and folder galleries, per-probe results."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from facefactor.apps import gallery_set, probe_set, recognize
from facefactor.data import Store
from facefactor.io import read_mesh, write_mesh
from facefactor.models import CapabilityError


def test_store_against_itself_is_perfect(toy, toy_store: Path, kit) -> None:
    res = recognize(toy, toy_store, toy_store)
    assert res.accuracy == 1.0
    assert len(res.gallery_names) == kit.N_ID and len(res.probes) == kit.N_ID * (kit.N_EXP - 1)
    assert res.gallery_names == [f"{toy_store}#{i * kit.N_EXP}" for i in range(kit.N_ID)]
    assert all(p.correct and p.rank == 1 and p.predicted == p.identity for p in res.probes)
    assert all(abs(p.similarity - 1.0) < 1e-6 for p in res.probes)  # same identity code, float32 store
    doc = res.to_json(run="r")
    assert doc["schema"] == "facefactor.recognize/1" and doc["rank1_accuracy"] == 1.0
    assert doc["probes"][0]["name"] == f"{toy_store}#1" and doc["n_skipped"] == 0


def test_against_a_naive_loop_with_mixed_probes(toy, toy_store: Path, tmp_path: Path, kit) -> None:
    """Probes from a folder with a foreign identity code; compare with a per-probe argmax loop."""
    store = Store.open(toy_store)
    gallery = gallery_set(toy_store, toy)
    rng = np.random.default_rng(5)
    names, truth = [], []
    for k in range(6):
        ident = f"id{k % kit.N_ID}"
        face = torch.from_numpy(np.asarray(store.vertices[store.neutral_index(ident)], dtype=np.float64))
        codes = toy.encode(face[None])
        codes = codes.with_(identity=codes.identity + torch.from_numpy(rng.normal(scale=6.0, size=(1, 3))),
                            expression=torch.from_numpy(rng.normal(scale=3.0, size=(1, 2))))
        write_mesh(tmp_path / "probes" / ident / f"p{k}.obj", toy.decode(codes)[0].numpy(), kit.grid_faces())
        names.append(f"{ident}/p{k}.obj")
        truth.append(ident)
    write_mesh(tmp_path / "probes" / "stranger" / "s.obj", np.asarray(store.vertices[0]), kit.grid_faces())
    res = recognize(toy, gallery, tmp_path / "probes")
    assert res.skipped == ["stranger/s.obj"]
    g = gallery.encode(toy).identity.numpy()
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    correct = 0
    for p, name, ident in zip(res.probes, sorted(names), sorted(truth)):
        code = toy.encode(torch.from_numpy(read_mesh(tmp_path / "probes" / name).vertices)[None]).identity[0].numpy()
        sims = [float(code @ gi / np.linalg.norm(code)) for gi in g]
        best = int(np.argmax(sims))
        assert p.name == name and p.identity == ident
        assert p.predicted == gallery.identity[best]
        assert p.rank == 1 + sum(s > sims[int(np.flatnonzero(gallery.identity == ident)[0])] for s in sims)
        correct += p.predicted == ident
    assert res.accuracy == pytest.approx(correct / 6)


def test_folder_gallery_rules(toy, tmp_path: Path, kit) -> None:
    ids, exps = kit.toy_codes()
    from facefactor.models import Codes

    def face(i, e):
        return toy.decode(Codes(identity=torch.from_numpy(ids[i:i + 1]), expression=torch.from_numpy(exps[e:e + 1])))[0]

    for i in range(kit.N_ID):
        write_mesh(tmp_path / "gallery" / f"id{i}_neutral.obj", face(i, 0).numpy(), kit.grid_faces())
        write_mesh(tmp_path / "probe" / f"id{i}_smile.ply", face(i, 1).numpy(), kit.grid_faces())
        write_mesh(tmp_path / "probe" / f"id{i}_frown.obj", face(i, 2).numpy(), kit.grid_faces())
    res = recognize(toy, tmp_path / "gallery", tmp_path / "probe")
    assert res.accuracy == 1.0 and len(res.probes) == 2 * kit.N_ID
    with pytest.raises(ValueError, match="same folder"):
        probe_set(tmp_path / "gallery", gallery_set(tmp_path / "gallery"))
    with pytest.raises(ValueError, match=r"identity 'id0' has 2 meshes \(id0_frown.obj, id0_smile.ply\); a gallery holds one"):
        recognize(toy, tmp_path / "probe", tmp_path / "gallery")


def test_recognition_errors(toy, toy_pca, toy_store: Path, tmp_path: Path, kit) -> None:
    with pytest.raises(CapabilityError, match="does not disentangle"):
        recognize(toy_pca, toy_store, toy_store)
    from facefactor.data import StoreWriter

    with StoreWriter(tmp_path / "noneutral", name="x", faces=kit.grid_faces(), num_vertices=kit.V) as w:
        w.add(np.asarray(Store.open(toy_store).vertices[1]), identity="a", expression="e")
    with pytest.raises(ValueError, match="no neutral samples"):
        recognize(toy, tmp_path / "noneutral", toy_store)
    with pytest.raises(ValueError, match="no probe has an identity of the gallery"):
        recognize(toy, toy_store, tmp_path / "noneutral")
