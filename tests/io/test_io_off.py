"""Tests for facefactor.io.off."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from facefactor.io import MeshFormatError, read_off

SQUARE = "OFF\n# a square and a triangle\n5 2 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n0.5 2 0\n" \
         "4 0 1 2 3\n3 3 2 4\n"


def test_reads_polygons_with_the_fan_rule(write_file):
    mesh = read_off(write_file("s.off", SQUARE))
    np.testing.assert_array_equal(mesh.vertices[4], [0.5, 2, 0])
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2], [0, 2, 3], [3, 2, 4]])


def test_variants_counts_on_keyword_line_blank_lines_colours(write_file):
    text = ("COFF 4 2 5\n\n0 0 0 255 0 0 255\n1 0 0 0 255 0 255\n\n1 1 0 0 0 255 255\n"
            "0 1 0 9 9 9 255  # colours\n3 0 1 2 1 0 0\n3 0 2 3\n\n")
    mesh = read_off(write_file("c.off", text))
    np.testing.assert_array_equal(mesh.vertices, [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2], [0, 2, 3]])


def test_matches_trimesh_without_processing(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=2)
    path = tmp_path / "s.off"
    sphere.export(path)
    mesh = read_off(path)
    raw = trimesh.load(path, process=False)
    np.testing.assert_array_equal(mesh.vertices, raw.vertices)
    np.testing.assert_array_equal(mesh.faces, raw.faces)


def test_duplicate_vertices_are_kept(write_file, dup_mesh):
    vertices, faces = dup_mesh
    text = "OFF\n6 2 0\n" + "".join(f"{x:g} {y:g} {z:g}\n" for x, y, z in vertices) \
        + "".join(f"3 {a} {b} {c}\n" for a, b, c in faces)
    mesh = read_off(write_file("d.off", text))
    np.testing.assert_array_equal(mesh.vertices, vertices)
    np.testing.assert_array_equal(mesh.faces, faces)


TRI = "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n"


@pytest.mark.parametrize("text,match", [
    (TRI, r"\.off:5: truncated file: expected 1 face lines, found 0"),
    ("OFF\n3 1 0\n0 0 0\n1 0 0\n", r"\.off:4: truncated file: expected 3 vertex lines, found 2"),
    ("OFF\n", r"\.off:1: truncated file: no 'V F E' counts line"),
    ("", r"\.off: empty file"),
    ("PLY\n3 1 0\n", r"\.off:1: not an OFF file: expected 'OFF' first, got 'PLY'"),
    ("OFF BINARY\n3 1 0\n", r"\.off:1: binary OFF is not supported"),
    ("OFF\n3 x 0\n", r"\.off:2: bad counts line: expected 'V F \[E\]'"),
    ("OFF\n3 1 0\n0 0 0\n1 q 0\n0 1 0\n3 0 1 2\n", r"\.off:4: non-numeric value 'q'"),
    ("OFF\n3 1 0\n0 0 0\n1 0 inf\n0 1 0\n3 0 1 2\n", r"\.off:4: vertex 1 has a non-finite"),
    ("OFF\n3 1 0\n0 0 0\n1 0\n0 1 0\n3 0 1 2\n", r"\.off:4: a vertex needs 3 coordinates"),
    (TRI + "3 0 1 3\n", r"\.off:6: face index 3 out of range: the file has 3 vertices"),
    (TRI + "3 0 -1 2\n", r"\.off:6: face index -1 out of range"),
    (TRI + "2 0 1\n", r"\.off:6: a face needs at least 3 vertices, got 2"),
    (TRI + "4 0 1 2\n", r"\.off:6: face says 4 vertices but lists 3"),
    (TRI + "3.5 0 1 2\n", r"\.off:6: a face line must start with its vertex count"),
    (TRI + "3 0 1 2.5\n", r"\.off:6: face index 2\.5 is not an integer"),
    (TRI + "3 0 1 2\n3 0 1 2\n", r"\.off:7: unexpected data after the last face"),
    ("OFF\n0 0 0\n", r"\.off: empty mesh: no vertices"),
    ("OFF\n3 0 0\n0 0 0\n1 0 0\n0 1 0\n", r"\.off: empty mesh: 3 vertices but no faces"),
    ("OFF\n3 1 0\n0 0 0\n\x00\x01\x02", r"\.off:4: binary data"),
])
def test_bad_input(write_file, text, match):
    path = write_file("bad.off", text)
    with pytest.raises(MeshFormatError, match=match) as info:
        read_off(path)
    assert str(info.value).startswith(str(path) + ":")
