"""Tetrahedral mesh reading, cell splitting and face extraction."""

from __future__ import annotations

import os

import meshio
import numpy as np
import pytest

from mrviz.errors import InputError
from mrviz.io.tetmesh import grid_to_tets, read_tetmesh, tet_faces


def volumes(points, tets):
    p = points[tets]
    return np.abs(np.linalg.det(p[:, 1:] - p[:, :1])) / 6.0


def boundary_area(points, faces, cells):
    b = faces[(cells < 0).any(axis=1)]
    p = points[b]
    return 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum()


def test_reactor_mesh_reads_its_tets_and_named_scalar(data_dir):
    m = read_tetmesh(os.path.join(data_dir, "reactor_tets.vtu"), "Temp")
    assert m.tets.shape == (44832, 4) and len(m.points) == 8499  # the data README
    assert m.scalar_name == "Temp" and np.isfinite(m.scalar).all()
    raw = meshio.read(os.path.join(data_dir, "reactor_tets.vtu"))
    np.testing.assert_array_equal(m.scalar, raw.point_data["Temp"])
    v = read_tetmesh(os.path.join(data_dir, "reactor_tets.vtu"), "V")  # vector: magnitude
    np.testing.assert_allclose(v.scalar, np.linalg.norm(raw.point_data["V"], axis=1))


def test_unknown_scalar_lists_the_available_ones(data_dir):
    path = os.path.join(data_dir, "reactor_tets.vtu")
    with pytest.raises(InputError, match="no point scalar named 'Tmp'.*AsH3, CH4.*Temp, V"):
        read_tetmesh(path, "Tmp")
    with pytest.raises(InputError, match="choose a point scalar"):
        read_tetmesh(path, None)


def test_faces_of_one_mesh_interior_shared_exactly_once():
    m = grid_to_tets(np.zeros((3, 3, 3)))  # 8 cubes, 48 tets, cube [0, 2]^3
    faces, cells, degenerate = m.faces()
    assert degenerate == 0
    np.testing.assert_allclose(volumes(m.points, m.tets).sum(), 8.0)
    # each tet has 4 faces: interior faces count twice
    interior = (cells >= 0).all(axis=1)
    assert 2 * interior.sum() + (~interior).sum() == 4 * len(m.tets)
    assert len(np.unique(np.sort(faces, axis=1), axis=0)) == len(faces)
    # the boundary is the cube's surface: 6 faces of 2 x 2 units of area, 2 triangles per unit
    assert boundary_area(m.points, faces, cells) == pytest.approx(24.0)
    assert (~interior).sum() == 6 * 4 * 2
    # plus cell lies on the normal's side
    p = m.points
    n = np.cross(p[faces[:, 1]] - p[faces[:, 0]], p[faces[:, 2]] - p[faces[:, 0]])
    for col, sign in ((0, 1), (1, -1)):
        ok = cells[:, col] >= 0
        cen = p[m.tets[cells[ok, col]]].mean(axis=1)
        assert (sign * np.einsum("ij,ij->i", n[ok], cen - p[faces[ok, 0]]) > 0).all()


def _write(tmp_path, name, points, cells, point_data):
    path = str(tmp_path / name)
    meshio.write(path, meshio.Mesh(points, cells, point_data=point_data))
    return path


def test_hexahedra_wedges_pyramids_split_conformingly(tmp_path):
    # two hexahedra sharing a face, a wedge on top of the first, a pyramid on the second
    pts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
                    [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1],
                    [2, 0, 0], [2, 1, 0], [2, 0, 1], [2, 1, 1],
                    [0, 0.5, 2], [1, 0.5, 2], [1.5, 0.5, 1.5]], float)
    hexes = np.array([[0, 1, 2, 3, 4, 5, 6, 7], [1, 8, 9, 2, 5, 10, 11, 6]])
    wedge = np.array([[4, 7, 12, 5, 6, 13]])  # triangles (4, 7, 12) and (5, 6, 13)
    pyr = np.array([[5, 10, 11, 6, 14]])
    s = pts[:, 0] + 10 * pts[:, 2]
    path = _write(tmp_path, "mixed.vtu", pts,
                  [("hexahedron", hexes), ("wedge", wedge), ("pyramid", pyr)], {"s": s})
    m = read_tetmesh(path, "s")
    # on their own corners (no centroid point): 5 or 6 per hexahedron, 3 for the wedge
    assert len(m.points) == len(pts)
    assert 2 * 5 + 3 + 2 <= len(m.tets) <= 2 * 6 + 3 + 2
    vol = volumes(m.points, m.tets)
    assert (vol > 0).all()
    pyr_vol = 1.0 * 0.5 / 3.0  # base 1 x 1, height 0.5
    assert vol.sum() == pytest.approx(2.0 + 0.5 + pyr_vol)
    # centroid scalars are the mean of the corners, the field stays linear here
    np.testing.assert_allclose(m.scalar, m.points[:, 0] + 10 * m.points[:, 2])
    faces, cells, _ = m.faces()
    # conforming: the only boundary is the outer surface; the shared quads are interior
    # hexes' surface 10, minus the wedge's base (1) and the pyramid's base (1), plus
    # the wedge's two triangles (0.5 each) and slanted faces, plus the pyramid's 4 sides
    a_wedge_sides = 2 * np.hypot(0.5, 1.0) * 1.0  # two slanted 1-wide rectangles
    a_pyr_sides = 2 * 0.5 * 1.0 * np.hypot(0.5, 0.5) + 2 * 0.5 * 1.0 * np.hypot(0.5, 0.5)
    outer = 10.0 - 1.0 - 1.0 + 2 * 0.5 + a_wedge_sides + a_pyr_sides
    assert boundary_area(m.points, faces, cells) == pytest.approx(outer)


def test_hexahedra_split_conformingly_whatever_the_labels():
    """Cubes with their corners labelled in 400 random orders (so the
    smallest-label rule cuts their faces in many ways): each split has the
    cube's volume and tiles it (the boundary is the cube's surface, six
    units); where a face-to-face triangulation of the cuts exists (46 of the
    64 cuts) it uses the cube's own corners, 5 or 6 tetrahedra, else a
    centroid point and 12."""
    from mrviz.io.tetmesh import _HEX_QUADS, _cut_bits, _split_tables, split_cells

    table = _split_tables("hexahedron")
    assert len(table) == 46 and {len(t) for t in table.values()} == {5, 6}
    cube = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
                     [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
    rng = np.random.default_rng(7)
    seen = set()
    own = 0
    for _ in range(400):
        hexa = rng.permutation(8)  # point hexa[i] is the cube's corner i
        pts = np.empty((8, 3))
        pts[hexa] = cube
        bits = int(_cut_bits(hexa[None, :], _HEX_QUADS)[0])
        seen.add(bits)
        p, _, t = split_cells(pts, np.zeros(8), {"hexahedron": hexa[None, :]})
        if bits in table:
            assert len(p) == 8 and len(t) == len(table[bits])
            own += 1
        else:
            assert len(p) == 9 and len(t) == 12
        vol = volumes(p, t)
        assert (vol > 1e-12).all() and vol.sum() == pytest.approx(1.0)
        faces, cells, _ = tet_faces(p, t)
        assert boundary_area(p, faces, cells) == pytest.approx(6.0)
    assert len(seen) > 20 and own > 200


def test_mesh_without_volume_cells_is_an_input_error(tmp_path):
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    path = _write(tmp_path, "tri.vtu", pts, [("triangle", np.array([[0, 1, 2]]))],
                  {"s": np.zeros(3)})
    with pytest.raises(InputError, match="no tetrahedra.*found: triangle"):
        read_tetmesh(path, "s")


def test_nan_scalar_and_missing_file_are_input_errors(tmp_path):
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    path = _write(tmp_path, "nan.vtu", pts, [("tetra", np.array([[0, 1, 2, 3]]))],
                  {"s": np.array([0, np.nan, 1, 2])})
    with pytest.raises(InputError, match="1 NaN"):
        read_tetmesh(path, "s")
    with pytest.raises(InputError, match="no such file"):
        read_tetmesh(str(tmp_path / "none.vtu"), "s")
    bad = tmp_path / "junk.vtu"
    bad.write_text("not a mesh")
    with pytest.raises(InputError, match="cannot read"):
        read_tetmesh(str(bad), "s")


def test_degenerate_tets_are_left_out_of_faces():
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0]], float)
    tets = np.array([[0, 1, 2, 3], [0, 1, 2, 4]])  # the second is flat
    faces, cells, degenerate = tet_faces(pts, tets)
    assert degenerate == 1 and len(faces) == 4 and (cells.max(axis=1) == 0).all()


@pytest.mark.parametrize("ext", [".vtk", ".vtu"])
def test_legacy_vtk_and_xml_files_read_the_same(tmp_path, ext):
    g = grid_to_tets(np.arange(8.0).reshape(2, 2, 2))
    path = _write(tmp_path, "m" + ext, g.points, [("tetra", g.tets)], {"f": g.scalar})
    m = read_tetmesh(path, "f")
    np.testing.assert_allclose(m.points, g.points)
    np.testing.assert_array_equal(m.tets, g.tets)
    np.testing.assert_allclose(m.scalar, g.scalar)


def test_gmsh_file_is_read(tmp_path):
    # meshio's Gmsh writer keeps cells but not point data: the reader must get
    # as far as the point data and say what is missing
    g = grid_to_tets(np.arange(8.0).reshape(2, 2, 2))
    path = _write(tmp_path, "m.msh", g.points, [("tetra", g.tets)], {"f": g.scalar})
    assert len(meshio.read(path).cells[0].data) == len(g.tets)
    with pytest.raises(InputError, match="m.msh: the mesh has no point data"):
        read_tetmesh(path, "f")
