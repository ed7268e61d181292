"""Tests for facefactor.io.wrl on VRML 2.0 files laid out like BU-3DFE's."""

from __future__ import annotations

import gzip

import numpy as np
import pytest

from facefactor.io import MeshFormatError, read_mesh, read_wrl


def shape(points, polygons, *, texture: bool = True, def_coord: bool = True,
          trailing_minus_one: bool = True) -> str:
    """One Shape holding an IndexedFaceSet, in the style of a BU-3DFE F3D .wrl file."""
    pts = ",\n".join(f"          {x:.6f} {y:.6f} {z:.6f}" for x, y, z in points)
    idx = ",\n".join("          " + ", ".join(str(i) for i in p) + ", -1" for p in polygons)
    if not trailing_minus_one:
        idx = idx[: -len(", -1")]
    tex = ""
    if texture:
        uv = ", ".join(f"{i / len(points):.4f} 0.5" for i in range(len(points)))
        tex = (f"      texCoord TextureCoordinate {{ point [ {uv} ] }}\n"
               f"      texCoordIndex [ {', '.join('0' for _ in range(4 * len(polygons)))} ]\n")
    coord = "coord DEF pts Coordinate" if def_coord else "coord Coordinate"
    return f"""    Shape {{
      appearance Appearance {{
        material Material {{ diffuseColor 0.8 0.8 0.8 }}
        texture ImageTexture {{ url "F0001_NE00WH_F3D.bmp" }}
      }}
      geometry DEF face IndexedFaceSet {{
        creaseAngle 1.5
        solid FALSE
        {coord} {{
          point [
{pts}
          ]
        }}
{tex}        coordIndex [
{idx}
        ]
      }}
    }}
"""


def wrl(*shapes: str, transform: str = "translation 0 0 0\n  rotation 0 1 0 0\n  scale 1 1 1") \
        -> str:
    return ("#VRML V2.0 utf8\n# Produced by a test\n"
            'WorldInfo { title "F0001_NE00WH_F3D" info [ "x, ] y" ] }\n'
            'NavigationInfo { type [ "EXAMINE", "ANY" ] }\n'
            f"Transform {{\n  {transform}\n  children [\n" + "".join(shapes) + "  ]\n}\n")


def test_reads_bu3dfe_style_file(write_file, grid_mesh):
    vertices, faces = grid_mesh
    vertices = np.round(vertices, 6)
    mesh = read_mesh(write_file("F0001_NE00WH_F3D.wrl", wrl(shape(vertices, faces))))
    np.testing.assert_array_equal(mesh.vertices, vertices)
    np.testing.assert_array_equal(mesh.faces, faces)


def test_several_shapes_are_concatenated_with_offsets(write_file, grid_mesh):
    vertices, faces = grid_mesh
    vertices = np.round(vertices, 6)
    quad = np.array([[0, 0, 5], [1, 0, 5], [1, 1, 5], [0, 1, 5]], dtype=np.float64)
    text = wrl(shape(vertices, faces), shape(quad, [[0, 1, 2, 3]], texture=False,
                                             def_coord=False, trailing_minus_one=False))
    mesh = read_wrl(write_file("two.wrl", text))
    np.testing.assert_array_equal(mesh.vertices, np.concatenate([vertices, quad]))
    n = len(vertices)
    np.testing.assert_array_equal(mesh.faces, np.concatenate([faces, [[n, n + 1, n + 2],
                                                                      [n, n + 2, n + 3]]]))


def test_commas_comments_and_compact_layout(write_file):
    text = ("#VRML V2.0 utf8\nShape{geometry IndexedFaceSet{coord Coordinate{point[0 0 0 1 0 0 "
            "# a comment ] inside\n 0 1 0,1 1 0,]}coordIndex[0 1 2 -1 1,3,2]}}")
    mesh = read_wrl(write_file("c.wrl", text))
    np.testing.assert_array_equal(mesh.vertices, [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2], [1, 3, 2]])


def test_duplicate_points_are_kept(write_file, dup_mesh):
    vertices, faces = dup_mesh
    mesh = read_wrl(write_file("d.wrl", wrl(shape(vertices, faces))))
    np.testing.assert_array_equal(mesh.vertices, vertices)
    np.testing.assert_array_equal(mesh.faces, faces)


PTS = [[0, 0, 0], [1, 0, 0], [0, 1, 0]]


def ifs(points: str = "0 0 0, 1 0 0, 0 1 0", index: str = "0, 1, 2, -1") -> str:
    return ("#VRML V2.0 utf8\nShape {\n  geometry IndexedFaceSet {\n    coord Coordinate {\n"
            f"      point [\n        {points}\n      ]\n    }}\n    coordIndex [\n"
            f"      {index}\n    ]\n  }}\n}}\n")


@pytest.mark.parametrize("text,match", [
    (ifs(index="0, 1, 3, -1"), r":10: coordIndex 3 out of range: this IndexedFaceSet has 3 "
                               r"points \(valid 0\.\.2, -1 ends a face\)"),
    (ifs(index="0, 1, -2"), r":10: coordIndex -2 out of range"),
    (ifs(index="0, 1, 2, -1, 2, 1, -1"), r":10: a face needs at least 3 vertices, got 2"),
    (ifs(index="0, 1, 2, -1, -1"), r":10: a face needs at least 3 vertices, got 0"),
    (ifs(index="0, 1, two, -1"), r":10: non-numeric integer index 'two'"),
    (ifs(points="0 0 0, 1 0 0, 0 1 zero"), r":6: non-numeric coordinate 'zero'"),
    (ifs(points="0 0 0,\n 1 nan 0,\n 0 1 0"), r":7: vertex 1 has a non-finite coordinate"),
    (ifs(points="0 0 0, 1 0 0, 0 1"), r":5: point array has 8 numbers, not a multiple of 3"),
    (ifs(index=""), r"\.wrl: empty mesh: 3 vertices but no faces"),
    (ifs(points=""), r"\.wrl:\d+: IndexedFaceSet has a coordIndex but no coord"),
    (ifs().rsplit("}", 1)[0], r"\.wrl:13: truncated file: 1 unclosed '\{' or '\['"),
    (ifs().replace("      ]\n    }", "    }"), r"\.wrl:7: non-numeric coordinate '}'"),
    (ifs().split("1 0 0")[0], r"\.wrl:5: truncated file: no '\]' closing the point array"),
    (ifs() + "}\n", r"\.wrl:14: unbalanced '}'"),
    (ifs().replace("0, 1, 2, -1", "0, 1, 2, -1 ]"), r"\.wrl:11: unbalanced '\]'"),
    ("#VRML V2.0 utf8\nShape { geometry IndexedFaceSet { coord USE pts coordIndex [0 1 2] } }",
     r"\.wrl:2: 'coord USE' is not supported"),
    ("#VRML V2.0 utf8\nInline { url \"face.wrl\" }\n", r"\.wrl:2: Inline nodes"),
    ("#VRML V2.0 utf8\nWorldInfo { }\n", r"\.wrl: empty mesh: no IndexedFaceSet"),
    ("#VRML V1.0 ascii\nSeparator { }\n", r"\.wrl:1: only VRML 2\.0 is supported, got "
                                          r"'#VRML V1\.0 ascii'"),
    ("solid stl\n", r"\.wrl:1: not a VRML file: expected '#VRML V2\.0 utf8' first"),
    ("#VRML V2.0 utf8\n\x00\x01garbage", r"\.wrl:2: binary data \(a NUL byte\)"),
])
def test_bad_input(write_file, text, match):
    path = write_file("bad.wrl", text)
    with pytest.raises(MeshFormatError, match=match) as info:
        read_wrl(path)
    assert str(info.value).startswith(str(path) + ":")


@pytest.mark.parametrize("transform,match", [
    ("translation 0 0 10", r"Transform with translation 0\.0 0\.0 10\.0 is not supported"),
    ("rotation 0 1 0 # angle next\n 1.57", r"Transform with rotation 0\.0 1\.0 0\.0 1\.57"),
    ("scale 1 2 1", r"Transform with scale"),
    ("scale 1 x 1", r"Transform scale: expected 3 numbers"),
])
def test_non_identity_transforms_are_refused(write_file, transform, match):
    text = wrl(shape(PTS, [[0, 1, 2]]), transform=transform)
    with pytest.raises(MeshFormatError, match=r"t\.wrl:6: " + match):
        read_wrl(write_file("t.wrl", text))


def test_gzip_and_random_bytes(write_file):
    with pytest.raises(MeshFormatError, match=r"z\.wrl: gzip-compressed VRML is not supported"):
        read_wrl(write_file("z.wrl", gzip.compress(ifs().encode())))
    junk = np.random.default_rng(2).integers(0, 256, size=1000, dtype=np.uint8).tobytes()
    with pytest.raises(MeshFormatError, match=r"j\.wrl:1: not a VRML file"):
        read_mesh(write_file("j.wrl", junk))
