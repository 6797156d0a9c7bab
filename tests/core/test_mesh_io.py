"""Mesh files: STL (binary, ASCII), OBJ, OFF, PLY with faces; refusals with reasons."""

from __future__ import annotations

import io
import struct
from pathlib import Path

import numpy as np
import pytest

from hks import InvalidCloudError, read_mesh, read_point_cloud
from hks.io import load_file, sniff_format
from hks.mesh import TriangleMesh, clean_mesh, refine_mesh

# a unit tetrahedron, outward faces
TET_V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
TET_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])


def binary_stl(v: np.ndarray, f: np.ndarray, header: bytes = b"binary stl by a test") -> bytes:
    out = bytearray(header.ljust(80, b" "))
    out += struct.pack("<I", len(f))
    for tri in f:
        a, b, c = v[tri]
        n = np.cross(b - a, c - a)
        n = n / np.linalg.norm(n)
        out += struct.pack("<12fH", *n, *a, *b, *c, 0)
    return bytes(out)


def ascii_stl(v: np.ndarray, f: np.ndarray) -> bytes:
    lines = ["solid part"]
    for tri in f:
        lines += ["  facet normal 0 0 0", "    outer loop"]
        lines += [f"      vertex {float(x)!r} {float(y)!r} {float(z)!r}" for x, y, z in v[tri]]
        lines += ["    endloop", "  endfacet"]
    lines.append("endsolid part")
    return ("\n".join(lines) + "\n").encode()


def read(data: bytes, name: str) -> TriangleMesh:
    buf = io.BytesIO(data)
    buf.name = name
    return read_mesh(buf)


def welded(m: TriangleMesh) -> TriangleMesh:
    return clean_mesh(m, min_vertices=3)


def same_tet(m: TriangleMesh) -> None:
    w = welded(m)
    assert w.n_vertices == 4 and w.n_faces == 4
    assert w.area == pytest.approx(1.5 + np.sqrt(3) / 2, rel=1e-6)
    assert w.stats["n_boundary_edges"] == 0


def test_binary_stl_corners_welded():
    data = binary_stl(TET_V, TET_F)
    assert len(data) == 84 + 50 * 4
    assert sniff_format(data, None) == "stl"  # no extension: header + count + a sane record
    m = read(data, "part.stl")
    assert m.format == "stl" and m.n_vertices == 12 and m.n_faces == 4  # corners as stored
    same_tet(m)
    assert welded(m).stats["n_vertices_welded"] == 8


def test_binary_stl_whose_header_says_solid_is_binary():
    data = binary_stl(TET_V, TET_F, header=b"solid exported by a CAD tool")
    m = read(data, "part.stl")
    same_tet(m)


def test_ascii_stl():
    data = ascii_stl(TET_V, TET_F)
    assert sniff_format(data, None) == "stl"
    same_tet(read(data, "part.stl"))


def test_obj_quads_negative_indices_and_ignored_records():
    # a unit square as one quad, a second face with negative indices, vt/vn/groups
    text = """# a test OBJ
mtllib part.mtl
o part
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
vt 0 0
vn 0 0 1
g side
usemtl steel
f 1/1/1 2/1/1 3/1/1 4/1/1
v 0 0 1
f -5//1 -1//1 -4//1
"""
    data = text.encode()
    assert sniff_format(data, None) == "obj"
    m = read(data, "part.obj")
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [0, 4, 1]])
    assert m.n_vertices == 5


def test_off_and_polygon_faces():
    text = "OFF\n# comment\n5 2 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n0 0 1\n4 0 1 2 3\n3 0 4 1 255 0 0\n"
    data = text.encode()
    assert sniff_format(data, None) == "off"
    m = read(data, "x.off")
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [0, 4, 1]])


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_ply_with_faces_is_a_mesh(fmt: str):
    header = (
        f"ply\nformat {fmt} 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
        "property float z\nelement face 4\nproperty list uchar int vertex_indices\n"
        "property uchar flags\nend_header\n"
    ).encode()
    if fmt == "ascii":
        body = "".join(f"{x} {y} {z}\n" for x, y, z in TET_V)
        body += "".join(f"3 {a} {b} {c} 7\n" for a, b, c in TET_F)
        data = header + body.encode()
    else:
        o = "<" if fmt == "binary_little_endian" else ">"
        body = b"".join(struct.pack(o + "3f", *p) for p in TET_V)
        body += b"".join(struct.pack(o + "B3iB", 3, *t, 7) for t in TET_F)
        data = header + body
    m = read(data, "part.ply")
    np.testing.assert_array_equal(m.faces, TET_F)
    same_tet(m)
    # read_point_cloud still gives the vertices, and says it is a mesh
    buf = io.BytesIO(data)
    with pytest.raises(Exception, match="at least"):
        read_point_cloud(buf)  # 4 vertices are too few points, as for any cloud
    assert load_file(io.BytesIO(data)).faces is not None


def test_ply_with_polygons_takes_the_general_path():
    header = (
        b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty double x\n"
        b"property double y\nproperty double z\nelement face 2\n"
        b"property list uchar uint vertex_indices\nend_header\n"
    )
    v = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1]]
    body = b"".join(struct.pack("<3d", *p) for p in v)
    body += struct.pack("<B4I", 4, 0, 1, 2, 3) + struct.pack("<B3I", 3, 0, 4, 1)
    m = read(header + body, "q.ply")
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [0, 4, 1]])


def test_ply_without_faces_is_not_a_mesh():
    data = (
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
        b"property float z\nend_header\n0 0 0\n"
    )
    with pytest.raises(InvalidCloudError, match="no faces: it is a point cloud"):
        read(data, "p.ply")


@pytest.mark.parametrize(
    ("data", "name", "match"),
    [
        # binary STL whose count lies about the size
        (
            binary_stl(TET_V, TET_F)[:80] + struct.pack("<I", 10**8) + b"\0" * 200,
            "a.stl",
            "declares 100000000 triangles, which needs 5000000084 bytes, but the file has 284",
        ),
        (binary_stl(TET_V, TET_F)[:-10], "a.stl", "declares 4 triangles, which needs 284 bytes"),
        (
            ascii_stl(TET_V, TET_F).replace(b"      vertex 0.0 0.0 1.0\n", b"", 1),
            "a.stl",
            "4 facets but 11 vertex lines",
        ),
        (
            ascii_stl(TET_V, TET_F).replace(b"vertex 1.0 0.0 0.0", b"vertex 1.0 zero 0.0", 1),
            "a.stl",
            "'zero' is not a number",
        ),
        (
            b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n",
            "a.obj",
            "line 4: vertex index 4 is out of range",
        ),
        (b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 -4\n", "a.obj", "vertex index -4 is out of range"),
        (b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n", "a.obj", "a face needs at least 3 vertices"),
        (b"v 0 0 0\nv 1 0 0\n", "a.obj", "no 'f' face lines"),
        (
            b"OFF\n100 1 0\n0 0 0\n",
            "a.off",
            "declares 100 vertices and 1 faces, the file has only 1",
        ),
        (
            b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 3\n",
            "a.off",
            "line 6: vertex index out of range",
        ),
        (b"OFF\nthree 1 0\n", "a.off", "expected the counts 'nv nf ne'"),
    ],
)
def test_bad_mesh_files_are_refused_with_reasons(data: bytes, name: str, match: str):
    with pytest.raises(InvalidCloudError, match=match):
        read(data, name)


def test_declared_counts_are_checked_against_the_limit_before_reading():
    big = binary_stl(TET_V, TET_F)[:80] + struct.pack("<I", 1000) + b"\0" * 50_000
    with pytest.raises(InvalidCloudError, match="declares 1000 triangles; the limit is 100"):
        load_file(io.BytesIO(big), format="stl", max_points=100)
    off = b"OFF\n5000 1 0\n" + b"0 0 0\n" * 5000 + b"3 0 1 2\n"
    with pytest.raises(InvalidCloudError, match="declares 5000 vertices; the limit is 100"):
        load_file(io.BytesIO(off), format="off", max_points=100)


def test_refinement_keeps_the_surface_and_its_vertices(tmp_path: Path):
    m = clean_mesh(TriangleMesh(TET_V, TET_F), min_vertices=3)
    r = refine_mesh(m, 0.1)
    edges = np.concatenate([r.faces[:, [0, 1]], r.faces[:, [1, 2]], r.faces[:, [2, 0]]])
    assert np.linalg.norm(r.vertices[edges[:, 0]] - r.vertices[edges[:, 1]], axis=1).max() <= 0.1
    assert r.area == pytest.approx(m.area, rel=1e-12)
    np.testing.assert_array_equal(r.vertices[:4], m.vertices)  # the originals stay first
    assert np.all(r.input_index[4:] == -1) and r.n_vertices > 400
    assert clean_mesh(r, min_vertices=3).stats["n_boundary_edges"] == 0  # still closed
