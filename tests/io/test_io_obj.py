"""Tests for facefactor.io.obj against a slow line-by-line reference parser and trimesh."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from facefactor.io import MeshFormatError, read_mesh, read_obj, write_obj


def naive_obj(text: str) -> tuple[np.ndarray, np.ndarray]:
    """The obvious OBJ reader: one line at a time, fan (0, i, i+1)."""
    vertices, faces = [], []
    for line in text.splitlines():
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        if words[0] == "v":
            vertices.append([float(w) for w in words[1:4]])
        elif words[0] == "f":
            idx = []
            for w in words[1:]:
                i = int(w.split("/")[0])
                idx.append(i - 1 if i > 0 else len(vertices) + i)
            faces += [(idx[0], idx[k], idx[k + 1]) for k in range(1, len(idx) - 1)]
    return np.array(vertices, dtype=np.float64), np.array(faces, dtype=np.int64).reshape(-1, 3)


def random_obj(rng: np.random.Generator, n_vertices: int = 40, n_faces: int = 60) -> str:
    """An OBJ mixing every face-token style, polygons, negative indices, interleaved v/f lines,
    comments, blank lines, CRLF and leading blanks."""
    out, defined = ["# random OBJ", "mtllib x.mtl", "o thing"], 0
    for _ in range(n_vertices // 2):
        out.append("v " + " ".join(f"{x:.6f}" for x in rng.normal(size=3)))
        defined += 1
    out += ["vt 0.5 0.5", "vn 0 0 1", "g group", "s off", "usemtl skin", ""]
    styles = ["{v}", "{v}/1", "{v}/1/1", "{v}//1"]
    for k in range(n_faces):
        if k == n_faces // 2:  # interleave the rest of the vertices
            for _ in range(n_vertices - n_vertices // 2):
                out.append("  v\t" + " ".join(f"{x:.6e}" for x in rng.normal(size=3)) + " 1.0")
                defined += 1
        n = int(rng.integers(3, 7))
        refs = []
        for i in rng.integers(0, defined, size=n):
            v = int(i) + 1 if rng.random() < 0.7 else int(i) - defined  # 1-based or relative
            refs.append(styles[int(rng.integers(4))].format(v=v))
        out.append("f " + " ".join(refs) + ("  # a comment" if k % 7 == 0 else ""))
    return "\r\n".join(out) + "\r\n"


@pytest.mark.parametrize("seed", range(5))
def test_matches_naive_reader(write_file, seed):
    text = random_obj(np.random.default_rng(seed))
    mesh = read_obj(write_file("r.obj", text))
    vertices, faces = naive_obj(text)
    np.testing.assert_array_equal(mesh.vertices, vertices)
    np.testing.assert_array_equal(mesh.faces, faces)


def test_token_styles_and_fan_rule(write_file):
    text = ("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0.5 2 0\nvt 0 0\nvn 0 0 1\n"
            "f 1 2 3\nf 1/1 3/1 4/1\nf 1/1/1 2/1/1 3/1/1 4/1/1\nf 1//1 2//1 3//1 4//1 5//1\n"
            "f -5 -4 -3\n")
    mesh = read_obj(write_file("t.obj", text))
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2], [0, 2, 3],
                                               [0, 1, 2], [0, 2, 3],
                                               [0, 1, 2], [0, 2, 3], [0, 3, 4],
                                               [0, 1, 2]])


def test_relative_indices_count_from_the_vertices_above(write_file):
    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\nv 5 5 5\nf -4 -3 -1\n"
    mesh = read_obj(write_file("r.obj", text))
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2], [0, 1, 3]])


def test_vertex_values_after_xyz_are_ignored(write_file):
    text = "v 0 0 0 1.0\nv 1 0 0 0.1 0.2 0.3\nv 0 1 0\nf 1 2 3\n"
    mesh = read_obj(write_file("c.obj", text))
    np.testing.assert_array_equal(mesh.vertices, [[0, 0, 0], [1, 0, 0], [0, 1, 0]])


def test_vertex_order_is_kept_and_trimesh_default_would_merge(write_file, dup_mesh):
    vertices, faces = dup_mesh
    path = write_obj(write_file("d.obj", ""), vertices, faces)
    mesh = read_obj(path)
    np.testing.assert_array_equal(mesh.vertices, vertices)
    np.testing.assert_array_equal(mesh.faces, faces)
    raw = trimesh.load(path, process=False)
    np.testing.assert_array_equal(mesh.vertices, raw.vertices)
    np.testing.assert_array_equal(mesh.faces, raw.faces)
    processed = trimesh.load(path)  # trimesh's default merges duplicate vertices
    assert len(processed.vertices) == 4 < len(mesh.vertices) == 6


def test_matches_trimesh_without_processing(write_file):
    sphere = trimesh.creation.icosphere(subdivisions=2)
    rng = np.random.default_rng(3)
    order = rng.permutation(len(sphere.vertices))  # a vertex order trimesh would not pick itself
    inverse = np.argsort(order)
    vertices, faces = sphere.vertices[order], inverse[sphere.faces]
    path = write_obj(write_file("s.obj", ""), vertices, faces)
    mesh = read_obj(path)
    raw = trimesh.load(path, process=False)
    np.testing.assert_array_equal(mesh.vertices, raw.vertices)
    np.testing.assert_array_equal(mesh.faces, raw.faces)


def test_round_trip_is_exact_for_float64_and_float32(tmp_path):
    rng = np.random.default_rng(1)
    vertices = rng.normal(scale=100.0, size=(500, 3))
    vertices[:3] = [[1e-300, -0.0, 5e300], [np.pi, np.e, 1 / 3], [0.1, 0.2, 0.3]]
    faces = rng.integers(0, 500, size=(300, 3))
    mesh = read_obj(write_obj(tmp_path / "a.obj", vertices, faces))
    np.testing.assert_array_equal(mesh.vertices, vertices)  # bit-exact with %.17g
    np.testing.assert_array_equal(mesh.faces, faces)
    v32 = vertices[3:].astype(np.float32)
    faces = faces % len(v32)
    mesh32 = read_obj(write_obj(tmp_path / "b.obj", v32, faces))
    np.testing.assert_array_equal(mesh32.vertices.astype(np.float32), v32)
    assert mesh32.vertices.dtype == np.float64


def test_written_file_is_plain_obj(tmp_path):
    path = write_obj(tmp_path / "t.obj", [[0, 0, 0], [1, 0, 0], [0, 0.5, 0]], [[0, 1, 2]])
    assert path.read_text() == "# written by facefactor\nv 0 0 0\nv 1 0 0\nv 0 0.5 0\nf 1 2 3\n"


V3 = "v 0 0 0\nv 1 0 0\nv 0 1 0\n"


@pytest.mark.parametrize("text,match", [
    (V3 + "f 1 2\n", r":4: a face needs at least 3 vertices, got 2"),
    (V3 + "f 1 2 3\nf 1 2", r":5: a face needs at least 3 vertices, got 2"),  # truncated
    ("v 0 0 0\nv 1 0 0\nv 0 1", r":3: a vertex needs 3 coordinates x y z, got 2"),  # truncated
    ("v 0 0 0\nv 1 zero 0\nv 0 1 0\nf 1 2 3\n", r":2: non-numeric vertex coordinate 'zero'"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0,5\nf 1 2 3\n", r":3: non-numeric vertex coordinate '0,5'"),
    ("v 0 0 0\nv 1 nan 0\nv 0 1 0\nf 1 2 3\n", r":2: vertex 1 has a non-finite coordinate"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 -inf\nf 1 2 3\n", r":3: vertex 2 has a non-finite coordinate"),
    (V3 + "f 1 2 3\nf 1 2 4\n", r":5: face index 4 out of range: the file has 3 vertices "
                                r"\(valid 1\.\.3\)"),
    (V3 + "f 0 1 2\n", r":4: face index 0: OBJ indices start at 1"),
    (V3 + "f 1 2 3\nf -1 -2 -4\n", r":5: relative face index -4 refers before the first "
                                   r"vertex: only 3 vertices are defined above this line"),
    ("v 0 0 0\nf 1 -1 -2\nv 1 0 0\nv 0 1 0\n", r":2: relative face index -2 refers before"),
    (V3 + "f 1 2 x\n", r":4: bad face vertex 'x'"),
    (V3 + "f 1 2 3.0\n", r":4: bad face vertex '3\.0'"),
    (V3 + "f 1 2 /1/1\n", r":4: bad face vertex '/1/1'"),
    (V3 + "f 1 2 3/x/1\n", r":4: bad face vertex '3/x/1'"),
    (V3 + "f 1 2 3/+/1\n", r":4: bad face vertex '3/\+/1'"),
    (V3 + "f 1 2 3\nbogus 1 2\n", r":5: unknown OBJ statement 'bogus'"),
    ("# only comments\n\n", r"\.obj: empty mesh: no vertices"),
    ("", r"\.obj: empty mesh: no vertices"),
    (V3 + "vt 0 0\n", r"\.obj: empty mesh: 3 vertices but no faces"),
    ("f 1 2 3\n", r"\.obj: empty mesh: no vertices"),
    (V3 + "f 1 2 \\\n 3\n", r":4: line continuation"),
])
def test_bad_input(write_file, text, match):
    path = write_file("bad.obj", text)
    with pytest.raises(MeshFormatError, match=match) as info:
        read_obj(path)
    assert str(info.value).startswith(str(path) + ":")


def test_binary_garbage(write_file):
    rng = np.random.default_rng(0)
    path = write_file("garbage.obj", rng.integers(0, 256, size=4096, dtype=np.uint8).tobytes())
    with pytest.raises(MeshFormatError, match=r"garbage\.obj:\d+: binary data \(a NUL byte\)"):
        read_mesh(path)
    # printable garbage without NUL bytes is caught as an unknown statement
    text = bytes(rng.integers(33, 127, size=2000, dtype=np.uint8)).replace(b"v", b"w")
    path = write_file("noise.obj", text.replace(b"f", b"g"))
    with pytest.raises(MeshFormatError, match=r"noise\.obj:1: unknown OBJ statement"):
        read_mesh(path)


def test_error_line_numbers_count_every_line(write_file):
    text = "# header\n\nv 0 0 0\n\n# c\nv 1 0 0\nvt 0 0\nv 0 1 0\nf 1 2 3\n\nf 1 2 9\n"
    with pytest.raises(MeshFormatError, match=r"bad\.obj:11: face index 9 out of range"):
        read_obj(write_file("bad.obj", text))
    text = "v 0 0 0\r\nv 1 0 0\r\nv 0 1 0\r\nf 1 2 3\r\nf 1 2 1e3\r\n"
    with pytest.raises(MeshFormatError, match=r"bad\.obj:5: bad face vertex '1e3'"):
        read_obj(write_file("bad.obj", text))


@pytest.mark.slow
def test_not_slower_than_trimesh(tmp_path):
    """The speed bar: a 10k-vertex OBJ reads at least as fast as trimesh reads it."""
    import time

    side = 100
    x, y = np.meshgrid(np.linspace(0, 1, side), np.linspace(0, 1, side))
    vertices = np.stack([x.ravel(), y.ravel(), np.sin(x * y).ravel()], axis=1)
    a = (np.arange(side - 1)[None, :] + side * np.arange(side - 1)[:, None]).ravel()
    faces = np.concatenate([np.stack([a, a + 1, a + side + 1], 1),
                            np.stack([a, a + side + 1, a + side], 1)])
    path = tmp_path / "grid.obj"
    path.write_text("".join(f"v {p:.6f} {q:.6f} {r:.6f}\n" for p, q, r in vertices)
                    + "".join(f"f {i} {j} {k}\n" for i, j, k in faces + 1))

    def best(fn, repeats=5):
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn(path)
            times.append(time.perf_counter() - t0)
        return min(times)

    ours = read_obj(path)
    theirs = trimesh.load(path, process=False)
    np.testing.assert_array_equal(ours.faces, theirs.faces)
    t_ours = best(read_obj)
    t_trimesh = best(lambda p: trimesh.load(p, process=False))
    assert t_ours <= t_trimesh, f"read_obj {t_ours * 1e3:.1f} ms, trimesh {t_trimesh * 1e3:.1f} ms"


def test_obj_with_utf8_bom(tmp_path):
    from facefactor.io import read_mesh

    p = tmp_path / "bom.obj"
    p.write_bytes(b"\xef\xbb\xbfv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nq 1\n")
    with pytest.raises(MeshFormatError, match=r"bom.obj:5: "):  # line numbers still count from the BOM's line
        read_mesh(p)
    p.write_bytes(b"\xef\xbb\xbfv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    m = read_mesh(p)
    np.testing.assert_array_equal(m.faces, [[0, 1, 2]])
    np.testing.assert_array_equal(m.vertices, [[0, 0, 0], [1, 0, 0], [0, 1, 0]])
