"""The dataset store: writing, reopening, validation, look-ups, chunked reductions, torch view."""

from __future__ import annotations

import json
import pickle
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from facefactor._atomic import PARTIAL_MARKER
from facefactor.data import Store, StoreWriter, open_store
from facefactor.data import store as store_mod

V = 30


def _faces(v: int = V) -> np.ndarray:
    return np.array([[i, i + 1, i + 2] for i in range(v - 2)], dtype=np.int64)


def _samples(n_ids: int = 3, n_exp: int = 4, seed: int = 0):
    """Rows (vertices (V, 3), identity, expression, is_neutral) and the stacked (N, V, 3) array."""
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n_ids):
        for e in range(n_exp):
            rows.append((rng.normal(size=(V, 3)) * 50, f"id{i}", "neutral" if e == 0 else f"exp{e}", e == 0))
    return rows, np.stack([r[0] for r in rows])


def _write(path, rows, **kw):
    with StoreWriter(path, name="test", faces=_faces(), num_vertices=V, **kw) as w:
        for k, (verts, ident, expr, neutral) in enumerate(rows):
            w.add(verts, ident, expr, is_neutral=neutral, source=f"file{k}.obj")
    return Store.open(path)


def test_round_trip_all_parts(tmp_path):
    rows, stacked = _samples()
    n = len(rows)
    labels = np.arange(n * 2, dtype=np.float64).reshape(n, 2) / 7
    with StoreWriter(tmp_path / "s", name="demo", faces=_faces(), num_vertices=V, num_samples=n,
                     labels={"au": ["AU1", "AU2"]}) as w:
        for k, (verts, ident, expr, neutral) in enumerate(rows):
            w.add(verts, ident, expr, is_neutral=neutral, intensity=None if neutral else 0.25 * k,
                  source=f"f{k}", labels={"au": labels[k]})
        w.set_landmarks([0, 5, 29], names=["a", "b", "c"])
        w.set_regions(np.arange(V) % 3, ["rest", "nose", "mouth"])
        w.add_split("s1", train=[0, 1, 2], test=[5, 4], val=[7])
        w.meta["provenance"]["importer"] = "unit-test"
        w.meta["extra_key"] = {"x": 1}
    s = open_store(tmp_path / "s")
    assert len(s) == n and s.num_vertices == V and s.num_faces == V - 2
    np.testing.assert_array_equal(s.vertices, stacked.astype(np.float32))
    assert s.vertices.dtype == np.float32 and isinstance(s.vertices, np.memmap)
    with pytest.raises(ValueError, match="read-only"):
        s.vertices[0, 0, 0] = 1.0
    np.testing.assert_array_equal(s.faces, _faces())
    assert s.samples.identity.tolist() == [r[1] for r in rows]
    assert s.samples.source.tolist() == [f"f{k}" for k in range(n)]
    expected_int = [0.0 if r[3] else np.float32(0.25 * k) for k, r in enumerate(rows)]
    np.testing.assert_array_equal(s.samples.intensity, np.array(expected_int, dtype=np.float32))
    np.testing.assert_array_equal(s.labels("au"), labels.astype(np.float32))
    assert s.label_names == ["au"] and s.label_columns("au") == ["AU1", "AU2"]
    np.testing.assert_array_equal(s.landmarks, [0, 5, 29])
    assert s.landmark_names == ["a", "b", "c"]
    np.testing.assert_array_equal(s.regions, np.arange(V) % 3)
    assert s.regions.dtype == np.int16 and s.region_names == ["rest", "nose", "mouth"]
    split = s.split("s1")
    assert split.train.tolist() == [0, 1, 2] and split.test.tolist() == [4, 5] and split.val.tolist() == [7]
    assert s.splits == ["s1"]
    meta = json.loads((tmp_path / "s" / "meta.json").read_text())
    assert meta["format_version"] == 1 and meta["units"] == "mm" and meta["extra_key"] == {"x": 1}
    assert meta["provenance"]["importer"] == "unit-test" and "created" in meta["provenance"]
    assert meta["provenance"]["facefactor_version"]
    # the hand-written .npy header is a valid numpy header
    with open(tmp_path / "s" / "vertices.npy", "rb") as fh:
        version = np.lib.format.read_magic(fh)
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
    assert shape == (n, V, 3) and not fortran and dtype == np.float32


def test_batched_add_equals_per_item(tmp_path):
    rows, stacked = _samples()
    a = _write(tmp_path / "a", rows)
    with StoreWriter(tmp_path / "b", name="test", faces=_faces(), num_vertices=V) as w:
        w.add(stacked, [r[1] for r in rows], [r[2] for r in rows], is_neutral=[r[3] for r in rows],
              source=[f"file{k}.obj" for k in range(len(rows))])
    b = Store.open(tmp_path / "b")
    np.testing.assert_array_equal(a.vertices, b.vertices)
    for field in ("identity", "expression", "intensity", "is_neutral", "source"):
        np.testing.assert_array_equal(getattr(a.samples, field), getattr(b.samples, field))


def test_lookups(tmp_path):
    rows, _ = _samples(n_ids=3, n_exp=3)
    rows = rows[3:] + rows[:3]  # id1 first: first-appearance order differs from sorted order
    s = _write(tmp_path / "s", rows)
    assert s.identities() == ["id1", "id2", "id0"]
    assert s.expressions() == ["neutral", "exp1", "exp2"]
    naive = [k for k, r in enumerate(rows) if r[1] == "id2"]
    assert s.indices(identity="id2").tolist() == naive
    assert s.indices(identity="id2", expression="exp1").tolist() == [naive[1]]
    assert s.indices(expression=["exp1", "exp2"]).tolist() == [k for k, r in enumerate(rows) if r[2] != "neutral"]
    assert s.indices().tolist() == list(range(len(rows)))
    assert s.indices(identity="id0").dtype == np.int64
    assert s.neutral_index("id0") == 6 and s.neutral_index("id1") == 0
    assert s.neutral_indices().tolist() == [0, 3, 6]
    assert s.identity_ids.tolist() == [0, 0, 0, 1, 1, 1, 2, 2, 2]
    with pytest.raises(ValueError, match="unknown identity 'id9'"):
        s.indices(identity="id9")
    with pytest.raises(ValueError, match="has no split 'nope'"):
        s.split("nope")
    with pytest.raises(ValueError, match="has no label 'au'"):
        s.labels("au")


def test_neutral_missing(tmp_path):
    rows, _ = _samples(n_ids=2, n_exp=2)
    rows[2] = (rows[2][0], "id1", "exp9", False)
    s = _write(tmp_path / "s", rows)
    assert s.neutral_index("id1") is None
    with pytest.raises(ValueError, match="1 identity has no neutral sample.*in store.*'id1'"):
        s.neutral_indices()


def test_mean_face_and_bbox_chunked(tmp_path, monkeypatch):
    rows, stacked = _samples(n_ids=4, n_exp=5)
    s = _write(tmp_path / "s", rows)
    monkeypatch.setattr(store_mod, "_CHUNK_BYTES", V * 12 * 3)  # 3 samples per chunk
    as32 = stacked.astype(np.float32).astype(np.float64)
    naive = np.zeros((V, 3))
    for k in range(len(rows)):
        naive += as32[k]
    np.testing.assert_allclose(s.mean_face(), naive / len(rows), rtol=0, atol=1e-12)
    assert s.mean_face().dtype == np.float64
    idx = [7, 1, 13, 1]
    np.testing.assert_allclose(s.mean_face(idx), as32[idx].mean(0), atol=1e-12)
    lo, hi = s.bounding_box()
    np.testing.assert_array_equal(lo, as32.min(axis=(0, 1)))
    np.testing.assert_array_equal(hi, as32.max(axis=(0, 1)))
    with pytest.raises(ValueError, match="indices is empty"):
        s.mean_face([])
    with pytest.raises(ValueError, match="out of range"):
        s.mean_face([0, 99])


def test_torch_dataloader_streams_with_workers(tmp_path):
    torch = pytest.importorskip("torch")
    rows, stacked = _samples(n_ids=3, n_exp=4)
    s = _write(tmp_path / "s", rows)
    ds = s.torch_dataset(indices=[1, 3, 5, 7, 9, 11])
    assert isinstance(ds, torch.utils.data.Dataset) and len(ds) == 6
    loader = torch.utils.data.DataLoader(ds, batch_size=4, num_workers=2, shuffle=False)
    batches = list(loader)
    verts = torch.cat([b["vertices"] for b in batches])
    assert verts.dtype == torch.float32 and verts.shape == (6, V, 3)
    np.testing.assert_array_equal(verts.numpy(), stacked[[1, 3, 5, 7, 9, 11]].astype(np.float32))
    assert torch.cat([b["index"] for b in batches]).tolist() == [1, 3, 5, 7, 9, 11]
    assert torch.cat([b["identity"] for b in batches]).tolist() == s.identity_ids[[1, 3, 5, 7, 9, 11]].tolist()
    assert torch.cat([b["is_neutral"] for b in batches]).tolist() == [False] * 6
    item = s.torch_dataset()[4]
    assert item["is_neutral"] is True and item["expression"] == 0 and item["intensity"] == 0.0
    # the dataset pickles (for spawn/forkserver workers) by class name and without its memory map
    ds[0]
    assert ds._vertices is not None
    clone = pickle.loads(pickle.dumps(ds))
    assert type(clone) is type(ds) and clone._vertices is None
    np.testing.assert_array_equal(clone[2]["vertices"].numpy(), stacked[5].astype(np.float32))


def test_exception_leaves_nothing(tmp_path):
    rows, _ = _samples()
    with pytest.raises(RuntimeError, match="boom"):
        with StoreWriter(tmp_path / "s", name="x", faces=_faces(), num_vertices=V) as w:
            w.add(rows[0][0], "a", "b")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_writer_validation(tmp_path):
    rows, _ = _samples()
    with pytest.raises(ValueError, match=r"expected vertices of shape \(V, 3\) or \(B, V, 3\) with V=30, got \(29, 3\)"):
        with StoreWriter(tmp_path / "s", name="x", faces=_faces(), num_vertices=V) as w:
            w.add(np.zeros((29, 3)), "a", "b", source="bad.obj")
    bad = np.zeros((V, 3))
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"non-finite vertex coordinates .* sample 1 \(x.obj\)"):
        with StoreWriter(tmp_path / "s", name="x", faces=_faces(), num_vertices=V) as w:
            w.add(rows[0][0], "a", "b")
            w.add(bad, "a", "c", source="x.obj")
    with pytest.raises(ValueError, match="face vertex indices must lie in"):
        StoreWriter(tmp_path / "s", name="x", faces=_faces() + 1, num_vertices=V)
    with pytest.raises(ValueError, match="3 samples were added .* num_samples=4"):
        with StoreWriter(tmp_path / "s", name="x", faces=_faces(), num_vertices=V, num_samples=4) as w:
            for r in rows[:3]:
                w.add(r[0], r[1], r[2])
    with pytest.raises(ValueError, match="split 'sp' test index 12 is out of range for 3 samples"):
        with StoreWriter(tmp_path / "s", name="x", faces=_faces(), num_vertices=V) as w:
            for r in rows[:3]:
                w.add(r[0], r[1], r[2])
            w.add_split("sp", [0], [12])
    with pytest.raises(ValueError, match="samples in both train and test"):
        with StoreWriter(tmp_path / "s", name="x", faces=_faces(), num_vertices=V) as w:
            w.add_split("sp", [0, 1], [1])
    with pytest.raises(ValueError, match="no samples were added"):
        with StoreWriter(tmp_path / "s", name="x", faces=_faces(), num_vertices=V):
            pass
    with pytest.raises(ValueError, match="region ids must lie in"):
        with StoreWriter(tmp_path / "s", name="x", faces=_faces(), num_vertices=V) as w:
            w.set_regions(np.full(V, 3), ["a", "b"])
    assert list(tmp_path.iterdir()) == []


def test_overwrite_rules(tmp_path):
    rows, _ = _samples()
    _write(tmp_path / "s", rows[:2])
    with pytest.raises(FileExistsError, match="already exists"):
        _write(tmp_path / "s", rows)
    s = _write(tmp_path / "s", rows, overwrite=True)
    assert len(s) == len(rows)
    precious = tmp_path / "home"
    precious.mkdir()
    (precious / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match="refusing to overwrite .*not a dataset store"):
        _write(precious, rows, overwrite=True)
    assert (precious / "notes.txt").read_text() == "keep me"


def test_killed_writer_leaves_recognisable_directory(tmp_path):
    script = textwrap.dedent(f"""
        import os, numpy as np
        from facefactor.data import StoreWriter
        w = StoreWriter({str(tmp_path / 'out')!r}, name='x', faces=np.array([[0, 1, 2]]), num_vertices=3)
        w.add(np.zeros((3, 3)), 'a', 'b')
        os._exit(9)  # killed: no clean-up runs
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert proc.returncode == 9, proc.stderr
    leftovers = sorted(p for p in tmp_path.iterdir() if p.name != ".out.lock")
    assert len(leftovers) == 1 and leftovers[0].name.startswith(".out.partial-")
    assert (leftovers[0] / PARTIAL_MARKER).exists()
    assert '"pid": ' in (tmp_path / ".out.lock").read_text()  # the killed writer's lock, now stale
    with pytest.raises(FileNotFoundError, match=r"no dataset store at .*out \(\.out\.partial-.* unfinished store"):
        Store.open(tmp_path / "out")
    with pytest.raises(ValueError, match="unfinished dataset store: its writer did not finish"):
        Store.open(leftovers[0])


@pytest.mark.parametrize("damage, match", [
    ("no_meta", "has no meta.json"),
    ("truncated_meta", "meta.json: not valid JSON"),
    ("version", "format_version 7 is not supported"),
    ("count", r"vertices.npy: expected shape \(13, 30, 3\)"),
    ("truncated_vertices", "vertices.npy: unreadable array"),
    ("samples", "samples.csv: has 11 samples, meta.json says 12"),
    ("faces", r"faces.npy: face vertex indices must lie in \[0, 30\)"),
    ("landmarks", r"landmarks.npy: landmark vertex indices must lie in \[0, 30\)"),
    ("regions", r"regions.npy: region ids must lie in \[0, 2\)"),
    ("splits", "split 'bad' test index 40 is out of range for 12 samples"),
    ("vocab", "identities .* disagree with samples.csv"),
])
def test_damaged_store_errors(tmp_path, damage, match):
    rows, _ = _samples()
    s = _write(tmp_path / "s", rows)
    p = s.path
    meta = json.loads((p / "meta.json").read_text())
    if damage == "no_meta":
        (p / "meta.json").unlink()
    elif damage == "truncated_meta":
        (p / "meta.json").write_text((p / "meta.json").read_text()[:40])
    elif damage in ("version", "count", "vocab"):
        key, value = {"version": ("format_version", 7), "count": ("num_samples", 13),
                      "vocab": ("identities", ["id2", "id1", "id0"])}[damage]
        meta[key] = value
        (p / "meta.json").write_text(json.dumps(meta))
    elif damage == "truncated_vertices":
        data = (p / "vertices.npy").read_bytes()
        (p / "vertices.npy").write_bytes(data[: len(data) // 2])
    elif damage == "samples":
        lines = (p / "samples.csv").read_text().splitlines()
        (p / "samples.csv").write_text("\n".join(lines[:-1]) + "\n")
    elif damage == "faces":
        np.save(p / "faces.npy", _faces() + 5)
    elif damage == "landmarks":
        np.save(p / "landmarks.npy", np.array([3, 30], dtype=np.int64))
    elif damage == "regions":
        np.save(p / "regions.npy", np.full(V, 2, dtype=np.int16))
        meta["region_names"] = ["a", "b"]
        (p / "meta.json").write_text(json.dumps(meta))
    elif damage == "splits":
        (p / "splits.json").write_text(json.dumps({"bad": {"train": [0], "test": [40]}}))
    with pytest.raises(ValueError, match=match):
        Store.open(p)


def test_open_missing_and_not_a_store(tmp_path):
    with pytest.raises(FileNotFoundError, match="no dataset store at"):
        Store.open(tmp_path / "nothing")
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="is not a dataset store"):
        Store.open(tmp_path / "file")
