"""Mesh simplification job (issue 5): analytic shapes, VTK's vtkQuadricClustering as
the peer, every engine, and bad input."""

from __future__ import annotations

import os

import numpy as np
import pytest

import mrviz
from mrviz.cli import main
from mrviz.errors import InputError
from mrviz.io.meshes import read_mesh, read_ply
from mrviz.io.soup import read_soup, write_soup

# --------------------------------------------------------------------------- meshes


def icosphere(level: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere, outward faces: ``20 * 4**level`` triangles."""
    t = (1 + 5**0.5) / 2
    v = np.array([(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t),
                  (0, -1, -t), (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)], float)
    f = np.array([(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9),
                  (5, 11, 4), (11, 10, 2), (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2),
                  (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5), (2, 4, 11), (6, 2, 10),
                  (8, 6, 7), (9, 8, 1)])
    v /= np.linalg.norm(v, axis=1)[:, None]
    for _ in range(level):
        e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        ue, inv = np.unique(e, axis=0, return_inverse=True)
        mid = v[ue].mean(axis=1)
        mid /= np.linalg.norm(mid, axis=1)[:, None]
        ab, bc, ca = (inv.reshape(3, -1) + len(v))
        v = np.concatenate([v, mid])
        a, b, c = f.T
        f = np.concatenate([np.c_[a, ab, ca], np.c_[b, bc, ab], np.c_[c, ca, bc],
                            np.c_[ab, bc, ca]])
    return v, f


def box_mesh(lo, hi, n: int) -> np.ndarray:
    """Axis-aligned box, each face an n x n grid of quads split in two; outward.

    Returns triangles (m, 3, 3)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    s = np.linspace(0, 1, n + 1)
    u, w = np.meshgrid(s, s, indexing="ij")
    quads = []
    for axis in range(3):
        a, b = (axis + 1) % 3, (axis + 2) % 3
        for side in (0, 1):
            p = np.empty(u.shape + (3,))
            p[..., axis] = lo[axis] if side == 0 else hi[axis]
            p[..., a] = lo[a] + u * (hi[a] - lo[a])
            p[..., b] = lo[b] + w * (hi[b] - lo[b])
            q = np.stack([p[:-1, :-1], p[1:, :-1], p[1:, 1:], p[:-1, 1:]], axis=2).reshape(-1, 4, 3)
            # (a, b, axis) is right-handed, so the quad's normal is +axis; flip for the low side
            quads.append(q if side == 1 else q[:, ::-1])
    q = np.concatenate(quads)
    return np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])


def signed_volume(tris: np.ndarray) -> float:
    return float(np.einsum("ij,ij->i", tris[:, 0], np.cross(tris[:, 1], tris[:, 2])).sum() / 6)


def area(tris: np.ndarray) -> float:
    return float(np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]),
                                axis=1).sum() / 2)


def closed_oriented_manifold(faces: np.ndarray) -> bool:
    """Every directed edge once and its reverse once, and one fan around every vertex."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    d, counts = np.unique(e, axis=0, return_counts=True)
    if counts.max() != 1:
        return False
    rev = {tuple(x) for x in d[:, ::-1].tolist()}
    if rev != {tuple(x) for x in d.tolist()}:
        return False
    # vertex links: the edges opposite each vertex form a single cycle
    nxt: dict[int, dict[int, int]] = {}
    for a, b, c in faces.tolist():
        for v, x, y in ((a, b, c), (b, c, a), (c, a, b)):
            nxt.setdefault(v, {})[x] = y
    for link in nxt.values():
        start = next(iter(link))
        x, steps = link[start], 1
        while x != start and steps <= len(link):
            x, steps = link.get(x), steps + 1
            if x is None:
                return False
        if steps != len(link):
            return False
    return True


def run_simplify(tmp_path, tris, name="in.soup", **kw):
    src = os.path.join(tmp_path, name)
    write_soup(src, np.asarray(tris, np.float32))
    out = os.path.join(tmp_path, "out.ply")
    kw.setdefault("engine", "inline")
    result = mrviz.simplify(src, out, **kw)
    return read_ply(out), result


def generic_sphere(level, seed=0, radius=0.8, centre=(0.1, 0.2, -0.05)):
    """An icosphere rotated and moved off the grid's symmetry planes."""
    v, f = icosphere(level)
    rot, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return (v @ rot.T) * radius + np.asarray(centre), f


# --------------------------------------------------------------------------- analytic shapes


def test_flat_grid_stays_planar_and_keeps_orientation(tmp_path):
    n = 30
    s = np.linspace(0, 1, n + 1)
    x, y = np.meshgrid(s, s, indexing="ij")
    z = 0.3 * x - 0.2 * y + 0.5  # a tilted plane
    p = np.stack([x, y, z], axis=-1)
    q = np.stack([p[:-1, :-1], p[1:, :-1], p[1:, 1:], p[:-1, 1:]], axis=2).reshape(-1, 4, 3)
    tris = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    normal = np.array([-0.3, 0.2, 1.0]) / np.linalg.norm([-0.3, 0.2, 1.0])
    mesh, result = run_simplify(tmp_path, tris, grid=6)
    v = mesh.vertices.astype(float)
    assert 10 < len(mesh.faces) < len(tris) / 10
    np.testing.assert_allclose((v - [0, 0, 0.5]) @ normal, 0, atol=1e-6)
    t = v[mesh.faces]
    fn = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    assert np.all(fn @ normal > 0)  # the input's orientation, on every triangle


@pytest.mark.parametrize("grid", [(4, 2, 2), (8, 4, 4)])
def test_box_stays_a_box_with_corners_in_place(tmp_path, grid):
    lo, hi = np.array([-1.0, 0.0, 2.0]), np.array([1.0, 1.0, 3.0])
    tris = box_mesh(lo, hi, 12)
    assert signed_volume(tris) == pytest.approx(2.0)  # the helper's own sanity
    mesh, _ = run_simplify(tmp_path, tris, grid=grid)
    v = mesh.vertices.astype(float)
    corners = np.array([[hi[i] if (c >> i) & 1 else lo[i] for i in range(3)] for c in range(8)])
    dist = np.linalg.norm(v[None] - corners[:, None], axis=2).min(axis=1)
    np.testing.assert_allclose(dist, 0, atol=1e-6)
    on_face = (np.isclose(v, lo, atol=1e-6) | np.isclose(v, hi, atol=1e-6)).any(axis=1)
    assert on_face.all()
    assert np.all(v >= lo - 1e-6) and np.all(v <= hi + 1e-6)
    out = v[mesh.faces]
    assert signed_volume(out) == pytest.approx(2.0, rel=1e-5)
    assert area(out) == pytest.approx(area(tris), rel=1e-5)
    assert closed_oriented_manifold(mesh.faces)


def test_sphere_at_several_grids(tmp_path):
    v, f = generic_sphere(5)
    centre, radius = np.array([0.1, 0.2, -0.05]), 0.8
    counts = []
    for g in (32, 16, 8, 5, 4, 3):
        mesh, result = run_simplify(tmp_path, v[f], grid=g)
        diag = result.report["simplify"]["cell_diagonal"]
        r = np.linalg.norm(mesh.vertices.astype(float) - centre, axis=1)
        assert np.abs(r - radius).max() <= diag
        assert len(np.unique(mesh.faces)) == len(mesh.vertices)  # no unused vertex
        a, b, c = mesh.faces.T
        assert np.all((a != b) & (b != c) & (a != c))
        if g <= 5:  # finer grids may pinch (VTK gives the very same connectivity)
            assert closed_oriented_manifold(mesh.faces), f"grid {g}"
            out = mesh.vertices.astype(float)[mesh.faces]
            assert signed_volume(out) == pytest.approx(4 / 3 * np.pi * radius**3, rel=0.25)
        counts.append(len(mesh.faces))
    assert counts == sorted(counts, reverse=True) and len(set(counts)) == len(counts)


def test_cell_size_grid_is_world_aligned(tmp_path):
    tris = box_mesh([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], 8)
    mesh, result = run_simplify(tmp_path, tris, cell=0.25)
    g = result.report["simplify"]["grid"]
    assert tuple(g["dims"]) == (4, 4, 4) and tuple(g["origin"]) == (0.0, 0.0, 0.0)
    mesh2, _ = run_simplify(tmp_path, tris, grid=4)
    np.testing.assert_array_equal(mesh.faces, mesh2.faces)
    np.testing.assert_allclose(mesh.vertices, mesh2.vertices, atol=1e-6)
    # shifted by a fraction of a cell, the cells stay on multiples of 0.25
    _, result = run_simplify(tmp_path, tris + 0.1, cell=0.25)
    g = result.report["simplify"]["grid"]
    assert tuple(g["origin"]) == (0.0, 0.0, 0.0) and tuple(g["dims"]) == (5, 5, 5)


# --------------------------------------------------------------------------- engines, splits


def test_same_mesh_on_every_engine(tmp_path, engine):
    v, f = generic_sphere(4, seed=3)
    src = os.path.join(tmp_path, "s.soup")
    write_soup(src, v[f].astype(np.float32))
    ref = os.path.join(tmp_path, "inline.ply")
    mrviz.simplify(src, ref, grid=12, engine="inline", split_bytes=36 * 1000)
    out = os.path.join(tmp_path, f"{engine}.ply")
    mrviz.simplify(src, out, grid=12, engine=engine, workers=2, reducers=3,
                   split_bytes=36 * 1000)
    with open(ref, "rb") as a, open(out, "rb") as b:
        assert a.read() == b.read()


def test_one_or_many_map_tasks_and_reducers(tmp_path):
    v, f = generic_sphere(5, seed=4)
    one, r1 = run_simplify(tmp_path, v[f], grid=16, reducers=1)
    src = os.path.join(tmp_path, "in.soup")
    out = os.path.join(tmp_path, "many.ply")
    r2 = mrviz.simplify(src, out, grid=16, engine="inline", split_bytes=36 * 777, reducers=5)
    many = read_ply(out)
    assert r1.report["steps"][0]["maps"] == 1 and r2.report["steps"][0]["maps"] > 20
    np.testing.assert_array_equal(one.faces, many.faces)
    # per-task partial quadric sums travel as float32: vertices agree to ~1e-5 of a cell
    diag = r1.report["simplify"]["cell_diagonal"]
    np.testing.assert_allclose(one.vertices, many.vertices, rtol=0, atol=1e-4 * diag)


# --------------------------------------------------------------------------- input and output


def test_mesh_input_soup_output_and_report(tmp_path):
    v, f = generic_sphere(3)
    from mrviz.io.meshes import write_ply

    src = os.path.join(tmp_path, "sphere.ply")
    write_ply(src, v.astype(np.float32), f)
    out = os.path.join(tmp_path, "out.ply")
    soup = os.path.join(tmp_path, "out.soup")
    rep = os.path.join(tmp_path, "rep.json")
    result = mrviz.simplify(src, out, grid=5, soup=soup, engine="inline", report=rep)
    mesh = read_ply(out)
    tris, _ = read_soup(soup)
    np.testing.assert_array_equal(tris, mesh.vertices[mesh.faces])
    assert os.path.exists(rep)
    assert result.counters["triangles_in"] == len(f)
    assert result.report["simplify"]["output_triangles"] == len(mesh.faces)
    assert result.report["simplify"]["output_vertices"] == len(mesh.vertices)
    # no temporary files left next to the output
    assert sorted(os.listdir(tmp_path)) == sorted(
        ["sphere.ply", "out.ply", "out.soup", "out.soup.json", "rep.json"])


def test_one_cell_collapses_everything(tmp_path):
    mesh, result = run_simplify(tmp_path, box_mesh([0, 0, 0], [1, 1, 1], 3), grid=1)
    assert len(mesh.faces) == 0 and len(mesh.vertices) == 0
    assert result.counters["cells_occupied"] == 1


@pytest.mark.parametrize("grid", [0, -3, (4, 0, 4), 2.5])
def test_bad_grid(tmp_path, grid):
    with pytest.raises(InputError, match="grid"):
        run_simplify(tmp_path, box_mesh([0, 0, 0], [1, 1, 1], 2), grid=grid)


def test_bad_cell(tmp_path):
    with pytest.raises(InputError, match="cell"):
        run_simplify(tmp_path, box_mesh([0, 0, 0], [1, 1, 1], 2), cell=-1.0)


def test_empty_mesh(tmp_path):
    with pytest.raises(InputError, match="no triangles"):
        run_simplify(tmp_path, np.zeros((0, 3, 3)))


def test_all_nan_mesh(tmp_path):
    with pytest.raises(InputError, match="finite"):
        run_simplify(tmp_path, np.full((4, 3, 3), np.nan))


def test_nan_triangles_are_skipped_and_counted(tmp_path):
    v, f = generic_sphere(4, seed=5)
    tris = v[f].astype(np.float32)
    bad = np.arange(7, len(tris), 97)
    dirty = tris.copy()
    dirty[bad, 1, 2] = np.nan  # one corner of each; the others stay inside the bounds
    dirty[bad[::2], 0, 0] = np.inf
    clean_mesh, _ = run_simplify(tmp_path, np.delete(tris, bad, axis=0), name="a.soup", grid=10)
    mesh, result = run_simplify(tmp_path, dirty, name="b.soup", grid=10)
    assert result.counters["triangles_nonfinite"] == len(bad)
    assert result.report["simplify"]["triangles_nonfinite"] == len(bad)
    np.testing.assert_array_equal(mesh.faces, clean_mesh.faces)
    np.testing.assert_allclose(mesh.vertices, clean_mesh.vertices, atol=1e-6)


def test_cli(tmp_path, capsys):
    v, f = generic_sphere(3)
    src = os.path.join(tmp_path, "s.soup")
    write_soup(src, v[f].astype(np.float32))
    out = os.path.join(tmp_path, "o.ply")
    assert main(["simplify", src, "--grid", "4", "5", "6", "-o", out, "--engine", "inline"]) == 0
    mesh = read_ply(out)
    assert len(mesh.faces) > 0
    assert os.path.exists(out + ".report.json") or os.path.exists(
        os.path.splitext(out)[0] + ".report.json")
    capsys.readouterr()
    assert main(["simplify", src, "--grid", "0", "-o", out, "--engine", "inline"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "grid" in err[0]
    assert main(["simplify", os.path.join(tmp_path, "missing.soup"), "--grid", "4", "-o", out,
                 "--engine", "inline"]) == 2


# --------------------------------------------------------------------------- the peer


def _vtk_quadric_clustering(vertices: np.ndarray, faces: np.ndarray, divisions: int):
    import vtk
    from vtk.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray, vtk_to_numpy

    pts = vtk.vtkPoints()
    pts.SetData(numpy_to_vtk(np.ascontiguousarray(vertices, np.float32), deep=True))
    cells = vtk.vtkCellArray()
    offsets = np.arange(0, 3 * len(faces) + 1, 3, dtype=np.int64)
    cells.SetData(numpy_to_vtkIdTypeArray(offsets, deep=True),
                  numpy_to_vtkIdTypeArray(np.ascontiguousarray(faces, np.int64).ravel(), deep=True))
    poly = vtk.vtkPolyData()
    poly.SetPoints(pts)
    poly.SetPolys(cells)
    qc = vtk.vtkQuadricClustering()
    qc.SetInputData(poly)
    qc.AutoAdjustNumberOfDivisionsOff()
    qc.SetNumberOfDivisions(divisions, divisions, divisions)
    qc.Update()
    out = qc.GetOutput()
    v = vtk_to_numpy(out.GetPoints().GetData()).astype(np.float64)
    f = vtk_to_numpy(out.GetPolys().GetConnectivityArray()).reshape(-1, 3)
    return v, f


def _surface_samples(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Vertices and centroids of the triangles (points on the surface)."""
    return np.concatenate([v[np.unique(f)], v[f].mean(axis=1)])


def _distance_to_surface(points: np.ndarray, v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Distance of each point to the triangle surface (v, f), by VTK's cell locator."""
    import vtk
    from vtk.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray

    pts = vtk.vtkPoints()
    pts.SetData(numpy_to_vtk(np.ascontiguousarray(v, np.float64), deep=True))
    cells = vtk.vtkCellArray()
    offsets = np.arange(0, 3 * len(f) + 1, 3, dtype=np.int64)
    cells.SetData(numpy_to_vtkIdTypeArray(offsets, deep=True),
                  numpy_to_vtkIdTypeArray(np.ascontiguousarray(f, np.int64).ravel(), deep=True))
    poly = vtk.vtkPolyData()
    poly.SetPoints(pts)
    poly.SetPolys(cells)
    loc = vtk.vtkStaticCellLocator()
    loc.SetDataSet(poly)
    loc.BuildLocator()
    closest = [0.0, 0.0, 0.0]
    cell_id, sub_id, d2 = vtk.reference(0), vtk.reference(0), vtk.reference(0.0)
    out = np.empty(len(points))
    for i, p in enumerate(points.tolist()):
        loc.FindClosestPoint(p, closest, cell_id, sub_id, d2)
        out[i] = float(d2) ** 0.5
    return out


@pytest.mark.parametrize(("name", "divisions"), [("bunny.obj", 32), ("bunny.obj", 64),
                                                  ("bunny_scan.ply", 48)])
def test_against_vtk_quadric_clustering(tmp_path, data_dir, name, divisions):
    path = os.path.join(data_dir, name)
    mesh_in = read_mesh(path)
    out = os.path.join(tmp_path, "ours.ply")
    result = mrviz.simplify(path, out, grid=divisions, engine="inline")
    ours = read_ply(out)
    vv, vf = _vtk_quadric_clustering(mesh_in.vertices, mesh_in.faces, divisions)
    vtk_used = len(np.unique(vf))
    # same grid and binning, same duplicate rule: the same triangles (as cell sets)
    assert len(ours.faces) == pytest.approx(len(vf), rel=0.02)
    assert len(ours.vertices) == pytest.approx(vtk_used, rel=0.02)
    diag = result.report["simplify"]["cell_diagonal"]
    a = _distance_to_surface(_surface_samples(ours.vertices.astype(float), ours.faces), vv, vf)
    b = _distance_to_surface(_surface_samples(vv, vf), ours.vertices.astype(float), ours.faces)
    assert max(a.max(), b.max()) <= diag


def test_publish_joins_parts_without_holding_the_mesh(tmp_path):
    """The reducers' and step 3's parts are joined by copying file ranges: the
    driver holds neither the vertices nor the faces (tracemalloc sees numpy's
    allocations), and the PLY is the parts' blocks in part order."""
    import tracemalloc

    from mrviz.io.meshes import PLY_FACE_DTYPE, read_ply
    from mrviz.jobs.simplify import _publish

    rng = np.random.default_rng(5)
    verts, faces = [], []
    for p, (nv, nf) in enumerate([(300_000, 500_000), (0, 0), (200_000, 400_000)]):
        v = rng.random((nv, 3), dtype=np.float32)
        f = np.empty(nf, PLY_FACE_DTYPE)
        f["n"] = 3
        f["i"] = rng.integers(0, 500_000, (nf, 3))
        v.tofile(tmp_path / f"part-{p:05d}.v")
        f.tofile(tmp_path / f"part-{p:05d}.f")
        verts.append(v)
        faces.append(f["i"])
    out = str(tmp_path / "out.ply")
    _publish(str(tmp_path), str(tmp_path / "warm.ply"), None)  # imports outside the trace
    tracemalloc.start()
    _publish(str(tmp_path), out, None)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 1 << 20  # the mesh is 18 MB
    m = read_ply(out)
    np.testing.assert_array_equal(m.vertices, np.concatenate(verts))
    np.testing.assert_array_equal(m.faces, np.concatenate(faces))
