"""Quadric clustering kernels against hand-computed answers, numpy's pinv and scipy's
bounded least squares."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from mrviz.kernels import quadrics as Q

ZERO = np.zeros(3)


def _grid(n, lo=(0.0, 0.0, 0.0), hi=(1.0, 1.0, 1.0)):
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    dims = np.asarray(n if np.ndim(n) else (n, n, n), np.int64)
    step = (hi - lo) / dims
    inv = np.where(step > 0, 1.0 / np.where(step > 0, step, 1), 0.0)
    return lo, step, inv, dims


def _plane_quadric(n, d, w=1.0):
    """10-coefficient quadric of the plane n.x + d = 0 (n normalised here), weight w."""
    n = np.asarray(n, float) / np.linalg.norm(n)
    v = np.append(n, d)
    K = w * np.outer(v, v)
    return K[np.triu_indices(4)]


# --------------------------------------------------------------------------- per triangle


def test_triangle_quadric_hand_computed():
    tri = np.array([[0, 0, 1, 1, 0, 1, 0, 1, 1]], np.float32)  # area 1/2 in the plane z = 1
    q = Q.triangle_quadrics(tri, ZERO)
    np.testing.assert_allclose(q[0], 0.5 * np.array([0, 0, 0, 0, 0, 0, 0, 1, -1, 1.0]))
    q = Q.triangle_quadrics(tri, np.array([0.0, 0.0, 1.0]))  # about a point of the plane
    np.testing.assert_allclose(q[0], 0.5 * np.array([0, 0, 0, 0, 0, 0, 0, 1, 0, 0.0]))


def test_quadric_error_is_area_times_squared_distance():
    rng = np.random.default_rng(1)
    tris = rng.normal(size=(50, 9))
    pts = rng.normal(size=(50, 3))
    ref = np.array([0.3, -0.2, 0.7])
    q = Q.triangle_quadrics(tris, ref)
    p0, p1, p2 = tris[:, 0:3], tris[:, 3:6], tris[:, 6:9]
    cross = np.cross(p1 - p0, p2 - p0)
    area = 0.5 * np.linalg.norm(cross, axis=1)
    unit = cross / np.linalg.norm(cross, axis=1)[:, None]
    dist = np.einsum("ij,ij->i", pts - p0, unit)
    np.testing.assert_allclose(Q.quadric_error(q, pts - ref), area * dist**2, rtol=1e-9, atol=1e-12)


def test_degenerate_triangle_has_zero_quadric():
    tris = np.array([[0, 0, 0, 1, 1, 1, 2, 2, 2], [1, 1, 1, 1, 1, 1, 0, 0, 0]], np.float32)
    assert not Q.triangle_quadrics(tris, ZERO).any()


# --------------------------------------------------------------------------- cells


def test_cell_ids_hand_computed():
    origin, step, inv, dims = _grid((4, 5, 6))
    pts = np.array(
        [
            [0.0, 0.0, 0.0],
            [0.25, 0.0, 0.0],  # on a boundary: the upper cell
            [1.0, 1.0, 1.0],  # top face: clamped into the last cell
            [-0.1, 2.0, 0.5],  # outside: clamped
            [0.26, 0.41, 0.51],  # (1, 2, 3)
        ]
    )
    keys = Q.cell_ids(pts, origin, inv, dims)
    assert keys.dtype == np.uint64
    assert keys.tolist() == [0, 1, 3 + 4 * (4 + 5 * 5), 0 + 4 * (4 + 5 * 3), 1 + 4 * (2 + 5 * 3)]
    np.testing.assert_array_equal(
        Q.cell_coords(keys, dims), [[0, 0, 0], [1, 0, 0], [3, 4, 5], [0, 4, 3], [1, 2, 3]]
    )


def test_cell_keys_of_a_1024_grid_need_no_dense_grid():
    origin, step, inv, dims = _grid(1024)
    pts = np.array([[1.0, 1.0, 1.0], [0.5, 0.5, 0.5]])
    keys = Q.cell_ids(pts, origin, inv, dims)
    assert keys.tolist() == [1024**3 - 1, 512 + 1024 * (512 + 1024 * 512)]


# --------------------------------------------------------------------------- map kernel


def _reference_cluster(tris, origin, inv, dims):
    """Straightforward per-triangle Python version of cluster_triangles."""
    sums: dict[int, np.ndarray] = {}
    seen: set[frozenset] = set()
    triples = []
    skipped = 0
    for t in tris:
        if not np.isfinite(t).all():
            skipped += 1
            continue
        p = t.reshape(3, 3).astype(float)
        cells = []
        for v in p:
            ijk = np.clip(np.floor((v - origin) * inv), 0, dims - 1).astype(int)
            cells.append(int(ijk[0] + dims[0] * (ijk[1] + dims[1] * ijk[2])))
        q = Q.triangle_quadrics(t[None].astype(float), ZERO)[0]
        for c in cells:
            sums[c] = sums.get(c, 0) + q
        if len(set(cells)) == 3 and frozenset(cells) not in seen:
            seen.add(frozenset(cells))
            r = int(np.argmin(cells))
            triples.append(cells[r:] + cells[:r])
    return sums, triples, skipped


def test_cluster_triangles_matches_reference():
    rng = np.random.default_rng(2)
    base = rng.random((40, 9)).astype(np.float32)
    tris = np.concatenate([base, base[::-1], base[:, [3, 4, 5, 0, 1, 2, 6, 7, 8]]])  # duplicates
    tris[5, 4] = np.nan
    tris[17, 0] = np.inf
    origin, step, inv, dims = _grid((3, 4, 5))
    cells, quads, triples, skipped = Q.cluster_triangles(tris, ZERO, origin, inv, dims)
    ref_sums, ref_triples, ref_skipped = _reference_cluster(tris, origin, inv, dims)
    assert skipped == ref_skipped == 2
    assert sorted(cells.tolist()) == sorted(ref_sums)
    for c, q in zip(cells.tolist(), quads, strict=True):
        np.testing.assert_allclose(q, ref_sums[c], rtol=1e-12, atol=1e-15)
    assert triples.tolist() == ref_triples


def test_accumulator_that_fills_up_flushes_what_sums_to_the_reference():
    """A task's accumulator at a tiny budget grows, fills up and hands out its
    sums several times; summed per cell and deduplicated (first wins) across the
    flushes, they are the per-triangle reference over the whole stream."""
    rng = np.random.default_rng(3)
    centres = np.tile(rng.random((9000, 1, 3)) * 0.98, (1, 3, 1))
    base = (centres + 0.02 * rng.random((9000, 3, 3))).reshape(-1, 9).astype(np.float32)
    tris = np.concatenate([base, base[::-1]])
    origin, step, inv, dims = _grid((40, 41, 42))
    acc = Q.CellAccumulator(ZERO, origin, inv, dims, memory=8 * 112 * 6000)
    parts = []
    for s in range(0, len(tris), 1000):
        parts.extend(acc.add(tris[s:s + 1000]))
    parts.append(acc.take())
    assert len(parts) >= 3 and len(acc.cells) > 1 << 12  # it grew, then flushed
    ref_sums, ref_triples, _ = _reference_cluster(tris, origin, inv, dims)
    sums: dict[int, np.ndarray] = {}
    seen: set[frozenset] = set()
    triples = []
    for cells, quads, trip in parts:
        assert len(set(cells.tolist())) == len(cells)
        for c, q in zip(cells.tolist(), quads, strict=True):
            sums[c] = sums.get(c, 0) + q
        for t in trip.tolist():
            if frozenset(t) not in seen:
                seen.add(frozenset(t))
                triples.append(t)
    assert sorted(sums) == sorted(ref_sums)
    for c, q in sums.items():
        np.testing.assert_allclose(q, ref_sums[c], rtol=1e-12, atol=1e-15)
    assert triples == ref_triples


def test_sum_quadrics_and_unique_triples():
    keys = np.array([1, 1, 4, 7, 7, 7], np.uint64)
    q = np.arange(60, dtype=float).reshape(6, 10)
    cells, sums = Q.sum_quadrics(keys, q)
    assert cells.tolist() == [1, 4, 7]
    np.testing.assert_array_equal(sums, [q[0] + q[1], q[2], q[3] + q[4] + q[5]])
    tri = np.array([[5, 9, 7], [2, 3, 4], [5, 7, 9], [2, 4, 3], [5, 9, 7], [1, 8, 6]], np.uint64)
    # (5,7,9) sets: first is index 0 (orientation 5,9,7); (2,3,4): index 1
    assert Q.unique_triples(tri).tolist() == [5, 1, 0]


# --------------------------------------------------------------------------- the solve


def _solve_one(q, cell_lo, cell_hi, ref=ZERO):
    """Solve one quadric in the cell [cell_lo, cell_hi] of a 1-cell grid."""
    origin, step, inv, dims = _grid(1, cell_lo, cell_hi)
    return Q.solve_vertices(np.zeros(1, np.uint64), np.asarray(q, float)[None], ref, origin,
                            step, dims)[0]


def test_three_planes_give_their_intersection():
    q = _plane_quadric([1, 0, 0], -0.2) + _plane_quadric([0, 1, 0], -0.7) + _plane_quadric(
        [0, 0, 1], -0.4, 3.0)
    np.testing.assert_allclose(_solve_one(q, (0, 0, 0), (1, 1, 1)), [0.2, 0.7, 0.4], atol=1e-12)


def test_one_plane_projects_the_cell_centre():
    q = _plane_quadric([0, 0, 1], -0.3)
    np.testing.assert_allclose(_solve_one(q, (0, 0, 0), (1, 1, 1)), [0.5, 0.5, 0.3], atol=1e-12)
    n = np.array([1.0, 2.0, 2.0]) / 3  # tilted plane through (0.4, 0.5, 0.6)
    q = _plane_quadric(n, -n @ [0.4, 0.5, 0.6])
    c = np.array([0.5, 0.5, 0.5])
    expect = c - (n @ c - n @ [0.4, 0.5, 0.6]) * n
    np.testing.assert_allclose(_solve_one(q, (0, 0, 0), (1, 1, 1)), expect, atol=1e-12)


def test_two_planes_give_the_crease_point_nearest_the_centre():
    q = _plane_quadric([1, 0, 0], -0.3) + _plane_quadric([0, 1, 0], -0.6)
    np.testing.assert_allclose(_solve_one(q, (0, 0, 0), (1, 1, 1)), [0.3, 0.6, 0.5], atol=1e-12)


def test_zero_quadric_gives_the_centre():
    np.testing.assert_allclose(_solve_one(np.zeros(10), (0, 1, 2), (1, 3, 5)), [0.5, 2, 3.5])


def test_matches_numpy_pinv_with_relative_cutoff():
    rng = np.random.default_rng(3)
    for trial in range(200):
        # planes through points near the centre, some nearly parallel (small singular values)
        k = rng.integers(1, 5)
        base = rng.normal(size=3)
        normals = base + rng.normal(size=(k, 3)) * 10.0 ** rng.uniform(-4, 0)
        pts = 0.5 + rng.normal(size=(k, 3)) * 0.01
        q = sum(_plane_quadric(n, -n @ p / np.linalg.norm(n), rng.uniform(0.1, 2))
                for n, p in zip(normals, pts, strict=True))
        K = np.zeros((4, 4))
        K[np.triu_indices(4)] = q
        A = np.triu(K[:3, :3]) + np.triu(K[:3, :3], 1).T
        b = K[:3, 3]
        c = np.full(3, 0.5)
        expect = c + np.linalg.pinv(A, rcond=1e-3, hermitian=True) @ (-(A @ c) - b)
        if np.all(np.abs(expect - 0.5) < 0.499):  # interior: no clamping involved
            np.testing.assert_allclose(_solve_one(q, (0, 0, 0), (1, 1, 1)), expect, atol=1e-9,
                                       err_msg=f"trial {trial}")


def test_outside_minimum_is_the_box_constrained_optimum():
    rng = np.random.default_rng(4)
    checked = 0
    for _ in range(200):
        k = rng.integers(1, 5)
        normals = rng.normal(size=(k, 3))
        normals /= np.linalg.norm(normals, axis=1)[:, None]
        pts = rng.uniform(-1.5, 2.5, size=(k, 3))  # planes often miss the cell [0, 1]^3
        w = rng.uniform(0.1, 2, size=k)
        d = -np.einsum("ij,ij->i", normals, pts)
        q = sum(_plane_quadric(n, di, wi) for n, di, wi in zip(normals, d, w, strict=True))
        x = _solve_one(q, (0, 0, 0), (1, 1, 1))
        assert np.all(x >= 0) and np.all(x <= 1)
        # energy = sum w (n.x + d)^2: a bounded linear least-squares problem
        sw = np.sqrt(w)
        best = lsq_linear(normals * sw[:, None], -d * sw, bounds=(0, 1), method="bvls")
        e_ours = Q.quadric_error(q, x)
        e_peer = Q.quadric_error(q, best.x)
        assert e_ours <= e_peer + 1e-9 * max(1.0, e_peer)
        if k >= 3:
            checked += 1
    assert checked > 50


def test_vertex_of_a_plane_stays_on_the_plane_inside_its_cell():
    # the plane crosses the cell near a corner, so the projected centre is outside
    n = np.array([1.0, 1.0, 1.0]) / np.sqrt(3)
    q = _plane_quadric(n, -n @ [0.1, 0.1, 0.05])
    x = _solve_one(q, (0, 0, 0), (1, 1, 1))
    assert np.all(x >= 0) and np.all(x <= 1)
    assert abs(n @ x - n @ [0.1, 0.1, 0.05]) < 1e-12


def test_flat_axis():
    q = _plane_quadric([0, 0, 1], -2.0) + _plane_quadric([1, 0, 0], -0.25)
    x = _solve_one(q, (0, 0, 2), (1, 1, 2))  # z extent 0
    np.testing.assert_allclose(x, [0.25, 0.5, 2.0], atol=1e-12)


@pytest.mark.parametrize("ref", [ZERO, np.array([1e6, -1e6, 5e5])])
def test_many_cells_vectorised_and_each_in_its_cell(ref):
    rng = np.random.default_rng(5)
    origin, step, inv, dims = _grid((7, 5, 3), (1e6, -1e6, 5e5), (1e6 + 7, -1e6 + 5, 5e5 + 3))
    tris = (origin + rng.random((3000, 9)).reshape(-1, 3) * (step * dims)).reshape(-1, 9)
    cells, quads, _, _ = Q.cluster_triangles(tris, ref, origin, inv, dims)
    v = Q.solve_vertices(cells, quads, ref, origin, step, dims)
    ijk = Q.cell_coords(cells, dims)
    lo = origin + ijk * step
    assert np.all(v >= lo - 1e-6) and np.all(v <= lo + step + 1e-6)


def test_flat_cell_outside_minimum_is_the_plane_point_nearest_the_centre():
    from scipy.optimize import minimize

    rng = np.random.default_rng(6)
    for _ in range(30):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        corner = rng.uniform(0, 1, size=3) * 0.2  # the plane cuts the box near a corner
        q = _plane_quadric(n, -n @ corner)
        x = _solve_one(q, (0, 0, 0), (1, 1, 1))
        assert abs(n @ (x - corner)) < 1e-9 and np.all(x >= 0) and np.all(x <= 1)
        peer = minimize(lambda p: np.sum((p - 0.5) ** 2), corner, method="SLSQP",
                        bounds=[(0, 1)] * 3,
                        constraints=[{"type": "eq", "fun": lambda p, n=n, c=corner: n @ (p - c)}],
                        options={"ftol": 1e-14, "maxiter": 500})
        assert np.linalg.norm(x - 0.5) <= np.linalg.norm(peer.x - 0.5) + 1e-6


def test_merge_sorted_records_matches_numpy_reductions():
    rng = np.random.default_rng(7)
    n = 3000
    keys = np.sort(rng.integers(0, 200, n).astype(np.uint64))
    keys[1000:1100] = keys[1000]  # one key with a large group (the merge-sort path)
    is_t = rng.random(n) < 0.4
    quads = rng.normal(size=(n, 10))
    bits = rng.integers(200, 230, size=(n, 3)).astype(np.uint64)  # few sets: many duplicates
    bits[:, 0] = keys
    is_t[1000:1090] = True
    cells, sums, triples = Q.merge_sorted_records(keys, quads, bits, is_t)
    ref_cells, ref_sums = Q.sum_quadrics(keys[~is_t], quads[~is_t])
    np.testing.assert_array_equal(cells, ref_cells)
    np.testing.assert_allclose(sums, ref_sums, rtol=1e-12)
    tb = bits[is_t]
    np.testing.assert_array_equal(triples, tb[Q.unique_triples(tb)])
    # referenced vertices: keys that also carry a non-vertex record
    is_v = ~is_t
    mask = Q.referenced_mask(keys, is_v)
    ref = np.isin(keys, keys[~is_v]) & is_v
    np.testing.assert_array_equal(mask, ref)


def test_cell_local_quadrics_give_the_same_vertices():
    rng = np.random.default_rng(8)
    origin, step, inv, dims = _grid((9, 7, 5), (10.0, -3.0, 2.0), (19.0, 4.0, 7.0))
    ref = origin + step * dims / 2
    tris = (origin + rng.random((3000, 3)) * (step * dims)).reshape(-1, 9)
    cells, quads, _, _ = Q.cluster_triangles(tris, ref, origin, inv, dims)
    world = Q.solve_vertices(cells, quads, ref, origin, step, dims)
    local = Q.localize_quadrics(cells, quads, ref, origin, step, dims)
    np.testing.assert_allclose(Q.solve_local_vertices(cells, local, origin, step, dims), world,
                               atol=1e-9)
    # the error about the centre, up to the dropped constant: E(m + y) - E(m)
    ijk = Q.cell_coords(cells, dims)
    m = origin + (ijk + 0.5) * step - ref
    y = rng.normal(size=m.shape) * step
    lq = np.zeros((len(cells), 10))
    lq[:, :9] = local
    np.testing.assert_allclose(Q.quadric_error(quads, m + y) - Q.quadric_error(quads, m),
                               Q.quadric_error(lq, y), rtol=1e-9, atol=1e-9)
    # shuffled as float32 the vertices move by a tiny fraction of a cell
    v32 = Q.solve_local_vertices(cells, local.astype(np.float32), origin, step, dims)
    assert np.percentile(np.linalg.norm(v32 - world, axis=1), 99) < 1e-4 * np.linalg.norm(step)
