"""Marching-cubes kernel and tables: analytic truths, topology, slab independence."""

from __future__ import annotations

import os

import numpy as np
import pytest
from conftest import DATA, unavailable
from scipy.special import ellipeinc, ellipkinc

from mrviz.kernels import mc_tables
from mrviz.kernels.marching_cubes import (
    CENTRE_ID_BIT,
    marching_cubes,
    marching_cubes_chunks,
    marching_cubes_slab,
    record_edges,
    weld,
)

HEAD = os.path.join(DATA, "t1_head_256.nii.gz")


def grid(n: int, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centred coordinates (z, y, x) of an n^3 grid of spacing h."""
    g = (np.arange(n) - (n - 1) / 2) * h
    return np.meshgrid(g, g, g, indexing="ij")


def area_volume(points: np.ndarray) -> tuple[float, float]:
    """Surface area and signed enclosed volume (divergence theorem) of a soup."""
    p = points.astype(np.float64)
    cr = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    return 0.5 * np.linalg.norm(cr, axis=1).sum(), np.einsum("ij,ij->", p[:, 0], cr) / 6.0


def ellipsoid_area(a: float, b: float, c: float) -> float:
    """Exact area of an ellipsoid with a >= b >= c (Legendre's elliptic-integral form)."""
    phi = np.arccos(c / a)
    k2 = a * a * (b * b - c * c) / (b * b * (a * a - c * c))
    s = np.sin(phi)
    return 2 * np.pi * c * c + 2 * np.pi * a * b / s * (
        ellipeinc(phi, k2) * s * s + ellipkinc(phi, k2) * np.cos(phi) ** 2
    )


# --------------------------------------------------------------------------- tables


def test_table_orientation_and_sizes():
    mc_tables.check_orientation()
    assert mc_tables.NTRI[0, 0] == 0 and mc_tables.NTRI[255, 0] == 0
    # a single above corner is cut off by one triangle, whose normal leaves that corner
    e = mc_tables.TRI_TABLE[1, 0, :3]
    assert mc_tables.NTRI[1, 0] == 1 and sorted(e) == [0, 3, 8]
    # case 5 = corners 0 and 2 above: only face z=0 (number 4) has them diagonal
    assert mc_tables.AMBIGUOUS_FACES[5] == 1 << 4


def test_face_segments_depend_only_on_the_face():
    # The crack-freeness argument: a face's segments (as an undirected set of edge
    # pairs) are a function of the face's four corner signs and decision bit only.
    for f in range(6):
        for case in range(256):
            sig = tuple((case >> int(c)) & 1 for c in mc_tables.FACES[f])
            for conn in (False, True):
                segs = frozenset(frozenset(s) for s in mc_tables.face_segments(case, f, conn))
                other = sum(((case >> int(c)) & 1) << int(c) for c in mc_tables.FACES[f])
                assert segs == frozenset(
                    frozenset(s) for s in mc_tables.face_segments(other, f, conn)
                ), (f, sig)


# --------------------------------------------------------------------------- analytic


@pytest.mark.parametrize("n", [48])
def test_sphere_area_volume_within_1_percent_and_converging(n):
    errs = []
    for m in (n // 2, n):
        h = 2.6 / (m - 1)  # the sphere of radius 1 fills most of the grid
        z, y, x = grid(m, h)
        f = (1.0 - np.sqrt(x * x + y * y + z * z)).astype(np.float32)
        tr = marching_cubes(f, 0.0, spacing=(h, h, h))
        a, v = area_volume(tr.points)
        errs.append((abs(a / (4 * np.pi) - 1), abs(v / (4 / 3 * np.pi) - 1)))
    assert errs[-1][0] < 0.01 and errs[-1][1] < 0.01, errs
    assert errs[1][0] < errs[0][0] and errs[1][1] < errs[0][1], errs


def test_ellipsoid_area_volume_within_1_percent_and_converging():
    a, b, c = 1.2, 0.9, 0.6
    errs = []
    for m in (24, 48):
        h = 2.7 / (m - 1)
        z, y, x = grid(m, h)
        f = 1.0 - np.sqrt((x / a) ** 2 + (y / b) ** 2 + (z / c) ** 2)
        tr = marching_cubes(f, 0.0, spacing=(h, h, h), origin=(-1.35, -1.35, -1.35))
        ar, v = area_volume(tr.points)
        exact_v = 4 / 3 * np.pi * a * b * c
        errs.append((abs(ar / ellipsoid_area(a, b, c) - 1), abs(v / exact_v - 1)))
    assert errs[-1][0] < 0.01 and errs[-1][1] < 0.01, errs
    assert errs[1][0] < errs[0][0] and errs[1][1] < errs[0][1], errs


def test_anisotropic_spacing_and_origin_place_the_sphere():
    # sample x twice as finely as z: the surface is the same sphere of radius 10
    sx, sy, sz = 0.5, 0.75, 1.0
    x = np.arange(64) * sx - 16
    y = np.arange(44) * sy - 16
    z = np.arange(33) * sz - 16
    zz, yy, xx = np.meshgrid(z, y, x, indexing="ij")
    f = 10.0 - np.sqrt(xx**2 + yy**2 + zz**2)
    tr = marching_cubes(f, 0.0, spacing=(sx, sy, sz), origin=(-16, -16, -16))
    r = np.linalg.norm(tr.points.reshape(-1, 3), axis=1)
    assert abs(r.mean() - 10) < 0.05 and r.max() < 10.1 and r.min() > 9.8
    a, v = area_volume(tr.points)
    assert abs(v / (4 / 3 * np.pi * 1000) - 1) < 0.01 and abs(a / (4 * np.pi * 100) - 1) < 0.01


def test_normals_follow_the_descent_direction():
    z, y, x = grid(32, 1.0)
    f = 11.0 - np.sqrt(x * x + y * y + z * z)  # greater inside: normals point outward
    tr = marching_cubes(f, 0.0, normals=True)
    p = tr.points.reshape(-1, 3) - 15.5  # positions are voxel indices; the centre is 15.5
    radial = p / np.linalg.norm(p, axis=1, keepdims=True)
    dots = np.einsum("ij,ij->i", radial, tr.normals.reshape(-1, 3))
    assert dots.min() > 0.98
    # the winding agrees: face normals point outward too (positive enclosed volume)
    assert area_volume(tr.points)[1] > 0


# --------------------------------------------------------------------------- topology


def edge_use(faces: np.ndarray) -> tuple[dict, dict]:
    """Undirected use count and directed use count of every mesh edge."""
    und: dict = {}
    dire: dict = {}
    for a, b, c in faces.tolist():
        for u, v in ((a, b), (b, c), (c, a)):
            k = (min(u, v), max(u, v))
            und[k] = und.get(k, 0) + 1
            dire[(u, v)] = dire.get((u, v), 0) + 1
    return und, dire


def on_boundary(edge_ids: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """Whether each grid edge lies in a boundary face of a (nz, ny, nx) grid
    (cell-centre vertices never do)."""
    centre = (edge_ids & CENTRE_ID_BIT) != 0
    edge_ids = np.where(centre, np.uint64(0), edge_ids)
    nz, ny, nx = shape
    axis = edge_ids % 3
    lin = edge_ids // 3
    x, y, z = lin % nx, (lin // nx) % ny, lin // (nx * ny)
    bx = ((x == 0) | (x == nx - 1)) & (axis != 0)
    by = ((y == 0) | (y == ny - 1)) & (axis != 1)
    bz = ((z == 0) | (z == nz - 1)) & (axis != 2)
    return (bx | by | bz) & ~centre


def check_closed(edges: np.ndarray, points: np.ndarray, shape) -> int:
    """Assert every welded edge off the volume boundary is shared by exactly two
    triangles, with opposite directions; return the number of triangles."""
    verts, faces, _ = weld(edges, points)
    vid = np.empty(len(verts), np.uint64)
    vid[faces.ravel()] = edges.ravel()
    bnd = on_boundary(vid, shape)
    und, dire = edge_use(faces)
    for (u, v), k in und.items():
        if bnd[u] and bnd[v]:
            assert k <= 2
        else:
            assert k == 2, f"edge {(u, v)} used by {k} triangles"
            assert dire.get((u, v), 0) == 1 and dire.get((v, u), 0) == 1, "inconsistent winding"
    return len(faces)


def test_random_fields_are_closed_manifolds():
    # White noise visits every case, with many ambiguous faces on both sides of the
    # decider; integer-valued noise adds exact ties (corner value == isovalue).
    rng = np.random.default_rng(7)
    total = 0
    for trial in range(6):
        shape = (9 + trial, 11, 10)
        f = rng.standard_normal(shape)
        if trial % 2:
            f = np.round(f * 2)
        levels = np.array([-0.5, 0.0, 0.3]) if trial % 2 == 0 else np.array([-1.0, 0.0, 1.0])
        tr = marching_cubes(f, levels)
        for l in range(len(levels)):
            e, p, _ = tr.level(l)
            total += check_closed(e, p, shape)
    assert total > 10_000


def test_every_case_and_decision_is_covered_by_the_random_fields():
    rng = np.random.default_rng(7)
    f = rng.standard_normal((24, 24, 24))
    bits = (f >= 0).astype(np.int64)
    case = np.zeros((23, 23, 23), np.int64)
    for c, (dx, dy, dz) in enumerate(mc_tables.CORNERS):
        case |= bits[dz : dz + 23, dy : dy + 23, dx : dx + 23] << c
    assert len(np.unique(case)) == 256
    check_closed(*marching_cubes(f, 0.0)[1:3], f.shape)


def test_real_head_is_closed():
    import nibabel as nib

    if not os.path.exists(HEAD):
        unavailable(f"real data not found: {HEAD}")
    vol = np.asarray(nib.load(HEAD).dataobj)[::4, ::4, ::4].T.copy()  # (z, y, x) 64^3
    for level in (30.5, 90.0):
        tr = marching_cubes(vol, level)
        assert check_closed(tr.edges, tr.points, vol.shape) > 1000


# --------------------------------------------------------------------------- NaN, dtypes, levels


def test_nan_cells_produce_no_triangles_and_leave_the_rest():
    z, y, x = grid(24, 1.0)
    f = 8.0 - np.sqrt(x * x + y * y + z * z)
    full = marching_cubes(f, 0.0)
    # NaN at a voxel next to the surface: exactly the 8 cells touching it lose theirs
    i, j, k = 12, 12, 4  # z, y, x of a voxel about 7.5 from the centre
    g = f.copy()
    g[i, j, k] = np.nan
    part = marching_cubes(g, 0.0)
    c = full.points.mean(axis=1)  # centroids, (x, y, z)
    lo = np.array([k - 1, j - 1, i - 1])  # positions are voxel indices (x, y, z)
    inside = np.all((c >= lo) & (c <= lo + 2), axis=1)
    assert inside.sum() > 0
    kept = full.points[~inside]
    assert len(part.points) == len(kept)
    np.testing.assert_array_equal(part.points, kept)


@pytest.mark.parametrize("dtype", [np.uint8, np.int16, np.uint16, np.float32])
def test_integer_and_single_dtypes_match_float64(dtype):
    rng = np.random.default_rng(3)
    f = rng.integers(0, 200, (12, 13, 14)).astype(dtype)
    a = marching_cubes(f, [50.5, 120.25])
    b = marching_cubes(f.astype(np.float64), [50.5, 120.25])
    np.testing.assert_array_equal(a.offsets, b.offsets)
    np.testing.assert_array_equal(a.edges, b.edges)
    np.testing.assert_array_equal(a.points, b.points)


def test_levels_outside_the_range_and_constant_volume_give_nothing():
    f = np.random.default_rng(0).random((8, 8, 8))
    tr = marching_cubes(f, [-1.0, 2.0])
    assert list(tr.offsets) == [0, 0, 0]
    assert len(marching_cubes(np.full((6, 6, 6), 3.0), 3.0).edges) == 0


def test_many_levels_in_one_pass_equal_one_pass_each():
    rng = np.random.default_rng(5)
    f = rng.standard_normal((10, 12, 11)).cumsum(axis=0)
    levels = np.linspace(-2, 2, 20)  # > 16: the binary-search classifier
    many = marching_cubes(f, levels, normals=True)
    for l in (0, 7, 19):
        one = marching_cubes(f, levels[l], normals=True)
        e, p, n = many.level(l)
        np.testing.assert_array_equal(e, one.edges)
        np.testing.assert_array_equal(p, one.points)
        np.testing.assert_array_equal(n, one.normals)


def test_bad_arguments():
    f = np.zeros((4, 4, 4))
    with pytest.raises(ValueError, match="increasing"):
        marching_cubes(f, [1.0, 0.0])
    with pytest.raises(ValueError, match="dtype"):
        marching_cubes(f.astype(np.int64), 0.0)
    with pytest.raises(ValueError, match="3-D"):
        marching_cubes(np.zeros((4, 4)), 0.0)
    with pytest.raises(ValueError, match="finite"):
        marching_cubes(f, np.nan)


# --------------------------------------------------------------------------- slabs and welding


def test_slabs_with_offsets_reproduce_the_whole_volume_bit_for_bit():
    rng = np.random.default_rng(11)
    f = rng.standard_normal((23, 9, 10)).astype(np.float32)
    levels = np.array([-0.3, 0.4])
    whole = marching_cubes_chunks(f, levels, normals=True, chunk=50)
    cuts = [0, 5, 6, 14, 22]
    parts = []
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        lo, hi = max(a - 1, 0), min(b + 2, 23)  # one slice of gradient context each side
        parts += marching_cubes_chunks(
            f[lo:hi], levels, cells=(a - lo, b - lo), z_offset=lo, volume_nz=23, normals=True
        )
    for l in range(2):
        w = np.concatenate([r for k, r in whole if k == l])
        p = np.concatenate([r for k, r in parts if k == l])
        assert w.tobytes() == p.tobytes()


def test_weld_merges_shared_edges_into_a_sphere():
    z, y, x = grid(30, 1.0)
    f = 10.0 - np.sqrt(x * x + y * y + z * z)
    tr = marching_cubes(f, 0.0, normals=True)
    verts, faces, vn = weld(tr.edges, tr.points, tr.normals)
    assert len(verts) == len(np.unique(tr.edges))
    assert len(verts) - len(faces) * 3 // 2 + len(faces) == 2  # Euler: a sphere
    np.testing.assert_array_equal(verts[faces], tr.points)
    np.testing.assert_array_equal(vn[faces], tr.normals)
    # records carry the same ids
    rec = np.concatenate([r for _, r in marching_cubes_chunks(f, [0.0])])
    np.testing.assert_array_equal(record_edges(rec), tr.edges)


def test_slab_of_wrong_shape_rejected():
    with pytest.raises(ValueError, match="cell range"):
        marching_cubes_slab(np.zeros((4, 4, 4)), np.array([0.0]), cells=(0, 4))


def test_stored_tables_are_the_built_tables():
    """mc_tables.npz (loaded at import, to spare every process the 0.3 s build)
    holds exactly what the table construction makes."""
    from mrviz.kernels import mc_tables

    built = mc_tables._build()
    stored = (mc_tables.TRI_TABLE, mc_tables.NTRI, mc_tables.EDGE_MASK, mc_tables.CENTRE_MASK,
              mc_tables.AMBIGUOUS_FACES)
    with np.load(mc_tables.TABLES_FILE) as z:
        assert len(z.files) == 5
    for a, b in zip(stored, built, strict=True):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
