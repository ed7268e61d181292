"""The ICT face model loader: npz and ICT-FaceKit clone give the same arrays."""

import numpy as np
import pytest

from facefactor.data.ict import _FACE_POLYGONS, _FACE_VERTICES, find_ict, load_ict


@pytest.fixture(scope="module")
def ict_npz():
    try:
        return find_ict()
    except FileNotFoundError:
        pytest.skip("ICT data not available")


def _write_quad_obj(path, verts_cm, quads, extra_verts=3):
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in verts_cm]
    # the real head continues past the face region: extra vertices and polygons must be ignored
    lines += [f"v {100 + k} 0 0" for k in range(extra_verts)]
    lines += ["f " + " ".join(str(i + 1) for i in q) for q in quads]
    n = len(verts_cm)
    lines.append(f"f {n + 1} {n + 2} {n + 3}")
    path.write_text("\n".join(lines) + "\n")


def test_narrow_region(ict_npz):
    m = load_ict(ict_npz, region="narrow")
    assert m.neutral.shape == (6706, 3) and m.faces.shape == (13120, 3)
    assert m.identity_modes.shape == (100, 6706, 3) and m.expression_modes.shape == (53, 6706, 3)
    assert m.faces.max() < 6706 and m.landmarks.max() < 6706
    full = load_ict(ict_npz, region="full")
    assert full.neutral.shape == (9409, 3)
    np.testing.assert_array_equal(full.neutral[:6706], m.neutral)


def test_bad_region_and_path(tmp_path):
    with pytest.raises(ValueError, match="region must be"):
        load_ict(tmp_path, region="wide")
    with pytest.raises(FileNotFoundError, match="not found"):
        load_ict(tmp_path / "nope.npz")
    (tmp_path / "bad.npz").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="not a readable ICT npz"):
        load_ict(tmp_path / "bad.npz")
    with pytest.raises(FileNotFoundError, match="not an ICT-FaceKit clone"):
        load_ict(tmp_path)


@pytest.mark.slow
def test_facekit_clone_matches_npz(ict_npz, tmp_path):
    full = load_ict(ict_npz, region="full")
    tris = full.faces
    assert tris.shape[0] == 2 * _FACE_POLYGONS
    # rebuild the quads the npz split by the fan rule (0,1,2), (0,2,3)
    a, b = tris[0::2], tris[1::2]
    np.testing.assert_array_equal(a[:, 0], b[:, 0])
    np.testing.assert_array_equal(a[:, 2], b[:, 1])
    quads = np.column_stack([a, b[:, 2]])
    root = tmp_path / "ICT-FaceKit" / "FaceXModel"
    root.mkdir(parents=True)
    _write_quad_obj(root / "generic_neutral_mesh.obj", full.neutral / 10.0, quads)
    for i in range(full.identity_modes.shape[0]):
        _write_quad_obj(root / f"identity{i:03d}.obj", (full.neutral + full.identity_modes[i]) / 10.0, quads)
    for name, shape in zip(full.expression_names, full.expression_modes):
        _write_quad_obj(root / f"{name}.obj", (full.neutral + shape) / 10.0, quads)
    import json

    (root / "vertex_indices.json").write_text(json.dumps({"idx_to_landmark_verts": full.landmarks.tolist()}))
    clone = load_ict(tmp_path / "ICT-FaceKit", region="narrow")
    ref = load_ict(ict_npz, region="narrow")
    np.testing.assert_array_equal(clone.faces, ref.faces)
    np.testing.assert_allclose(clone.neutral, ref.neutral, atol=1e-4)
    np.testing.assert_allclose(clone.identity_modes, ref.identity_modes, atol=1e-4)
    np.testing.assert_allclose(clone.expression_modes, ref.expression_modes, atol=1e-4)
    assert clone.expression_names == ref.expression_names
    assert clone.neutral.shape[0] == 6706 and _FACE_VERTICES == 9409
