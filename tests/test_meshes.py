"""Mesh readers and the PLY writer, checked against meshio and hand-written files."""

from __future__ import annotations

import os

import meshio
import numpy as np
import pytest
from conftest import DATA

from mrviz.errors import InputError
from mrviz.io.meshes import mesh_to_soup, read_mesh, vertex_normals, write_ply
from mrviz.io.soup import read_soup, soup_info

needs_data = pytest.mark.usefixtures("data_dir")  # skips here, fails in CI, when absent

TET_V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
TET_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], np.int64)


def test_write_ply_read_by_meshio(tmp_path):
    p = str(tmp_path / "tet.ply")
    write_ply(p, TET_V, TET_F)
    m = meshio.read(p)
    np.testing.assert_array_equal(m.points, TET_V)
    np.testing.assert_array_equal(m.cells_dict["triangle"], TET_F)
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".")]  # no temp left


def test_write_ply_with_normals_roundtrip(tmp_path):
    p = str(tmp_path / "tet.ply")
    nrm = np.tile(np.array([[0, 0, 1]], np.float32), (4, 1))
    write_ply(p, TET_V, TET_F, normals=nrm)
    m = read_mesh(p)
    np.testing.assert_array_equal(m.vertices, TET_V)
    np.testing.assert_array_equal(m.faces, TET_F)
    np.testing.assert_array_equal(m.normals, nrm)
    assert meshio.read(p).point_data["nx"].tolist() == [0, 0, 0, 0]


def test_write_ply_rejects_bad_indices(tmp_path):
    with pytest.raises(ValueError):
        write_ply(str(tmp_path / "x.ply"), TET_V, TET_F + 1)
    assert not os.listdir(tmp_path)


def test_ascii_ply_with_quad_and_scalar(tmp_path):
    p = tmp_path / "q.ply"
    p.write_text(
        "ply\nformat ascii 1.0\ncomment hand made\nelement vertex 5\n"
        "property float x\nproperty float y\nproperty float z\nproperty float value\n"
        "element face 2\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0 1\n1 0 0 2\n1 1 0 3\n0 1 0 4\n2 0 0 5\n"
        "4 0 1 2 3\n3 1 4 2\n"
    )
    m = read_mesh(str(p))
    assert m.vertices.shape == (5, 3)
    # quad (0 1 2 3) fanned into (0 1 2), (0 2 3); then the triangle (1 4 2)
    assert sorted(map(tuple, m.faces.tolist())) == [(0, 1, 2), (0, 2, 3), (1, 4, 2)]
    np.testing.assert_array_equal(m.scalars, [1, 2, 3, 4, 5])


def test_binary_big_endian_ply_with_quads(tmp_path):
    p = tmp_path / "be.ply"
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], ">f4")
    hdr = (b"ply\nformat binary_big_endian 1.0\nelement vertex 4\nproperty float x\n"
           b"property float y\nproperty float z\nelement face 1\n"
           b"property list uchar uint vertex_indices\nend_header\n")
    face = bytes([4]) + np.array([0, 1, 2, 3], ">u4").tobytes()
    p.write_bytes(hdr + v.tobytes() + face)
    m = read_mesh(str(p))
    np.testing.assert_array_equal(m.vertices, v.astype(np.float32))
    assert m.faces.tolist() == [[0, 1, 2], [0, 2, 3]]


def test_obj_polygons_and_negative_indices(tmp_path):
    p = tmp_path / "m.obj"
    p.write_text("# c\nv 0 0 0\nv 1 0 0\nv 1 1 0\nvn 0 0 1\nf 1//1 2//1 3//1\n"
                 "v 0 1 0\nf -4 -2 -1\nf 1/1 2/2 3/3 4/4\n")
    m = read_mesh(str(p))
    assert m.vertices.shape == (4, 3)
    assert sorted(map(tuple, m.faces.tolist())) == [(0, 1, 2), (0, 1, 2), (0, 2, 3), (0, 2, 3)]


def test_stl_binary_and_ascii_match_meshio(tmp_path):
    tris = TET_V[TET_F]
    mio = meshio.Mesh(TET_V, [("triangle", TET_F)])
    for binary in (True, False):
        p = str(tmp_path / f"t{int(binary)}.stl")
        meshio.write(p, mio, file_format="stl", binary=binary)
        m = read_mesh(p)
        np.testing.assert_allclose(m.vertices[m.faces], tris, atol=1e-6)


@needs_data
def test_bunny_obj_and_scan_ply_match_meshio():
    for name, nv, nf in [("bunny.obj", 42411, 84818), ("bunny_scan.ply", 50000, 99785)]:
        m = read_mesh(f"{DATA}/{name}")
        ref = meshio.read(f"{DATA}/{name}")
        assert m.vertices.shape == (nv, 3) and m.faces.shape == (nf, 3)
        np.testing.assert_allclose(m.vertices, ref.points, rtol=1e-6)
        np.testing.assert_array_equal(m.faces, ref.cells_dict["triangle"])


@needs_data
def test_mesh_to_soup_bunny(tmp_path):
    dst = str(tmp_path / "bunny.soup")
    n = mesh_to_soup(f"{DATA}/bunny_scan.ply", dst, chunk=30000)
    ref = meshio.read(f"{DATA}/bunny_scan.ply")
    tris, sc = read_soup(dst)
    assert n == 99785 and sc is None
    np.testing.assert_array_equal(tris, ref.points[ref.cells_dict["triangle"]].astype(np.float32))
    info = soup_info(dst)
    np.testing.assert_allclose(info.bounds, [ref.points.min(0), ref.points.max(0)], rtol=1e-6)


def test_vertex_normals_of_a_cube_corner_point_outward():
    # an octahedron: every vertex normal points along its own position
    v = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]],
                 np.float32)
    f = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4],
                  [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    np.testing.assert_allclose(vertex_normals(v, f), v, atol=1e-6)


@pytest.mark.parametrize("text, what", [
    ("nope\n", "not a PLY"),
    ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
     "property float z\nend_header\n0 0 0\n1 1\n", "truncated"),
    ("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
     "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
     "end_header\n0 0 0\n3 0 1 2\n", "does not exist"),
])
def test_bad_ply(tmp_path, text, what):
    p = tmp_path / "bad.ply"
    p.write_text(text)
    with pytest.raises(InputError, match=what):
        read_mesh(str(p))


def test_truncated_binary_ply(tmp_path):
    p = str(tmp_path / "tet.ply")
    write_ply(p, TET_V, TET_F)
    data = open(p, "rb").read()
    open(p, "wb").write(data[:-7])
    with pytest.raises(InputError, match="truncated"):
        read_mesh(p)


def test_unknown_extension_and_missing(tmp_path):
    with pytest.raises(InputError, match="unknown mesh format"):
        read_mesh(str(tmp_path / "a.xyz"))
    with pytest.raises(InputError, match="no such file"):
        read_mesh(str(tmp_path / "a.ply"))


@needs_data
def test_obj_streamed_in_small_blocks_is_the_same_mesh():
    from mrviz.io.mesh_text import read_obj_arrays

    whole = read_obj_arrays(f"{DATA}/bunny.obj")
    small = read_obj_arrays(f"{DATA}/bunny.obj", block=4096)  # ~1500 blocks, cut mid-file
    np.testing.assert_array_equal(whole[0], small[0])
    np.testing.assert_array_equal(whole[1], small[1])


def test_obj_blocks_lines_longer_than_a_block_and_no_final_newline(tmp_path):
    from mrviz.io.mesh_text import read_obj_arrays

    p = tmp_path / "long.obj"
    ring = " ".join(str(i) for i in range(1, 41))  # one 40-gon, longer than the block
    p.write_text("".join(f"v {np.cos(t):.6f} {np.sin(t):.6f} 0.5 1.0\n"
                         for t in np.linspace(0, 6, 40)) + f"f {ring}")
    v, f = read_obj_arrays(str(p), block=64)
    assert v.shape == (40, 3) and np.all(v[:, 2] == 0.5)
    assert f.tolist() == [[0, k, k + 1] for k in range(1, 39)]


@pytest.mark.parametrize("text, what", [
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 x 3\n", "bad face line in OBJ file \\(line 4\\)"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", "bad face line"),
    ("v 0 0 0\nv 1 0\nf 1 2 1\n", "bad vertex line in OBJ file \\(line 2\\)"),
    ("v 0 0 0\nv 1 0 nan-ish\nv 0 1 0\nf 1 2 3\n", "bad vertex line"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", "does not exist"),
    ("v 0 0 0\nf 1 -2 1\n", "does not exist"),
])
def test_bad_obj(tmp_path, text, what):
    p = tmp_path / "bad.obj"
    p.write_text(text)
    with pytest.raises(InputError, match=what):
        read_mesh(str(p))


def test_ascii_stl_streamed_in_small_blocks_and_bad_facets(tmp_path):
    from mrviz.io.mesh_text import iter_ascii_stl

    tris = TET_V[TET_F]
    p = str(tmp_path / "t.stl")
    meshio.write(p, meshio.Mesh(TET_V, [("triangle", TET_F)]), file_format="stl", binary=False)
    got = np.concatenate(list(iter_ascii_stl(p, block=50)))  # facets cut across blocks
    np.testing.assert_allclose(got, tris, atol=1e-6)
    text = open(p).read()
    bad = tmp_path / "bad.stl"
    lines = text.splitlines()
    first = next(i for i, ln in enumerate(lines) if ln.strip().startswith("vertex"))
    bad.write_text("\n".join(lines[:first] + ["vertex 1 2 zz"] + lines[first + 1:]) + "\n")
    with pytest.raises(InputError, match="bad vertex line in ASCII STL"):
        read_mesh(str(bad))
    bad.write_text("\n".join(lines[:first] + lines[first + 1:]) + "\n")
    with pytest.raises(InputError, match="facet without three vertices"):
        read_mesh(str(bad))
