"""Quadric vertex clustering kernels (OoCS / OoCSx, Lindstrom 2000, Lindstrom & Silva 2001).

Everything here is plain numpy or ``@njit(cache=True, nogil=True)`` numba, single threaded,
and works on many triangles or many cells per call (no Python loop per item).

Quadric form
------------
A quadric is stored as the 10 upper-triangle coefficients of the symmetric 4x4
matrix ``K = [[A, b], [b^T, c]]`` in row-major order::

    q = [a00, a01, a02, b0, a11, a12, b1, a22, b2, c]

so that the error at a point ``x`` is ``E(x) = x^T A x + 2 b^T x + c``. The plane
quadric of a triangle with unit normal ``n`` and offset ``d`` (plane
``n.x + d = 0``) is ``area * [n; d][n; d]^T``: ``E(x)`` is the area times the
squared distance of ``x`` to the triangle's plane (Garland & Heckbert's
area-weighted plane quadric, as Lindstrom uses it). Coordinates are taken
relative to a reference point ``ref`` (the grid centre) so that ``b`` and ``c``
do not lose precision for meshes far from the origin.

Grid
----
A grid has an ``origin``, a cell ``step`` and ``dims = (nx, ny, nz)``. A point
``p`` falls in cell ``i = floor((p - origin) * inv_step)`` per axis, clamped to
``[0, dims - 1]`` (so the top face of the bounds belongs to the last cell), with
``inv_step = 1 / step`` (0 on a flat axis); this is exactly
``vtkQuadricClustering::HashPoint``. The cell key is the linear index
``i + nx * (j + ny * k)`` as ``uint64`` (x varies fastest, as in VTK); the grid
is never allocated, only occupied cells appear in hash tables and arrays.

Representative vertex
---------------------
:func:`solve_vertices` minimises the summed quadric of each cell:

1. About the cell centre ``m``, solve ``A d = -(A m + b)`` with the
   pseudo-inverse of ``A`` from its eigen/singular decomposition (``A`` is
   symmetric positive semi-definite, so both coincide), dropping singular values
   below ``threshold`` (1e-3) times the largest. In flat or creased regions this
   gives the minimiser nearest the cell centre instead of an unstable solution.
   This step is what Lindstrom (2000) and VTK's vtkQuadricClustering
   (``ComputeRepresentativePoint``, same 1e-3 threshold) do.
2. If ``m + d`` lies outside the cell's box, the vertex is replaced by the
   minimiser of the quadric over the closed box: the best of the minimisers on
   the 6 faces (2x2 pseudo-inverse solves, kept if inside the face) and on the
   12 edges (1-D minimisers clamped to the edge, which also covers the
   corners). For a convex quadratic this is the exact box-constrained optimum,
   in the spirit of Lindstrom & Silva (2001), who constrain the vertex to an
   optimal position inside its cell. When the optimum is not unique (a flat or
   creased cell: every point of the plane inside the box has the same error),
   the candidate nearest the cell centre wins among those within a relative
   1e-5 of the least error (well above the ~1e-7 rounding of quadrics shuffled
   as float32) -- the constrained counterpart of the pseudo-inverse's
   minimum-norm choice; an arbitrary choice there flips output triangles in
   flat regions. VTK instead shrinks the offset ``d`` to
   the cell's circumscribed sphere (radius half the diagonal), which may leave
   the vertex outside the cell and is not the constrained optimum.

So every representative vertex lies in its own (closed) cell.

What the job uses, and what only the tests use
-----------------------------------------------
The simplify job (:mod:`mrviz.jobs.simplify`) calls :func:`cluster_triangles`,
:func:`localize_quadrics`, :func:`merge_sorted_records`,
:func:`solve_local_vertices` and :func:`referenced_mask`. The others are
**reference implementations kept for the tests** (``tests/test_quadrics.py``),
plain and separately written versions of the same arithmetic that the fused
kernels are checked against: :func:`triangle_quadrics` (one quadric per
triangle), :func:`quadric_error`, :func:`cell_ids`, :func:`sum_quadrics`,
:func:`unique_triples` and :func:`solve_vertices` (the global-frame solve that
:func:`solve_local_vertices` must match). They stay here because they share
the kernels' private helpers (``_plane_quadric``, ``_solve_cell``).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from numba import njit

EMPTY = np.uint64(0xFFFFFFFFFFFFFFFF)
_HASH_MUL = np.uint64(0x9E3779B97F4A7C15)
SV_THRESHOLD = 1e-3


# --------------------------------------------------------------------------- per triangle


@njit(cache=True, nogil=True, inline="always")
def _plane_coeffs(x0, y0, z0, x1, y1, z1, x2, y2, z2):
    """Area-weighted plane quadric of one triangle (coordinates already relative
    to the reference point) as a tuple of its 10 coefficients (scalars, so that
    a kernel keeps them in registers)."""
    ux = x1 - x0
    uy = y1 - y0
    uz = z1 - z0
    vx = x2 - x0
    vy = y2 - y0
    vz = z2 - z0
    nx = uy * vz - uz * vy
    ny = uz * vx - ux * vz
    nz = ux * vy - uy * vx
    ln = np.sqrt(nx * nx + ny * ny + nz * nz)
    if ln == 0.0 or not np.isfinite(ln):
        return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    area = 0.5 * ln
    nx /= ln
    ny /= ln
    nz /= ln
    d = -(nx * x0 + ny * y0 + nz * z0)
    return (area * nx * nx, area * nx * ny, area * nx * nz, area * nx * d,
            area * ny * ny, area * ny * nz, area * ny * d,
            area * nz * nz, area * nz * d, area * d * d)


@njit(cache=True, nogil=True)
def _plane_quadric(x0, y0, z0, x1, y1, z1, x2, y2, z2, out):
    """:func:`_plane_coeffs` written into ``out[0:10]``."""
    q = _plane_coeffs(x0, y0, z0, x1, y1, z1, x2, y2, z2)
    for t in range(10):
        out[t] = q[t]


@njit(cache=True, nogil=True)
def triangle_quadrics(tris, ref):
    """Area-weighted plane quadric of every triangle.

    Reference for the tests only: the job does not call it.

    Parameters
    ----------
    tris : numpy.ndarray, shape (n, 9), float32 or float64
        Triangle corners ``x0 y0 z0 x1 y1 z1 x2 y2 z2``.
    ref : numpy.ndarray, shape (3,), float64
        Reference point the quadrics are expressed about.

    Returns
    -------
    numpy.ndarray, shape (n, 10), float64
        Quadrics in the 10-coefficient form (zero for degenerate triangles).
    """
    n = tris.shape[0]
    out = np.empty((n, 10), np.float64)
    for t in range(n):
        _plane_quadric(
            tris[t, 0] - ref[0], tris[t, 1] - ref[1], tris[t, 2] - ref[2],
            tris[t, 3] - ref[0], tris[t, 4] - ref[1], tris[t, 5] - ref[2],
            tris[t, 6] - ref[0], tris[t, 7] - ref[1], tris[t, 8] - ref[2],
            out[t],
        )
    return out


def quadric_error(q: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Evaluate quadrics at points: ``E(x) = x^T A x + 2 b^T x + c``.

    Reference for the tests only: the job does not call it.

    Parameters
    ----------
    q : numpy.ndarray, shape (n, 10) or (10,)
    points : numpy.ndarray, shape (n, 3) or (3,)
        Relative to the same reference point as ``q``.

    Returns
    -------
    numpy.ndarray, shape (n,) (or a scalar)
    """
    q = np.asarray(q, np.float64)
    x, y, z = np.moveaxis(np.asarray(points, np.float64), -1, 0)
    return (
        q[..., 0] * x * x + 2 * q[..., 1] * x * y + 2 * q[..., 2] * x * z + 2 * q[..., 3] * x
        + q[..., 4] * y * y + 2 * q[..., 5] * y * z + 2 * q[..., 6] * y
        + q[..., 7] * z * z + 2 * q[..., 8] * z + q[..., 9]
    )


# --------------------------------------------------------------------------- cells


@njit(cache=True, nogil=True, inline="always")
def _axis_cell(v, o, inv, n):
    f = np.floor((v - o) * inv)
    if not f >= 0.0:  # also catches NaN
        return 0
    if f >= n - 1:
        return n - 1
    return int(f)


@njit(cache=True, nogil=True, inline="always")
def _cell_key(x, y, z, origin, inv_step, dims):
    i = _axis_cell(x, origin[0], inv_step[0], dims[0])
    j = _axis_cell(y, origin[1], inv_step[1], dims[1])
    k = _axis_cell(z, origin[2], inv_step[2], dims[2])
    return np.uint64(i) + np.uint64(dims[0]) * (np.uint64(j) + np.uint64(dims[1]) * np.uint64(k))


@njit(cache=True, nogil=True, inline="always")
def _key3(x, y, z, ox, oy, oz, ix, iy, iz, nx, ny, nz):
    """:func:`_cell_key` with the grid as scalars."""
    i = _axis_cell(x, ox, ix, nx)
    j = _axis_cell(y, oy, iy, ny)
    k = _axis_cell(z, oz, iz, nz)
    return np.uint64(i) + np.uint64(nx) * (np.uint64(j) + np.uint64(ny) * np.uint64(k))


@njit(cache=True, nogil=True)
def cell_ids(points, origin, inv_step, dims):
    """Linear cell key of every point.

    Reference for the tests only: the job does not call it.

    Parameters
    ----------
    points : numpy.ndarray, shape (n, 3)
    origin : numpy.ndarray, shape (3,), float64
    inv_step : numpy.ndarray, shape (3,), float64
        ``1 / step`` per axis (0 on a flat axis).
    dims : numpy.ndarray, shape (3,), int64

    Returns
    -------
    numpy.ndarray, shape (n,), uint64
        ``i + nx * (j + ny * k)`` with ``i, j, k`` clamped to the grid.
    """
    n = points.shape[0]
    out = np.empty(n, np.uint64)
    for t in range(n):
        out[t] = _cell_key(points[t, 0], points[t, 1], points[t, 2], origin, inv_step, dims)
    return out


@njit(cache=True, nogil=True)
def cell_coords(keys, dims):
    """Inverse of the linear cell key: ``(n,) uint64 -> (n, 3) int64`` of ``i, j, k``."""
    n = keys.shape[0]
    out = np.empty((n, 3), np.int64)
    nx = np.uint64(dims[0])
    ny = np.uint64(dims[1])
    for t in range(n):
        key = keys[t]
        out[t, 0] = np.int64(key % nx)
        rest = key // nx
        out[t, 1] = np.int64(rest % ny)
        out[t, 2] = np.int64(rest // ny)
    return out


# --------------------------------------------------------------------------- map side


@njit(cache=True, nogil=True, inline="always")
def _hash(key, shift):
    # Fibonacci hashing: the top bits of the product
    return np.int64((key * _HASH_MUL) >> shift)


@njit(cache=True, nogil=True, inline="always")
def _slot(key, pk0, pk1, pk2, ps0, ps1, ps2, index, hkeys, hmask, hshift, cells, quad, m):
    """Accumulator row of cell ``key`` (inserted, zeroed, if new) and the new row
    count; ``hkeys``/``index`` are an open-addressing hash table of the rows.
    The previous triangle's cells are checked first, as neighbours in a mesh
    share most cells. (A dense table of the grid instead of the hash, as VTK
    has, measured 2-3x slower here even when the branch to it was never taken.)"""
    if key == pk0:
        return ps0, m
    if key == pk1:
        return ps1, m
    if key == pk2:
        return ps2, m
    h = _hash(key, hshift)
    while hkeys[h] != key and hkeys[h] != EMPTY:
        h = (h + 1) & hmask
    if hkeys[h] == key:
        return np.int64(index[h]), m
    hkeys[h] = key
    index[h] = m
    cells[m] = key
    for a in range(10):
        quad[m, a] = 0.0
    return m, m + 1


@njit(cache=True, nogil=True, inline="always")
def _add_quadric(quad, s, q, f):
    """``quad[s] += f * q`` for a 10-tuple ``q`` (written out: kept in registers)."""
    quad[s, 0] += f * q[0]
    quad[s, 1] += f * q[1]
    quad[s, 2] += f * q[2]
    quad[s, 3] += f * q[3]
    quad[s, 4] += f * q[4]
    quad[s, 5] += f * q[5]
    quad[s, 6] += f * q[6]
    quad[s, 7] += f * q[7]
    quad[s, 8] += f * q[8]
    quad[s, 9] += f * q[9]


@njit(cache=True, nogil=True, inline="always")
def _log2(cap):
    bits = 0
    while (1 << bits) < cap:
        bits += 1
    return bits


@njit(cache=True, nogil=True)
def cluster_into(tris, start, ref, origin, inv_step, dims, hkeys, index, cells, quad, m,
                 tkeys, triples, k):
    """Map kernel: add triangles to a cell accumulator until it is full.

    For every triangle ``tris[start:]`` with finite corners: its plane quadric
    is added to the cell of each of its three corners (twice to a cell holding
    two corners, as VTK does); if the three cells are distinct the triangle's
    cell triple is kept, rotated cyclically so that its smallest cell comes
    first (the orientation is kept), once per set of three cells (the first
    occurrence wins). The accumulator lives across calls (a whole map task);
    :class:`CellAccumulator` owns, grows and empties it.

    Parameters
    ----------
    tris : numpy.ndarray, shape (n, 9), float32 or float64
    start : int
        First triangle to add.
    ref : numpy.ndarray, shape (3,), float64
        Reference point of the quadrics.
    origin, inv_step : numpy.ndarray, shape (3,), float64
    dims : numpy.ndarray, shape (3,), int64
    hkeys : numpy.ndarray, shape (cap,), uint64
        Cell hash table (``cap`` a power of two, ``EMPTY`` slots).
    index : numpy.ndarray, shape (cap,), int32
        The row of each ``hkeys`` slot.
    cells : numpy.ndarray, shape (c,), uint64
    quad : numpy.ndarray, shape (c, 10), float64
        Rows ``[0, m)``: occupied cells (first appearance order) and their
        summed quadrics.
    m : int
    tkeys : numpy.ndarray, shape (tcap, 3), uint64
        Triple hash table (``tcap`` a power of two), canonical
        ``(c0, min(c1, c2), max(c1, c2))``, ``EMPTY`` slots.
    triples : numpy.ndarray, shape (kc, 3), uint64
        Rows ``[0, k)``: the kept cell triples ``(c0, c1, c2)``, ``c0`` smallest.
    k : int

    Returns
    -------
    stop : int
        The next triangle to add: ``n`` when all were added, less when a table
        filled up (grow or empty it, then call again from ``stop``).
    m, k : int
        New row counts.
    skipped : int
        Triangles skipped for a non-finite coordinate.
    """
    n = tris.shape[0]
    hmask = hkeys.shape[0] - 1
    hshift = np.uint64(64 - _log2(hkeys.shape[0]))
    ccap = min(cells.shape[0], hkeys.shape[0] * 3 // 4)
    tmask = tkeys.shape[0] - 1
    tshift = np.uint64(64 - _log2(tkeys.shape[0]))
    kcap = min(triples.shape[0], tkeys.shape[0] * 3 // 4)
    # the grid and the reference point as scalars: the stores into the tables
    # below could alias argument arrays, which would make them reloaded
    ox, oy, oz = origin[0], origin[1], origin[2]
    ix, iy, iz = inv_step[0], inv_step[1], inv_step[2]
    nx, ny, nz = dims[0], dims[1], dims[2]
    rx, ry, rz = ref[0], ref[1], ref[2]
    pk0 = pk1 = pk2 = EMPTY  # cells of the previous triangle and their rows
    ps0 = ps1 = ps2 = 0
    skipped = 0
    for t in range(start, n):
        if m + 3 > ccap or k + 1 > kcap:
            return t, m, k, skipped
        x0 = np.float64(tris[t, 0])
        y0 = np.float64(tris[t, 1])
        z0 = np.float64(tris[t, 2])
        x1 = np.float64(tris[t, 3])
        y1 = np.float64(tris[t, 4])
        z1 = np.float64(tris[t, 5])
        x2 = np.float64(tris[t, 6])
        y2 = np.float64(tris[t, 7])
        z2 = np.float64(tris[t, 8])
        # a NaN or infinity anywhere makes the sum non-finite (9 float32 cannot overflow it)
        if not np.isfinite(x0 + y0 + z0 + x1 + y1 + z1 + x2 + y2 + z2):
            skipped += 1
            continue
        c0 = _key3(x0, y0, z0, ox, oy, oz, ix, iy, iz, nx, ny, nz)
        c1 = _key3(x1, y1, z1, ox, oy, oz, ix, iy, iz, nx, ny, nz)
        c2 = _key3(x2, y2, z2, ox, oy, oz, ix, iy, iz, nx, ny, nz)
        q = _plane_coeffs(x0 - rx, y0 - ry, z0 - rz, x1 - rx, y1 - ry, z1 - rz,
                          x2 - rx, y2 - ry, z2 - rz)
        s0, m = _slot(c0, pk0, pk1, pk2, ps0, ps1, ps2, index, hkeys, hmask, hshift,
                      cells, quad, m)
        if c1 == c0 and c2 == c0:  # most triangles lie in one cell
            _add_quadric(quad, s0, q, 3.0)
            pk0, pk1, pk2, ps0, ps1, ps2 = c0, c1, c2, s0, s0, s0
            continue
        s1, m = _slot(c1, pk0, pk1, pk2, ps0, ps1, ps2, index, hkeys, hmask, hshift,
                      cells, quad, m)
        s2, m = _slot(c2, pk0, pk1, pk2, ps0, ps1, ps2, index, hkeys, hmask, hshift,
                      cells, quad, m)
        _add_quadric(quad, s0, q, 1.0)
        _add_quadric(quad, s1, q, 1.0)
        _add_quadric(quad, s2, q, 1.0)
        pk0, pk1, pk2, ps0, ps1, ps2 = c0, c1, c2, s0, s1, s2
        if c0 != c1 and c0 != c2 and c1 != c2:
            # rotate so that the smallest cell is first (keeps orientation)
            if c0 < c1 and c0 < c2:
                a0, a1, a2 = c0, c1, c2
            elif c1 < c2:
                a0, a1, a2 = c1, c2, c0
            else:
                a0, a1, a2 = c2, c0, c1
            lo = min(a1, a2)
            hi = max(a1, a2)
            h = _hash(_triple_hash(a0, lo, hi), tshift)
            while True:
                if tkeys[h, 0] == EMPTY:
                    tkeys[h, 0] = a0
                    tkeys[h, 1] = lo
                    tkeys[h, 2] = hi
                    triples[k, 0] = a0
                    triples[k, 1] = a1
                    triples[k, 2] = a2
                    k += 1
                    break
                if tkeys[h, 0] == a0 and tkeys[h, 1] == lo and tkeys[h, 2] == hi:
                    break
                h = (h + 1) & tmask
    return n, m, k, skipped


@njit(cache=True, nogil=True, inline="always")
def _triple_hash(a0, lo, hi):
    return a0 ^ (lo * np.uint64(0xC2B2AE3D27D4EB4F)) ^ (hi * np.uint64(0x165667B19E3779F9))


@njit(cache=True, nogil=True)
def _rehash_cells(cells, m, cap):
    """A cell hash table of ``cap`` slots (a power of two) holding rows ``[0, m)``."""
    hkeys = np.full(cap, EMPTY, np.uint64)
    index = np.empty(cap, np.int32)
    shift = np.uint64(64 - _log2(cap))
    for r in range(m):
        h = _hash(cells[r], shift)
        while hkeys[h] != EMPTY:
            h = (h + 1) & (cap - 1)
        hkeys[h] = cells[r]
        index[h] = r
    return hkeys, index


@njit(cache=True, nogil=True)
def _rehash_triples(triples, k, cap):
    """A triple hash table of ``cap`` slots (a power of two) holding rows ``[0, k)``."""
    tkeys = np.full((cap, 3), EMPTY, np.uint64)
    shift = np.uint64(64 - _log2(cap))
    for r in range(k):
        a0 = triples[r, 0]
        lo = min(triples[r, 1], triples[r, 2])
        hi = max(triples[r, 1], triples[r, 2])
        h = _hash(_triple_hash(a0, lo, hi), shift)
        while tkeys[h, 0] != EMPTY:
            h = (h + 1) & (cap - 1)
        tkeys[h, 0] = a0
        tkeys[h, 1] = lo
        tkeys[h, 2] = hi
    return tkeys


#: Bytes per accumulator row: the cell key, 10 float64 and 2 hash slots (12 bytes each).
_CELL_ROW = 112
#: Bytes per kept triple: the row and 2 hash slots (24 bytes each).
_TRIPLE_ROW = 72


class CellAccumulator:
    """The quadric sums and distinct cell triples of a stream of triangles, in
    bounded memory: what one map task combines before it emits anything.

    The tables start small and double as cells and triples appear, up to an
    eighth of ``memory`` each; when one is full at that size, :meth:`add` hands
    out what the accumulator holds and starts again empty (the combine and the
    reduce sum and deduplicate across such flushes).

    Parameters
    ----------
    ref, origin, inv_step : numpy.ndarray, shape (3,), float64
    dims : numpy.ndarray, shape (3,), int64
    memory : int
        Memory budget of the caller in bytes.
    """

    def __init__(self, ref, origin, inv_step, dims, memory: int = 512 << 20):
        self.ref, self.origin, self.inv_step, self.dims = ref, origin, inv_step, dims
        self.max_cells = max(64, memory // 8 // _CELL_ROW)
        self.max_triples = max(64, memory // 8 // _TRIPLE_ROW)
        self.skipped = 0
        self._reset(min(1 << 12, self.max_cells), min(1 << 12, self.max_triples))

    def _reset(self, ccap: int, tcap: int) -> None:
        self.cells = np.empty(ccap, np.uint64)
        self.quad = np.empty((ccap, 10), np.float64)
        self.hkeys, self.index = _rehash_cells(self.cells, 0, _pow2(ccap * 4 // 3 + 1))
        self.triples = np.empty((tcap, 3), np.uint64)
        self.tkeys = np.full((_pow2(tcap * 4 // 3 + 1), 3), EMPTY, np.uint64)
        self.m = self.k = 0

    def add(self, tris: np.ndarray) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Add ``(n, 9)`` triangles; yields ``(cells, quadrics, triples)`` (as
        :meth:`take`) whenever the accumulator is full."""
        start = 0
        while start < len(tris):
            start, self.m, self.k, skipped = cluster_into(
                tris, start, self.ref, self.origin, self.inv_step, self.dims, self.hkeys,
                self.index, self.cells, self.quad, self.m, self.tkeys, self.triples, self.k)
            self.skipped += skipped
            if start < len(tris) and not self._grow():
                yield self.take()

    def _grow(self) -> bool:
        """Double whichever table is full, if the budget allows."""
        grew = False
        if self.m + 3 > min(len(self.cells), len(self.hkeys) * 3 // 4) and \
                len(self.cells) < self.max_cells:
            c = min(2 * len(self.cells), self.max_cells)
            self.cells = _extend(self.cells, c, self.m)
            self.quad = _extend(self.quad, c, self.m)
            self.hkeys, self.index = _rehash_cells(self.cells, self.m, _pow2(c * 4 // 3 + 1))
            grew = True
        if self.k + 1 > min(len(self.triples), len(self.tkeys) * 3 // 4) and \
                len(self.triples) < self.max_triples:
            c = min(2 * len(self.triples), self.max_triples)
            self.triples = _extend(self.triples, c, self.k)
            self.tkeys = _rehash_triples(self.triples, self.k, _pow2(c * 4 // 3 + 1))
            grew = True
        return grew

    def take(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What the accumulator holds, and empty it.

        Returns
        -------
        cells : numpy.ndarray, shape (m,), uint64
            Occupied cells, in order of first appearance.
        quadrics : numpy.ndarray, shape (m, 10), float64
            Summed quadric of each cell, about ``ref``.
        triples : numpy.ndarray, shape (k, 3), uint64
            Cell triangles ``(c0, c1, c2)`` with ``c0 < c1`` and ``c0 < c2``.
        """
        out = self.cells[:self.m].copy(), self.quad[:self.m].copy(), self.triples[:self.k].copy()
        self._reset(len(self.cells), len(self.triples))
        return out


def _pow2(n: int) -> int:
    return 1 << max(4, (int(n) - 1).bit_length())


def _extend(a: np.ndarray, rows: int, used: int) -> np.ndarray:
    out = np.empty((rows,) + a.shape[1:], a.dtype)
    out[:used] = a[:used]
    return out


def cluster_triangles(tris, ref, origin, inv_step, dims):
    """Quadrics summed per cell and the distinct cell triangles of one batch of
    triangles (:class:`CellAccumulator` over ``tris`` alone, unbounded).

    Parameters
    ----------
    tris : numpy.ndarray, shape (n, 9), float32 or float64
    ref : numpy.ndarray, shape (3,), float64
    origin, inv_step : numpy.ndarray, shape (3,), float64
    dims : numpy.ndarray, shape (3,), int64

    Returns
    -------
    cells, quadrics, triples
        As :meth:`CellAccumulator.take`.
    skipped : int
        Triangles skipped for a non-finite coordinate.
    """
    acc = CellAccumulator(ref, origin, inv_step, dims)
    acc.max_cells = acc.max_triples = 3 * len(tris) + 64  # never full
    flushed = list(acc.add(tris))
    assert not flushed
    cells, quads, triples = acc.take()
    return cells, quads, triples, acc.skipped


# --------------------------------------------------------------------------- combine / reduce side


def sum_quadrics(sorted_keys: np.ndarray, quadrics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sum quadrics per cell.

    Reference for the tests only: the job does not call it.

    Parameters
    ----------
    sorted_keys : numpy.ndarray, shape (n,), uint64
        Cell keys in ascending order.
    quadrics : numpy.ndarray, shape (n, 10), float64

    Returns
    -------
    cells : numpy.ndarray, shape (m,), uint64
        The distinct keys.
    sums : numpy.ndarray, shape (m, 10), float64
    """
    n = len(sorted_keys)
    if n == 0:
        return sorted_keys[:0].copy(), np.zeros((0, 10), np.float64)
    starts = np.concatenate(
        [np.zeros(1, np.int64), np.flatnonzero(sorted_keys[1:] != sorted_keys[:-1]) + 1]
    )
    return sorted_keys[starts], np.add.reduceat(np.asarray(quadrics, np.float64), starts, axis=0)


def unique_triples(triples: np.ndarray) -> np.ndarray:
    """Indices of the first occurrence of each cell triangle, in canonical order.

    Reference for the tests only: the job does not call it.

    Two triples are the same triangle when they hold the same three cells (in
    either orientation); the first one in input order is kept, so the
    orientation of the first occurrence wins.

    Parameters
    ----------
    triples : numpy.ndarray, shape (n, 3), uint64
        Rotated so that column 0 holds the smallest cell.

    Returns
    -------
    numpy.ndarray, shape (k,), int64
        Indices into ``triples`` sorted by ``(c0, min(c1, c2), max(c1, c2))``.
    """
    if len(triples) == 0:
        return np.empty(0, np.int64)
    lo = np.minimum(triples[:, 1], triples[:, 2])
    hi = np.maximum(triples[:, 1], triples[:, 2])
    order = np.lexsort((hi, lo, triples[:, 0]))  # stable: ties keep input order
    a, b, c = triples[order, 0], lo[order], hi[order]
    first = np.ones(len(order), bool)
    first[1:] = (a[1:] != a[:-1]) | (b[1:] != b[:-1]) | (c[1:] != c[:-1])
    return order[first]


@njit(cache=True, nogil=True, inline="always")
def _triple_less(a0, a1, b0, b1, ia, ib):
    """Order of (lo, hi, index) triples."""
    if a0 != b0:
        return a0 < b0
    if a1 != b1:
        return a1 < b1
    return ia < ib


@njit(cache=True, nogil=True)
def merge_sorted_records(keys, quadrics, cellbits, is_triple):
    """Combine/reduce kernel: sum quadrics per cell and deduplicate cell triangles.

    One pass over a key-sorted batch of mixed records: quadric records of one
    key are summed; triangle records (their three cells in ``cellbits``, the
    first being the key) are kept once per set of three cells, the first in
    batch order winning (so its orientation is kept).

    Parameters
    ----------
    keys : numpy.ndarray, shape (n,), uint64
        Ascending.
    quadrics : numpy.ndarray, shape (n, q), float32 or float64
        The quadric of each quadric record (ignored for triangle records), any
        number ``q`` of coefficients; sums are taken in float64.
    cellbits : numpy.ndarray, shape (n, 3), uint64
        The cells of each triangle record (ignored for quadric records).
    is_triple : numpy.ndarray, shape (n,), bool

    Returns
    -------
    cells : numpy.ndarray, shape (m,), uint64
    sums : numpy.ndarray, shape (m, q), float64
    triples : numpy.ndarray, shape (k, 3), uint64
        Sorted by ``(c0, min(c1, c2), max(c1, c2))``.
    """
    n = keys.shape[0]
    nq = quadrics.shape[1]
    cells = np.empty(n, np.uint64)
    sums = np.empty((n, nq), np.float64)
    triples = np.empty((n, 3), np.uint64)
    m = 0
    k = 0
    glo = np.empty(n, np.uint64)
    ghi = np.empty(n, np.uint64)
    gidx = np.empty(n, np.int64)
    i = 0
    while i < n:
        key = keys[i]
        j = i
        g = 0
        have_q = False
        while j < n and keys[j] == key:
            if is_triple[j]:
                a1 = cellbits[j, 1]
                a2 = cellbits[j, 2]
                glo[g] = min(a1, a2)
                ghi[g] = max(a1, a2)
                gidx[g] = j
                g += 1
            else:
                if not have_q:
                    cells[m] = key
                    for a in range(nq):
                        sums[m, a] = 0.0
                    have_q = True
                for a in range(nq):
                    sums[m, a] += quadrics[j, a]
            j += 1
        if have_q:
            m += 1
        if g > 0:
            # sort the group by (lo, hi, position): insertion sort, or two stable passes
            if g <= 32:
                for u in range(1, g):
                    lo, hi, ix = glo[u], ghi[u], gidx[u]
                    v = u - 1
                    while v >= 0 and _triple_less(lo, hi, glo[v], ghi[v], ix, gidx[v]):
                        glo[v + 1], ghi[v + 1], gidx[v + 1] = glo[v], ghi[v], gidx[v]
                        v -= 1
                    glo[v + 1], ghi[v + 1], gidx[v + 1] = lo, hi, ix
            else:
                o = np.argsort(ghi[:g], kind="mergesort")
                o = o[np.argsort(glo[:g][o], kind="mergesort")]
                glo[:g] = glo[:g][o].copy()
                ghi[:g] = ghi[:g][o].copy()
                gidx[:g] = gidx[:g][o].copy()
            for u in range(g):
                if u > 0 and glo[u] == glo[u - 1] and ghi[u] == ghi[u - 1]:
                    continue
                r = gidx[u]
                triples[k, 0] = key
                triples[k, 1] = cellbits[r, 1]
                triples[k, 2] = cellbits[r, 2]
                k += 1
        i = j
    return cells[:m].copy(), sums[:m].copy(), triples[:k].copy()


@njit(cache=True, nogil=True)
def referenced_mask(keys, is_vertex):
    """For a key-sorted batch, whether each vertex record's key also has a
    non-vertex record (a triangle or a reference): ``(n,) bool``."""
    n = keys.shape[0]
    out = np.zeros(n, np.bool_)
    i = 0
    while i < n:
        j = i
        ref = False
        while j < n and keys[j] == keys[i]:
            if not is_vertex[j]:
                ref = True
            j += 1
        if ref:
            for r in range(i, j):
                if is_vertex[r]:
                    out[r] = True
        i = j
    return out


@njit(cache=True, nogil=True, inline="always")
def _jacobi3(A, V, w):
    """Eigen-decomposition of the symmetric 3x3 ``A`` (destroyed) by cyclic Jacobi:
    ``A = V diag(w) V^T``."""
    for i in range(3):
        for j in range(3):
            V[i, j] = 1.0 if i == j else 0.0
    for _sweep in range(32):
        off = A[0, 1] * A[0, 1] + A[0, 2] * A[0, 2] + A[1, 2] * A[1, 2]
        diag = A[0, 0] * A[0, 0] + A[1, 1] * A[1, 1] + A[2, 2] * A[2, 2]
        if off <= 1e-32 * diag or off == 0.0:
            break
        for p in range(2):
            for r in range(p + 1, 3):
                apq = A[p, r]
                if apq == 0.0:
                    continue
                theta = (A[r, r] - A[p, p]) / (2.0 * apq)
                t = 1.0 / (abs(theta) + np.sqrt(theta * theta + 1.0))
                if theta < 0.0:
                    t = -t
                cs = 1.0 / np.sqrt(t * t + 1.0)
                sn = t * cs
                for k in range(3):  # A <- A J
                    akp = A[k, p]
                    akq = A[k, r]
                    A[k, p] = cs * akp - sn * akq
                    A[k, r] = sn * akp + cs * akq
                for k in range(3):  # A <- J^T A
                    apk = A[p, k]
                    aqk = A[r, k]
                    A[p, k] = cs * apk - sn * aqk
                    A[r, k] = sn * apk + cs * aqk
                for k in range(3):
                    vkp = V[k, p]
                    vkq = V[k, r]
                    V[k, p] = cs * vkp - sn * vkq
                    V[k, r] = sn * vkp + cs * vkq
    for i in range(3):
        w[i] = A[i, i]


@njit(cache=True, nogil=True, inline="always")
def _energy(A, r, d0, d1, d2):
    """``d^T A d - 2 r^T d`` (the error relative to the cell centre, up to a constant)."""
    ad0 = A[0, 0] * d0 + A[0, 1] * d1 + A[0, 2] * d2
    ad1 = A[1, 0] * d0 + A[1, 1] * d1 + A[1, 2] * d2
    ad2 = A[2, 0] * d0 + A[2, 1] * d1 + A[2, 2] * d2
    return d0 * ad0 + d1 * ad1 + d2 * ad2 - 2.0 * (r[0] * d0 + r[1] * d1 + r[2] * d2)


@njit(cache=True, nogil=True)
def _solve_cell(q, centre, half, threshold, out, A, W, V, w, r, d):
    """Representative vertex of one cell, offset from ``centre``, into ``out``."""
    A[0, 0] = q[0]
    A[0, 1] = q[1]
    A[0, 2] = q[2]
    A[1, 1] = q[4]
    A[1, 2] = q[5]
    A[2, 2] = q[7]
    A[1, 0] = q[1]
    A[2, 0] = q[2]
    A[2, 1] = q[5]
    # r = -(A m + b): the right-hand side about the centre
    for i in range(3):
        r[i] = -(A[i, 0] * centre[0] + A[i, 1] * centre[1] + A[i, 2] * centre[2])
    r[0] -= q[3]
    r[1] -= q[6]
    r[2] -= q[8]
    for i in range(3):
        for j in range(3):
            W[i, j] = A[i, j]
    _jacobi3(W, V, w)
    wmax = max(abs(w[0]), abs(w[1]), abs(w[2]))
    cut = threshold * wmax
    # d = V diag(1/w) V^T r, small singular values dropped
    for i in range(3):
        d[i] = 0.0
    if wmax > 0.0:
        for k in range(3):
            if abs(w[k]) > cut:
                proj = (V[0, k] * r[0] + V[1, k] * r[1] + V[2, k] * r[2]) / w[k]
                for i in range(3):
                    d[i] += proj * V[i, k]
    tol = 1e-9
    inside = True
    for i in range(3):
        if abs(d[i]) > half[i] * (1.0 + tol):
            inside = False
    if inside:
        for i in range(3):
            out[i] = min(max(d[i], -half[i]), half[i])
        return
    # Box-constrained minimum: faces (2-D pseudo-inverse solves) and edges (1-D, clamped).
    best = np.inf
    best_n = np.inf
    # Energies within ``etol`` count as equal (well above the float32 rounding of the
    # shuffled quadrics); among them the candidate nearest the centre wins, so a flat
    # or creased cell gets the minimiser nearest its centre.
    hh = half[0] * half[0] + half[1] * half[1] + half[2] * half[2]
    etol = 1e-5 * (wmax * hh + np.sqrt(hh) * np.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2]))
    for fi in range(3):
        j = (fi + 1) % 3
        k = (fi + 2) % 3
        for sgn in (-1.0, 1.0):
            v = sgn * half[fi]
            # minimise over (dj, dk) with di = v
            a = A[j, j]
            b = A[j, k]
            c = A[k, k]
            gj = r[j] - A[j, fi] * v
            gk = r[k] - A[k, fi] * v
            # eigen of [[a, b], [b, c]]
            tr = 0.5 * (a + c)
            det = np.sqrt(0.25 * (a - c) * (a - c) + b * b)
            l1 = tr + det
            l2 = tr - det
            if det > 0.0:
                if abs(a - l1) >= abs(c - l1):
                    e1x = b
                    e1y = l1 - a
                else:
                    e1x = l1 - c
                    e1y = b
                nrm = np.sqrt(e1x * e1x + e1y * e1y)
                e1x /= nrm
                e1y /= nrm
            else:
                e1x = 1.0
                e1y = 0.0
            e2x = -e1y
            e2y = e1x
            dj = 0.0
            dk = 0.0
            if abs(l1) > cut and wmax > 0.0:
                p = (e1x * gj + e1y * gk) / l1
                dj += p * e1x
                dk += p * e1y
            if abs(l2) > cut and wmax > 0.0:
                p = (e2x * gj + e2y * gk) / l2
                dj += p * e2x
                dk += p * e2y
            if abs(dj) <= half[j] * (1.0 + tol) and abs(dk) <= half[k] * (1.0 + tol):
                dj = min(max(dj, -half[j]), half[j])
                dk = min(max(dk, -half[k]), half[k])
                d[fi] = v
                d[j] = dj
                d[k] = dk
                e = _energy(A, r, d[0], d[1], d[2])
                nn = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
                if e < best - etol or (e <= best + etol and nn < best_n):
                    best = min(e, best)
                    best_n = nn
                    out[0] = d[0]
                    out[1] = d[1]
                    out[2] = d[2]
    for fk in range(3):  # the free axis of the edge
        i = (fk + 1) % 3
        j = (fk + 2) % 3
        for si in (-1.0, 1.0):
            for sj in (-1.0, 1.0):
                vi = si * half[i]
                vj = sj * half[j]
                a = A[fk, fk]
                g = r[fk] - A[fk, i] * vi - A[fk, j] * vj
                dk = g / a if (a > cut and wmax > 0.0) else 0.0
                dk = min(max(dk, -half[fk]), half[fk])
                d[i] = vi
                d[j] = vj
                d[fk] = dk
                e = _energy(A, r, d[0], d[1], d[2])
                nn = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
                if e < best - etol or (e <= best + etol and nn < best_n):
                    best = min(e, best)
                    best_n = nn
                    out[0] = d[0]
                    out[1] = d[1]
                    out[2] = d[2]


@njit(cache=True, nogil=True)
def solve_vertices(cells, quadrics, ref, origin, step, dims, threshold=SV_THRESHOLD):
    """Representative vertex of every cell.

    Reference for the tests only: the job does not call it.

    Parameters
    ----------
    cells : numpy.ndarray, shape (m,), uint64
        Cell keys.
    quadrics : numpy.ndarray, shape (m, 10), float64
        Summed quadric of each cell, about ``ref``.
    ref, origin, step : numpy.ndarray, shape (3,), float64
        Quadric reference point, grid origin and cell size (0 on a flat axis).
    dims : numpy.ndarray, shape (3,), int64
    threshold : float
        Singular values below ``threshold`` times the largest are dropped.

    Returns
    -------
    numpy.ndarray, shape (m, 3), float64
        Vertices in world coordinates, each inside its cell's closed box.
    """
    m = cells.shape[0]
    ijk = cell_coords(cells, dims)
    out = np.empty((m, 3), np.float64)
    A = np.empty((3, 3))
    W = np.empty((3, 3))
    V = np.empty((3, 3))
    w = np.empty(3)
    r = np.empty(3)
    d = np.empty(3)
    off = np.empty(3)
    centre = np.empty(3)
    half = np.empty(3)
    for t in range(m):
        for a in range(3):
            lo = origin[a] + ijk[t, a] * step[a]
            centre[a] = lo + 0.5 * step[a] - ref[a]
            half[a] = 0.5 * step[a]
        _solve_cell(quadrics[t], centre, half, threshold, off, A, W, V, w, r, d)
        for a in range(3):
            out[t, a] = centre[a] + off[a] + ref[a]
    return out


# --------------------------------------------------------------------------- cell-local quadrics


@njit(cache=True, nogil=True)
def localize_quadrics(cells, quadrics, ref, origin, step, dims):
    """Express each cell's quadric about its cell centre, dropping the constant.

    About the centre ``m`` (``t = m - ref``), ``A`` is unchanged and ``b``
    becomes ``A t + b``; the constant term does not move the minimiser. The
    coefficients are then small numbers of the cell's own scale, which is what
    lets the shuffle carry them as float32 (:data:`LOCAL_COEFFS` of them).

    Parameters
    ----------
    cells : numpy.ndarray, shape (m,), uint64
    quadrics : numpy.ndarray, shape (m, 10), float64
        About ``ref``.
    ref, origin, step : numpy.ndarray, shape (3,), float64
    dims : numpy.ndarray, shape (3,), int64

    Returns
    -------
    numpy.ndarray, shape (m, 9), float64
        ``a00 a01 a02 b0 a11 a12 b1 a22 b2`` about each cell's centre.
    """
    m = cells.shape[0]
    ijk = cell_coords(cells, dims)
    out = np.empty((m, 9), np.float64)
    for i in range(m):
        q = quadrics[i]
        t0 = origin[0] + (ijk[i, 0] + 0.5) * step[0] - ref[0]
        t1 = origin[1] + (ijk[i, 1] + 0.5) * step[1] - ref[1]
        t2 = origin[2] + (ijk[i, 2] + 0.5) * step[2] - ref[2]
        out[i, 0] = q[0]
        out[i, 1] = q[1]
        out[i, 2] = q[2]
        out[i, 3] = q[0] * t0 + q[1] * t1 + q[2] * t2 + q[3]
        out[i, 4] = q[4]
        out[i, 5] = q[5]
        out[i, 6] = q[1] * t0 + q[4] * t1 + q[5] * t2 + q[6]
        out[i, 7] = q[7]
        out[i, 8] = q[2] * t0 + q[5] * t1 + q[7] * t2 + q[8]
    return out


LOCAL_COEFFS = 9


@njit(cache=True, nogil=True)
def solve_local_vertices(cells, local, origin, step, dims, threshold=SV_THRESHOLD):
    """Representative vertex of every cell from quadrics about the cell centres.

    Same rule as :func:`solve_vertices`.

    Parameters
    ----------
    cells : numpy.ndarray, shape (m,), uint64
    local : numpy.ndarray, shape (m, 9)
        Summed quadrics from :func:`localize_quadrics` (float32 or float64).
    origin, step : numpy.ndarray, shape (3,), float64
    dims : numpy.ndarray, shape (3,), int64
    threshold : float

    Returns
    -------
    numpy.ndarray, shape (m, 3), float64
    """
    m = cells.shape[0]
    ijk = cell_coords(cells, dims)
    out = np.empty((m, 3), np.float64)
    A = np.empty((3, 3))
    W = np.empty((3, 3))
    V = np.empty((3, 3))
    w = np.empty(3)
    r = np.empty(3)
    d = np.empty(3)
    off = np.empty(3)
    zero = np.zeros(3)
    half = np.empty(3)
    q = np.empty(10, np.float64)
    for t in range(m):
        for a in range(9):
            q[a] = local[t, a]
        q[9] = 0.0
        for a in range(3):
            half[a] = 0.5 * step[a]
        _solve_cell(q, zero, half, threshold, off, A, W, V, w, r, d)
        for a in range(3):
            out[t, a] = origin[a] + (ijk[t, a] + 0.5) * step[a] + off[a]
    return out
