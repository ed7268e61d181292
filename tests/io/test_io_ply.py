"""Tests for facefactor.io.ply: ASCII and binary (both byte orders), checked against trimesh."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from facefactor.io import MeshFormatError, read_mesh, read_ply, write_ply


def ply_header(fmt: str, n_vertices: int, n_faces: int, vertex_props: str = "float x\nfloat y\n"
               "float z", face_prop: str = "list uchar int vertex_indices", extra: str = "") -> str:
    props = "".join(f"property {p}\n" for p in vertex_props.split("\n"))
    return (f"ply\nformat {fmt} 1.0\ncomment made by a test\nobj_info nothing\n"
            f"element vertex {n_vertices}\n{props}"
            f"element face {n_faces}\nproperty {face_prop}\n{extra}end_header\n")


def binary_ply(vertices, polygons, order="<", vtype="f4", ctype="u1", itype="i4",
               extra_vertex=False, face_flags=False, trailing_element=False) -> bytes:
    """A binary PLY built with numpy records, optionally with properties readers must skip."""
    fmt = "binary_little_endian" if order == "<" else "binary_big_endian"
    names = {"f4": "float", "f8": "double", "i2": "short", "u1": "uchar", "i4": "int",
             "u4": "uint", "u2": "ushort", "i1": "char"}
    vprops = [("x", vtype), ("y", vtype), ("z", vtype)]
    if extra_vertex:
        vprops = [("nx", "f4")] + vprops + [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    face_prop = f"list {names[ctype]} {names[itype]} vertex_indices"
    extra = ""
    if trailing_element:
        extra = "element material 2\nproperty list uchar float rgb\n"
    header = ply_header(fmt, len(vertices), len(polygons),
                        "\n".join(f"{names[t]} {n}" for n, t in vprops), face_prop,
                        ("property int flags\n" if face_flags else "") + extra)
    rec = np.zeros(len(vertices), dtype=[(n, order + t) for n, t in vprops])
    for k, axis in enumerate("xyz"):
        rec[axis] = vertices[:, k]
    body = [header.encode(), rec.tobytes()]
    for poly in polygons:
        body.append(np.array([len(poly)], order + ctype).tobytes())
        body.append(np.array(poly, order + itype).tobytes())
        if face_flags:
            body.append(np.array([7], order + "i4").tobytes())
    if trailing_element:
        for n in (3, 1):
            body.append(np.array([n], "u1").tobytes() + np.ones(n, order + "f4").tobytes())
    return b"".join(body)


@pytest.fixture
def sphere():
    s = trimesh.creation.icosphere(subdivisions=1)
    return s.vertices.astype(np.float32).astype(np.float64), s.faces.astype(np.int64)


@pytest.mark.parametrize("order", ["<", ">"])
@pytest.mark.parametrize("vtype,ctype,itype", [("f4", "u1", "i4"), ("f8", "i4", "u4"),
                                               ("i2", "u1", "u2")])
def test_binary_matches_trimesh(write_file, sphere, order, vtype, ctype, itype):
    vertices, faces = sphere
    vertices = np.round(vertices * 100) if vtype == "i2" else vertices
    path = write_file("b.ply", binary_ply(vertices, faces, order, vtype, ctype, itype))
    mesh = read_ply(path)
    np.testing.assert_array_equal(mesh.vertices, vertices)
    np.testing.assert_array_equal(mesh.faces, faces)
    raw = trimesh.load(path, process=False)
    np.testing.assert_array_equal(mesh.vertices, raw.vertices)
    np.testing.assert_array_equal(mesh.faces, raw.faces)


def test_binary_skips_other_properties_and_elements(write_file, sphere):
    vertices, faces = sphere
    data = binary_ply(vertices, faces, ">", extra_vertex=True, face_flags=True,
                      trailing_element=True)
    mesh = read_ply(write_file("x.ply", data))
    np.testing.assert_array_equal(mesh.vertices, vertices)
    np.testing.assert_array_equal(mesh.faces, faces)


def test_binary_polygons_of_mixed_sizes_are_fanned(write_file):
    vertices = np.arange(24, dtype=np.float64).reshape(8, 3)
    polygons = [[0, 1, 2, 3], [4, 5, 6], [0, 2, 4, 6, 7]]
    expected = [[0, 1, 2], [0, 2, 3], [4, 5, 6], [0, 2, 4], [0, 4, 6], [0, 6, 7]]
    for flags in (False, True):
        mesh = read_ply(write_file("p.ply", binary_ply(vertices, polygons, face_flags=flags)))
        np.testing.assert_array_equal(mesh.faces, expected)
    quads = [[0, 1, 2, 3], [4, 5, 6, 7]]  # all the same size: the fixed-record path
    mesh = read_ply(write_file("q.ply", binary_ply(vertices, quads)))
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])


def test_ascii_with_extra_properties_and_vertex_index(write_file):
    header = ply_header("ascii", 4, 2, "float x\nfloat y\nfloat z\nuchar red",
                        "list int uint vertex_index")
    body = "0 0 0 255\n1 0 0 0\n1 1 0 1\n0 1 0 2\n4 0 1 2 3\n3 3 2 1\n"
    mesh = read_ply(write_file("a.ply", header + body))
    np.testing.assert_array_equal(mesh.vertices, [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2], [0, 2, 3], [3, 2, 1]])


def test_ascii_face_with_other_properties(write_file):
    header = ply_header("ascii", 3, 2, face_prop="uchar flags\nproperty list uchar int "
                                                 "vertex_indices\nproperty float quality")
    body = "0 0 0\n1 0 0\n0 1 0\n9 3 0 1 2 0.5\n9 3 2 1 0 0.25\n\n"
    mesh = read_ply(write_file("a.ply", header + body))
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2], [2, 1, 0]])


@pytest.mark.parametrize("binary", [True, False])
def test_round_trip_and_trimesh_agree(tmp_path, grid_mesh, binary):
    vertices, faces = grid_mesh
    path = write_ply(tmp_path / "g.ply", vertices, faces, binary=binary)
    assert (b"binary_little_endian" if binary else b"format ascii") in path.read_bytes()[:80]
    mesh = read_ply(path)
    np.testing.assert_array_equal(mesh.vertices, vertices)
    np.testing.assert_array_equal(mesh.faces, faces)
    raw = trimesh.load(path, process=False)
    np.testing.assert_array_equal(raw.vertices, vertices)
    np.testing.assert_array_equal(raw.faces, faces)


def test_vertex_order_kept_where_trimesh_default_merges(tmp_path, dup_mesh):
    vertices, faces = dup_mesh
    path = write_ply(tmp_path / "d.ply", vertices, faces)
    mesh = read_mesh(path)
    np.testing.assert_array_equal(mesh.vertices, vertices)
    np.testing.assert_array_equal(mesh.faces, faces)
    np.testing.assert_array_equal(trimesh.load(path, process=False).vertices, vertices)
    assert len(trimesh.load(path).vertices) == 4 < mesh.n_vertices


ASCII3 = ply_header("ascii", 3, 1)
TRI = "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
BODY_LINE = ASCII3.count("\n") + 1  # line number of the first body line


@pytest.mark.parametrize("text,match", [
    (ASCII3 + "0 0 0\n1 0 0\n", rf":{BODY_LINE + 2}: truncated file: expected 3 'vertex' rows, "
                                r"found 2"),
    (ASCII3 + "0 0 0\n1 0 0\n0 1 0\n", r"truncated file: expected 1 'face' rows, found 0"),
    (ASCII3 + "0 0 0\n1 x 0\n0 1 0\n3 0 1 2\n", rf":{BODY_LINE + 1}: non-numeric value 'x'"),
    (ASCII3 + "0 0 0\n1 0\n0 1 0\n3 0 1 2\n", rf":{BODY_LINE + 1}: vertex row 1: expected 3 "
                                              r"values, got 2"),
    (ASCII3 + "0 0 0\n1 0 nan\n0 1 0\n3 0 1 2\n", rf":{BODY_LINE + 1}: vertex 1 has a "
                                                  r"non-finite coordinate"),
    (ASCII3 + "0 0 0\n1 0 0\n0 1 0\n3 0 1 3\n", rf":{BODY_LINE + 3}: face index 3 out of range"),
    (ASCII3 + "0 0 0\n1 0 0\n0 1 0\n3 0 1 -1\n", rf":{BODY_LINE + 3}: face index -1 out of range"),
    (ASCII3 + "0 0 0\n1 0 0\n0 1 0\n2 0 1\n", rf":{BODY_LINE + 3}: face 0 has 2 vertices"),
    (ASCII3 + "0 0 0\n1 0 0\n0 1 0\n3 0 1\n", rf":{BODY_LINE + 3}: face row 0 says 3 vertices "
                                              r"but lists 2"),
    (ASCII3 + "0 0 0\n1 0 0\n0 1 0\n3 0 1 1.5\n", rf":{BODY_LINE + 3}: face index 1\.5 is not "
                                                  r"an integer"),
    (ASCII3 + TRI + "3 0 1 2\n", rf":{BODY_LINE + 4}: unexpected data after the last element"),
    (ply_header("ascii", 4, 1) + TRI, rf":{BODY_LINE + 3}: vertex row 3: expected 3 values, "
                                      r"got 4 \(are the header's counts right\?\)"),
    (ply_header("ascii", 0, 0), r"\.ply: empty mesh: no vertices"),
    (ply_header("ascii", 3, 0) + "0 0 0\n1 0 0\n0 1 0\n", r"\.ply: empty mesh: 3 vertices but "
                                                          r"no faces"),
    ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
     "property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n", r"empty mesh: 3 vertices but no"),
    ("solid x\nfacet normal 0 0 1\n", r"\.ply:1: not a PLY file: expected 'ply'"),
    (ASCII3.replace("end_header\n", "") + TRI, r"\.ply: truncated or garbled header: no "
                                               r"'end_header'"),
    (ASCII3.replace("ascii", "binary_middle_endian"), r":2: bad format line"),
    (ASCII3.replace("format ascii 1.0\n", ""), r"\.ply: header has no 'format' line"),
    (ASCII3.replace("element vertex 3", "element vertex three"), r":5: bad element line"),
    (ASCII3.replace("property float y", "property float3 y"), r":7: bad property line"),
    (ASCII3.replace("property float y", "property float x"), r":7: property 'x' declared twice"),
    (ASCII3.replace("property float z", "property float w"), r":5: vertex element has no scalar "
                                                             r"property 'z'"),
    (ASCII3.replace("vertex_indices", "vertex_ids"), r":9: face element has no list property "
                                                     r"'vertex_indices' or 'vertex_index'"),
    (ASCII3.replace("list uchar int", "list float int"), r":10: list count type must be an "
                                                         r"integer type"),
    (ASCII3.replace("list uchar int", "list uchar float"), r":9: face indices must be of an "
                                                           r"integer type"),
    (ASCII3.replace("comment", "remark"), r":3: unknown header line 'remark"),
    (ASCII3.replace("comment made", "comment m\xe9de"), r":3: binary garbage in the header"),
])
def test_bad_ascii_input(write_file, text, match):
    path = write_file("bad.ply", text.encode("latin-1"))
    with pytest.raises(MeshFormatError, match=match) as info:
        read_ply(path)
    assert str(info.value).startswith(str(path) + ":")


def test_bad_binary_input(write_file, sphere):
    vertices, faces = sphere
    good = binary_ply(vertices, faces)
    header_end = good.index(b"end_header\n") + len(b"end_header\n")
    cases = [
        (good[:-5], r"b\.ply: truncated file: element 'face' row \d+ runs past the end"),
        (good[:header_end + 40], r"b\.ply: truncated file: element 'vertex' needs 504 bytes"),
        (good + b"\x01\x02\x03", r"b\.ply: 3 bytes after the last element: the header's counts "
                                 r"do not match"),
        # a header that lies: fewer faces than written, more vertices than written
        (good.replace(f"element face {len(faces)}".encode(), b"element face 70", 1),
         r"b\.ply: \d+ bytes after the last element"),
        (good.replace(f"element vertex {len(vertices)}".encode(), b"element vertex 50", 1),
         r"b\.ply: (truncated file|face 0 has|face index .* out of range)"),
        (binary_ply(vertices, [[0, 1, 99]]), r"b\.ply: face index 99 out of range: the file has "
                                             r"42 vertices"),
        (binary_ply(vertices, [[0, 1, 2], [0, 1]]), r"b\.ply: face 1 has 2 vertices"),
        (binary_ply(np.where(np.arange(42)[:, None] == 5, np.inf, vertices), faces),
         r"b\.ply: vertex 5 has a non-finite coordinate"),
        (good[:header_end] + b"\x00" * 10, r"truncated file"),
    ]
    for data, match in cases:
        with pytest.raises(MeshFormatError, match=match):
            read_ply(write_file("b.ply", data))


def test_random_bytes_with_ply_suffix(write_file):
    rng = np.random.default_rng(5)
    junk = rng.integers(0, 256, size=3000, dtype=np.uint8).tobytes()
    with pytest.raises(MeshFormatError, match=r"junk\.ply:1: not a PLY file"):
        read_mesh(write_file("junk.ply", junk))
    with pytest.raises(MeshFormatError, match=r"junk2\.ply: truncated or garbled header"):
        read_mesh(write_file("junk2.ply", b"ply\n" + junk.replace(b"end_header", b"")))


def test_ascii_binary_garbage_in_body(write_file):
    with pytest.raises(MeshFormatError, match=rf"g\.ply:{BODY_LINE + 1}: binary data"):
        read_ply(write_file("g.ply", ASCII3 + "0 0 0\n\x00\x01\n"))


def test_binary_empty_list_element_before_faces(write_file):
    header = ("ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n"
              "property float y\nproperty float z\nelement edge 0\n"
              "property list uchar int vertex_indices\nelement face 1\n"
              "property list uchar int vertex_indices\nend_header\n")
    body = (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], "<f4").tobytes()
            + b"\x03" + np.array([2, 1, 0], "<i4").tobytes())
    mesh = read_ply(write_file("e.ply", header.encode() + body))
    np.testing.assert_array_equal(mesh.faces, [[2, 1, 0]])


@pytest.mark.parametrize("count", [10**10, 10**12, 2**62, 2**63 - 1])
@pytest.mark.parametrize("element", ["face", "other"])
def test_binary_declared_counts_checked_before_allocation(tmp_path, count, element):
    """A header may declare any count: it is checked against the bytes that remain before anything
    is allocated from it (a MemoryError or a hang would be the failure)."""
    import tracemalloc

    faces = count if element == "face" else 1
    extra = (f"element other {count}\nproperty list uint int stuff\n" if element == "other" else "")
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
            f"property float z\nelement face {faces}\nproperty list uchar int vertex_indices\n{extra}end_header\n")
    p = tmp_path / "huge.ply"
    p.write_bytes(head.encode() + b"\0" * 36 + b"\x03" + b"\0" * 12 + b"\0" * 8)
    tracemalloc.start()
    try:
        with pytest.raises(MeshFormatError, match=rf"huge.ply: truncated file: element '{element}' declares "
                                                  rf"{count} rows of at least \d+ bytes each"):
            read_mesh(p)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20
