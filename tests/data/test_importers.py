"""Importers of every layout on tiny real-format fixtures; units, alignment, topology checks, manifests."""

from __future__ import annotations

import os
import shutil

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from facefactor.data import TopologyMismatchError, import_dataset
from facefactor.data.importers import scan_layout

pytest.importorskip("facefactor.io")


def _import(layout, src, out, **kw):
    kw.setdefault("progress", False)
    return import_dataset(layout, src, out, **kw)


def test_coma(coma_dir, tmp_path, kit):
    s = _import("coma", coma_dir, tmp_path / "store")
    assert len(s) == 2 * 2 * 23 and s.num_vertices == kit.GRID ** 2
    assert s.identities() == ["FaceTalk_170725_00137_TA", "FaceTalk_170728_03272_TA"]
    assert s.expressions() == ["bareteeth", "cheeks_in"]
    # frames in numerical order (lexical order would put 10 right after 1)
    first_seq = s.samples.source[:23].tolist()
    assert first_seq == [f"FaceTalk_170725_00137_TA/bareteeth/bareteeth.{f}.ply" for f in range(1, 24)]
    for k, (i, e, f) in enumerate([(0, 0, 1), (0, 0, 10), (1, 1, 23)]):
        idx = i * 46 + e * 23 + (f - 1)
        np.testing.assert_array_equal(s.vertices[idx], kit.coma_expected(i, e, f))
    np.testing.assert_array_equal(s.faces, kit.grid_faces())
    assert not s.samples.is_neutral.any()
    interp = s.split("coma_interpolation")
    # every sequence: positions 0-9 of its 23 frames are test
    assert interp.test.tolist() == [q * 23 + p for q in range(4) for p in range(10)]
    assert sorted(s.splits) == ["coma_extrapolation_bareteeth", "coma_extrapolation_cheeks_in",
                                "coma_interpolation"]
    ext = s.split("coma_extrapolation_cheeks_in")
    assert set(s.samples.expression[ext.test]) == {"cheeks_in"} and set(s.samples.expression[ext.train]) == {"bareteeth"}
    assert s.meta["provenance"]["importer"] == "coma"
    assert s.meta["provenance"]["source"] == str(coma_dir.resolve())


def test_coma_misnamed_file(coma_dir, tmp_path):
    (coma_dir / "FaceTalk_170725_00137_TA" / "bareteeth" / "extra.ply").write_bytes(b"ply\n")
    with pytest.raises(ValueError, match=r"1 files in .* do not follow the naming .*: "
                                         r"FaceTalk_170725_00137_TA/bareteeth/extra.ply"):
        _import("coma", coma_dir, tmp_path / "store")


def test_facewarehouse(facewarehouse_dir, tmp_path, kit):
    s = _import("facewarehouse", facewarehouse_dir, tmp_path / "store")
    assert s.identities() == ["Tester_1", "Tester_2", "Tester_10"]
    assert s.expressions() == ["shape_0", "shape_1", "shape_2", "shape_10"]
    assert s.samples.is_neutral.tolist() == [True, False, False, False] * 3
    assert s.neutral_indices().tolist() == [0, 4, 8]
    np.testing.assert_array_equal(s.samples.intensity, [0, 1, 1, 1] * 3)
    for k, (t, j) in enumerate([(t, j) for t in (1, 2, 10) for j in (0, 1, 2, 10)]):
        np.testing.assert_array_equal(s.vertices[k], kit.float32(kit.grid_vertices(t, j)))
    assert s.splits == []


def test_facescape(facescape_dir, tmp_path, kit):
    s = _import("facescape", facescape_dir, tmp_path / "store")
    assert s.identities() == ["1", "2", "10"]
    assert s.expressions() == ["neutral", "smile", "mouth_stretch"]
    assert s.samples.is_neutral.tolist() == [True, False, False] * 3
    np.testing.assert_array_equal(s.vertices[5], kit.float32(kit.grid_vertices(2, 10)))


def test_bu3dfe(bu3dfe_dir, tmp_path, kit):
    s = _import("bu3dfe", bu3dfe_dir, tmp_path / "store")
    assert s.identities() == ["F0001", "M0002"]
    assert s.samples.expression.tolist() == ["NE", "HA", "HA", "SU", "NE", "AN", "HA"]
    np.testing.assert_array_equal(s.samples.intensity, [0, 1, 4, 2, 0, 3, 1])
    assert s.samples.is_neutral.tolist() == [True, False, False, False, True, False, False]
    assert s.meta["identity_attributes"] == {"F0001": {"sex": "female", "ethnicity": "WH"},
                                             "M0002": {"sex": "male", "ethnicity": "WH"}}
    assert s.meta["provenance"]["ignored_non_f3d_files"] == 1
    np.testing.assert_array_equal(s.vertices[5], kit.float32(kit.grid_vertices(2, 13)))


def test_bu3dfe_bad_names(bu3dfe_dir, tmp_path, kit):
    f = kit.grid_faces()
    bad = kit.write_wrl(bu3dfe_dir / "F0003_NE02WH_F3D.wrl", kit.grid_vertices(0, 0), f)
    with pytest.raises(ValueError, match="F0003_NE02WH_F3D.wrl: intensity 02 is invalid for NE"):
        _import("bu3dfe", bu3dfe_dir, tmp_path / "store")
    bad.rename(bu3dfe_dir / "F0003_XX01WH_F3D.wrl")
    with pytest.raises(ValueError, match="unknown BU-3DFE expression code 'XX'"):
        _import("bu3dfe", bu3dfe_dir, tmp_path / "store")
    (bu3dfe_dir / "F0003_XX01WH_F3D.wrl").rename(bu3dfe_dir / "scan.wrl")
    with pytest.raises(ValueError, match="1 files in .* do not follow the naming .*: scan.wrl"):
        _import("bu3dfe", bu3dfe_dir, tmp_path / "store")


def test_manifest(manifest_csv, tmp_path, kit):
    s = _import("manifest", manifest_csv, tmp_path / "store")
    assert s.identities() == ["alice", "bob"] and s.expressions() == ["neutral", "smile", "frown"]
    assert s.samples.is_neutral.tolist() == [True, False, False] * 2
    np.testing.assert_array_equal(s.samples.intensity, [0, 0.5, 1.0] * 2)
    assert s.samples.source.tolist()[2] == "meshes/alice/frown.ply"
    np.testing.assert_array_equal(s.vertices[4], kit.float32(kit.grid_vertices(1, 1)))
    # a folder holding manifest.csv works too
    assert len(_import("manifest", manifest_csv.parent, tmp_path / "store2")) == 6


@pytest.mark.parametrize("path, match", [
    ("/etc/passwd", "absolute path '/etc/passwd' is not allowed"),
    ("../outside.obj", r"path '../outside.obj' escapes the manifest's folder"),
    ("meshes/../../outside.obj", "escapes the manifest's folder"),
    ("link/outside.obj", "leads outside the manifest's folder .* through a symlink"),
    ("meshes/missing.obj", "mesh 'meshes/missing.obj' does not exist"),
])
def test_manifest_rejects_escapes(manifest_csv, tmp_path, kit, path, match):
    kit.write_obj(tmp_path / "outside.obj", kit.grid_vertices(0, 0), kit.grid_faces())
    os.symlink(tmp_path, manifest_csv.parent / "link")
    with open(manifest_csv, "a") as fh:
        fh.write(f"{path},carol,neutral,0\n")
    error = FileNotFoundError if "missing" in path else ValueError
    with pytest.raises(error, match=r"manifest.csv:8: .*" + match):
        _import("manifest", manifest_csv, tmp_path / "store")
    assert not (tmp_path / "store").exists()


def test_manifest_inside_symlink_allowed_and_header_errors(manifest_csv, tmp_path):
    os.symlink(manifest_csv.parent / "meshes", manifest_csv.parent / "alias")
    shutil.copy(manifest_csv.parent / "meshes/bob/smile.obj", manifest_csv.parent / "meshes/bob/smile2.obj")
    text = manifest_csv.read_text()
    with open(manifest_csv, "a") as fh:
        fh.write("alias/bob/smile2.obj,carol,neutral,0\n")
    assert len(_import("manifest", manifest_csv, tmp_path / "store")) == 7
    # the same file through the symlink is the same mesh: listed twice
    manifest_csv.write_text(text + "alias/bob/smile.obj,carol,neutral,0\n")
    with pytest.raises(ValueError, match=r"manifest.csv:8: mesh 'alias/bob/smile.obj' is already listed at line "
                                         r"\d: one mesh under two labels \(bob/smile and carol/neutral\)"):
        _import("manifest", manifest_csv, tmp_path / "s1")
    manifest_csv.write_text("file,identity,expression\nx.obj,a,b\n")
    with pytest.raises(ValueError, match=r"manifest.csv:1: the header must name path, identity and expression; "
                                         "missing path"):
        _import("manifest", manifest_csv, tmp_path / "s2")
    manifest_csv.write_text("path,identity,expression,mood\nx.obj,a,b,c\n")
    with pytest.raises(ValueError, match="unknown column.*mood"):
        _import("manifest", manifest_csv, tmp_path / "s2")
    manifest_csv.write_text("path,identity,expression,intensity\nmeshes/bob/smile.obj,a,b,strong\n")
    with pytest.raises(ValueError, match="manifest.csv:2: intensity 'strong' is not a number"):
        _import("manifest", manifest_csv, tmp_path / "s2")


def test_units(facewarehouse_dir, tmp_path, kit):
    for units, factor in (("cm", 10.0), ("m", 1000.0)):
        s = _import("facewarehouse", facewarehouse_dir, tmp_path / units, units=units)
        np.testing.assert_array_equal(s.vertices[1], kit.float32(kit.grid_vertices(1, 1) * factor))
        assert s.meta["provenance"]["options"]["units"] == units
    with pytest.raises(ValueError, match="unknown units 'inch'"):
        _import("facewarehouse", facewarehouse_dir, tmp_path / "x", units="inch")


def _rigid_copies(root, kit, motions):
    """FaceWarehouse-like folder: Tester_1 whose shape_j is shape_0 moved rigidly by motions[j]."""
    base = kit.grid_vertices(0, 0)
    f = kit.grid_faces()
    for j, (r, t) in enumerate(motions):
        kit.write_obj(root / "Tester_1" / "Blendshape" / f"shape_{j}.obj", base @ r.T + t, f)
    return base


def test_align_recovers_rigid_motion(tmp_path, kit):
    motions = [(np.eye(3), np.zeros(3))] + [
        (Rotation.from_euler("zyx", a, degrees=True).as_matrix(), np.array(t))
        for a, t in (([10, 5, -3], [2.0, 3.0, -40.0]), ([-25, 30, 15], [100.0, 0.0, 7.0]))]
    base = _rigid_copies(tmp_path / "fw", kit, motions)
    # the first neutral (shape_0) is the reference: every mesh lands back on it
    s = _import("facewarehouse", tmp_path / "fw", tmp_path / "store", align=True)
    for k in range(3):
        np.testing.assert_allclose(s.vertices[k], base, atol=1e-4)
    assert s.meta["provenance"]["alignment"]["reference"] == "Tester_1/Blendshape/shape_0.obj"
    # without --align the motion is kept
    raw = _import("facewarehouse", tmp_path / "fw", tmp_path / "raw")
    assert np.abs(raw.vertices[2] - base).max() > 10
    # to a template (read in the same units as the meshes: here cm, like the meshes)
    r, t = Rotation.from_euler("x", 90, degrees=True).as_matrix(), np.array([0.0, 1.0, 2.0])
    template = base @ r.T + t
    kit.write_obj(tmp_path / "template.obj", template, kit.grid_faces())
    s2 = _import("facewarehouse", tmp_path / "fw", tmp_path / "store2", align_template=tmp_path / "template.obj",
                 units="cm")
    for k in range(3):
        np.testing.assert_allclose(s2.vertices[k], template * 10, atol=1e-3)
    kit.write_obj(tmp_path / "small.obj", base[:10], np.array([[0, 1, 2]]))
    with pytest.raises(ValueError, match="alignment template .*small.obj has 10 vertices, the meshes have 225"):
        _import("facewarehouse", tmp_path / "fw", tmp_path / "store3", align_template=tmp_path / "small.obj")


def _add_mismatched(facewarehouse_dir, kit):
    f = kit.grid_faces()
    kit.write_obj(facewarehouse_dir / "Tester_2" / "Blendshape" / "shape_1.obj", kit.grid_vertices(2, 1)[:200],
                  f[f.max(1) < 200])
    kit.write_obj(facewarehouse_dir / "Tester_10" / "Blendshape" / "shape_2.obj", kit.grid_vertices(10, 2), f[:, ::-1])


def test_mismatched_topology_reported_together(facewarehouse_dir, tmp_path, kit):
    _add_mismatched(facewarehouse_dir, kit)
    nf_small = int((kit.grid_faces().max(1) < 200).sum())
    with pytest.raises(TopologyMismatchError) as info:
        _import("facewarehouse", facewarehouse_dir, tmp_path / "store")
    msg = str(info.value)
    assert "2 of 12 meshes differ in topology from the first, Tester_1/Blendshape/shape_0.obj (V=225, F=392)" in msg
    assert f"Tester_2/Blendshape/shape_1.obj (V=200, F={nf_small})" in msg
    assert "Tester_10/Blendshape/shape_2.obj (V=225, F=392, different faces)" in msg
    assert "--skip-mismatched" in msg
    assert not (tmp_path / "store").exists() and [p.name for p in tmp_path.iterdir()] == ["fw"]
    notes = []
    s = _import("facewarehouse", facewarehouse_dir, tmp_path / "store", skip_mismatched=True, log=notes.append)
    assert len(s) == 10 and "Tester_2/Blendshape/shape_1.obj" not in s.samples.source.tolist()
    assert notes and notes[0].startswith("skipped 2 of 12 meshes")
    assert [d["source"] for d in s.meta["provenance"]["skipped"]] == ["Tester_2/Blendshape/shape_1.obj",
                                                                       "Tester_10/Blendshape/shape_2.obj"]


def test_workers_give_the_same_store(facewarehouse_dir, tmp_path):
    a = _import("facewarehouse", facewarehouse_dir, tmp_path / "a", workers=1, align=True)
    b = _import("facewarehouse", facewarehouse_dir, tmp_path / "b", workers=2, align=True)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.samples.source, b.samples.source)


def test_unreadable_mesh_names_the_file(facewarehouse_dir, tmp_path):
    (facewarehouse_dir / "Tester_2" / "Blendshape" / "shape_2.obj").write_text("v 1 2 x\nf 1 2 3\n")
    for workers in (1, 2):
        with pytest.raises(ValueError, match=r"Tester_2/Blendshape/shape_2.obj"):
            _import("facewarehouse", facewarehouse_dir, tmp_path / "store", workers=workers)
        assert not (tmp_path / "store").exists()


def test_scan_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="coma source .*nope does not exist"):
        scan_layout("coma", tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no meshes found in .*empty for layout facescape"):
        scan_layout("facescape", tmp_path / "empty")
    with pytest.raises(ValueError, match="unknown layout 'xyz'"):
        scan_layout("xyz", tmp_path)
    (tmp_path / "fw" / "Tester_3").mkdir(parents=True)
    with pytest.raises(ValueError, match="Tester_3 has no Blendshape folder"):
        scan_layout("facewarehouse", tmp_path / "fw")


# ---------------------------------------------------------------------------------------------
# Hostile and careless manifests: one line naming the file and the line, never a traceback


def test_manifest_oversized_cell_and_encoding_errors_name_the_file(manifest_csv, tmp_path):
    text = manifest_csv.read_text()
    manifest_csv.write_text(text + "meshes/bob/smile.obj,carol," + "x" * 140_000 + ",0\n")
    with pytest.raises(ValueError, match=r"manifest.csv:8: malformed CSV \(field larger than field limit"):
        _import("manifest", manifest_csv, tmp_path / "s1")
    manifest_csv.write_bytes((text + "meshes/bob/smile.obj,Jos\xe9,smile,0\n").encode("latin-1"))
    with pytest.raises(ValueError, match=r"manifest.csv:8: not UTF-8 text \(byte 0xe9 at offset \d+\); save the "
                                         "manifest as UTF-8"):
        _import("manifest", manifest_csv, tmp_path / "s2")
    manifest_csv.write_text(text + 'meshes/bob/smile.obj,"carol,smile,0\n')
    with pytest.raises(ValueError, match=r"manifest.csv:8: expected 4 fields, got 2"):  # an unclosed quote
        _import("manifest", manifest_csv, tmp_path / "s3")
    manifest_csv.write_bytes(text.encode() + b"a\0b,c,d,0\n")
    with pytest.raises(ValueError, match=r"manifest.csv:8: binary data"):
        _import("manifest", manifest_csv, tmp_path / "s4")
    manifest_csv.write_bytes(b"\xef\xbb\xbf" + text.encode())  # a BOM is fine
    assert len(_import("manifest", manifest_csv, tmp_path / "s5")) == 6
    assert not any((tmp_path / f"s{i}").exists() for i in range(1, 5))


def test_manifest_duplicates_refused_two_neutrals_warned(manifest_csv, tmp_path, capsys):
    text = manifest_csv.read_text()
    rows = text.splitlines()
    manifest_csv.write_text(text + rows[3] + "\n")  # the same row again
    with pytest.raises(ValueError, match=r"manifest.csv:8: mesh 'meshes/alice/frown.ply' is already listed at "
                                         r"line 4: the same row twice; list each mesh once"):
        _import("manifest", manifest_csv, tmp_path / "s1")
    manifest_csv.write_text(text + "meshes/alice/smile.obj,bob,happy,1\n")  # one file, two labels
    with pytest.raises(ValueError, match=r"manifest.csv:8: mesh 'meshes/alice/smile.obj' is already listed at "
                                         r"line 3: one mesh under two labels \(alice/smile and bob/happy\)"):
        _import("manifest", manifest_csv, tmp_path / "s2")
    shutil.copy(manifest_csv.parent / "meshes/bob/smile.obj", manifest_csv.parent / "meshes/bob/n2.obj")
    manifest_csv.write_text(text + "meshes/bob/n2.obj,bob,neutral,0\n")  # a second neutral: legitimate
    store = _import("manifest", manifest_csv, tmp_path / "s3")
    err = capsys.readouterr().err
    assert "warning: " in err and "identity 'bob' has 2 neutrals (lines 5, 8); all are kept, and the first " \
                                  "(line 5) is its reference neutral" in err
    assert len(store) == 7 and store.neutral_index("bob") == 3
