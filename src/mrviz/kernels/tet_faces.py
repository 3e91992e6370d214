"""Cell faces to volume fragments (numba, single-threaded).

A face is a triangle of point indices with the two cells it separates:
``cells[f] = (plus, minus)``, the cell on the side its normal
``(b - a) x (c - a)`` points to and the one on the other side (``-1`` for
none). Every face is given once (an interior face is shared by two cells), so
every crossing of a ray with a face is one fragment. A fragment carries the
eye-space depth, the scalar interpolated perspective-correctly (exact for a
linear field) and the cell *behind* the face, the one the ray enters: the
cell on the side away from the eye.

The rasterisation shares :mod:`mrviz.kernels.edges` with
:mod:`mrviz.kernels.raster` (clipping, fixed-point snapping, top-left fill
rule, exact spans), so the faces of a cell
tile its projection without gaps or double hits and a ray through the
interior of a convex cell meets its boundary in exactly two fragments.

:func:`voxel_faces` builds the faces of the voxels of a grid slab (each
square split into two triangles) for the "voxels as faces" method.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mrviz.kernels import edges as E
from mrviz.kernels.edges import SUB

NATTR = 7  # clip x, y, z, w, eye depth, (unused), scalar

#: Value of one volume fragment.
FACE_FRAG_DTYPE = np.dtype([("depth", "<f4"), ("scalar", "<f4"), ("cell", "<i4")])
#: Cell ids beyond int32 are stored as this (any id >= 0 means "inside a cell",
#: which is all the integration needs).
CELL_SAT = (1 << 31) - 1


@njit(cache=True, nogil=True, _nrt=False)
def _fill(sx, sy, att, win, keys, dep, sca, cel, n, tile, ntx, width, cell, band, period, phase):
    """Rasterise one snapped triangle (``att`` rows ``[1/w, d/w, s/w]``) along
    exact spans (:func:`mrviz.kernels.edges.triangle_setup`); only the rows
    ``y`` with ``(y // band) % period == phase``. A call, not inlined, and
    without reference counting (an inlined helper taking arrays costs an
    atomic incref/decref pair per array and call)."""
    (area, xlo, xhi, ylo, yhi, c0, c1, c2, ex0, ex1, ex2, ey0, ey1, ey2,
     b0, b1, b2) = E.triangle_setup(sx[0], sy[0], sx[1], sy[1], sx[2], sy[2],
                                    win[0], win[1], win[2], win[3])
    if area == 0 or xlo > xhi or ylo > yhi:
        return n
    i1, i2 = (1, 2) if area > 0 else (2, 1)
    inv_area = 1.0 / float(abs(area))
    q0, q1, q2 = att[0, 0], att[i1, 0], att[i2, 0]
    d0, d1, d2 = att[0, 1], att[i1, 1], att[i2, 1]
    s0, s1, s2 = att[0, 2], att[i1, 2], att[i2, 2]
    v0, v1, v2 = E.inv_step(ex0), E.inv_step(ex1), E.inv_step(ex2)
    nx = xhi - xlo + 1
    wx0 = win[0]
    ww = win[2] - win[0]
    for y in range(ylo, yhi + 1):
        if period > 1 and (y // band) % period != phase:
            c0 += ey0
            c1 += ey1
            c2 += ey2
            continue
        a, b = E.row_span(c0, c1, c2, ex0, ex1, ex2, v0, v1, v2, nx)
        if a < b:
            # keys of the span's first sample, then stepped (no division per sample)
            x = xlo + a
            if tile > 0:
                ty = y // tile
                tx = x // tile
                lx = x - tx * tile
                k = ((ty * ntx + tx) * tile + (y - ty * tile)) * tile + lx
                jump = tile * tile - tile  # from a tile row's end to the next tile's row start
            elif tile == 0:
                lx = 0
                k = y * width + x
                jump = 0
            else:  # window-local, row-major
                lx = 0
                k = (y - win[1]) * ww + (x - wx0)
                jump = 0
            for i in range(a, b):
                l0 = (c0 - b0 + i * ex0) * inv_area
                l1 = (c1 - b1 + i * ex1) * inv_area
                l2 = (c2 - b2 + i * ex2) * inv_area
                iq = 1.0 / (l0 * q0 + l1 * q1 + l2 * q2)
                keys[n] = np.uint64(k)
                dep[n] = np.float32((l0 * d0 + l1 * d1 + l2 * d2) * iq)
                sca[n] = np.float32((l0 * s0 + l1 * s1 + l2 * s2) * iq)
                cel[n] = cell
                n += 1
                k += 1
                if tile > 0:
                    lx += 1
                    if lx == tile:
                        lx = 0
                        k += jump
        c0 += ey0
        c1 += ey1
        c2 += ey2
    return n


@njit(cache=True, nogil=True)
def _grow(keys, dep, sca, cel, n, need):
    if n + need <= keys.shape[0]:
        return keys, dep, sca, cel
    cap = max(2 * keys.shape[0], n + need)
    k2 = np.empty(cap, np.uint64)
    d2 = np.empty(cap, np.float32)
    s2 = np.empty(cap, np.float32)
    c2 = np.empty(cap, np.int32)
    k2[:n] = keys[:n]
    d2[:n] = dep[:n]
    s2[:n] = sca[:n]
    c2[:n] = cel[:n]
    return k2, d2, s2, c2


@njit(cache=True, nogil=True)
def raster_faces(points, pscal, faces, cells, mvp, eye, fwd, ortho, width, height, win, tile,
                 ntx, cap, band=1, period=1, phase=0):
    """Rasterise cell faces into volume fragments.

    Parameters
    ----------
    points : numpy.ndarray, shape (N, 3), float64
        World positions.
    pscal : numpy.ndarray, shape (N,), float64
        Point scalar.
    faces : numpy.ndarray, shape (F, 3), int64
        Point indices.
    cells : numpy.ndarray, shape (F, 2), int64
        ``(plus, minus)`` cells of each face (``-1`` none).
    mvp : numpy.ndarray, shape (4, 4)
    eye, fwd : numpy.ndarray, shape (3,)
        Camera position and unit view direction (depth is along ``fwd``).
    ortho : bool
    width, height : int
        Image size in samples.
    win : numpy.ndarray, shape (4,), int64
        Half-open sample window ``x0, y0, x1, y1``.
    tile, ntx : int
        Key layout: ``tile > 0`` tile-major (tiles of ``tile`` samples a side,
        ``ntx`` a row); ``0`` row-major in the image; ``-1`` row-major in
        the window (``(y - y0) * (x1 - x0) + x - x0``).
    cap : int
        Initial capacity of the output arrays.
    band, period, phase : int
        Only the rows ``y`` with ``(y // band) % period == phase`` (interleaved
        bands: ``period`` tasks share a window evenly wherever the cells are).

    Returns
    -------
    keys (m,) uint64, depth (m,) float32, scalar (m,) float32, cell (m,) int32
        (the cell behind; ids from 2**31 - 1 on saturate),
    edge_on : int
        Faces seen exactly edge-on (no fragments, by design).
    """
    cap = max(cap, 16)
    keys = np.empty(cap, np.uint64)
    dep = np.empty(cap, np.float32)
    sca = np.empty(cap, np.float32)
    cel = np.empty(cap, np.int32)
    n = 0
    edge_on = 0
    g = E.guard_band(width, height)
    poly = np.empty((9, NATTR))
    tmp = np.empty((9, NATTR))
    sx = np.empty(9, np.int64)
    sy = np.empty(9, np.int64)
    att = np.empty((9, 3))
    tsx = np.empty(3, np.int64)
    tsy = np.empty(3, np.int64)
    tat = np.empty((3, 3))
    hw = 0.5 * width * SUB
    hh = 0.5 * height * SUB
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        ex = points[b, 0] - points[a, 0]
        ey = points[b, 1] - points[a, 1]
        ez = points[b, 2] - points[a, 2]
        fx = points[c, 0] - points[a, 0]
        fy = points[c, 1] - points[a, 1]
        fz = points[c, 2] - points[a, 2]
        nx = ey * fz - ez * fy
        ny = ez * fx - ex * fz
        nz = ex * fy - ey * fx
        if ortho:
            side = -(nx * fwd[0] + ny * fwd[1] + nz * fwd[2])
        else:
            side = (nx * (eye[0] - points[a, 0]) + ny * (eye[1] - points[a, 1])
                    + nz * (eye[2] - points[a, 2]))
        if side == 0.0:
            edge_on += 1
            continue
        behind = np.int32(min(cells[f, 1] if side > 0.0 else cells[f, 0], CELL_SAT))
        inside_all = True
        and_code = 31
        for i in range(3):
            p = faces[f, i]
            row = poly[i]
            for r in range(4):
                row[r] = (mvp[r, 0] * points[p, 0] + mvp[r, 1] * points[p, 1]
                          + mvp[r, 2] * points[p, 2] + mvp[r, 3])
            x, y, z, w = row[0], row[1], row[2], row[3]
            code = E.outcode(x, y, z + w, w, g)
            if code != 0:
                inside_all = False
            and_code &= code
            row[4] = ((points[p, 0] - eye[0]) * fwd[0] + (points[p, 1] - eye[1]) * fwd[1]
                      + (points[p, 2] - eye[2]) * fwd[2])
            row[5] = 0.0
            row[6] = pscal[p]
        if and_code != 0:
            continue
        m = 3
        if not inside_all:
            m = E.clip_polygon(poly, m, tmp, g)
            if m < 3:
                continue
        for i in range(m):
            iw = 1.0 / poly[i, 3]
            sx[i] = E.snap_x(poly[i, 0], iw, hw)
            sy[i] = E.snap_y(poly[i, 1], iw, hh)
            att[i, 0] = iw
            att[i, 1] = poly[i, 4] * iw
            att[i, 2] = poly[i, 6] * iw
        for k in range(1, m - 1):
            for j in range(3):
                src = 0 if j == 0 else k + j - 1
                tsx[j] = sx[src]
                tsy[j] = sy[src]
                tat[j, :] = att[src, :]
            bw = max(tsx[0], max(tsx[1], tsx[2])) - min(tsx[0], min(tsx[1], tsx[2]))
            bh = max(tsy[0], max(tsy[1], tsy[2])) - min(tsy[0], min(tsy[1], tsy[2]))
            need = min(bw // SUB + 2, win[2] - win[0]) * min(bh // SUB + 2, win[3] - win[1])
            keys, dep, sca, cel = _grow(keys, dep, sca, cel, n, need)
            n = _fill(tsx, tsy, tat, win, keys, dep, sca, cel, n, tile, ntx, width, behind,
                      band, period, phase)
    return keys[:n], dep[:n], sca[:n], cel[:n], edge_on


@njit(cache=True, nogil=True)
def voxel_faces(nx, ny, nz, k0, k1, plane0, positive):
    """Faces of the voxels of a grid slab, each square split into two triangles.

    The grid has ``nx * ny * nz`` samples (voxel corners); voxel ``(i, j, k)``
    spans samples ``i..i+1, j..j+1, k..k+1`` and has id
    ``(k * (ny - 1) + j) * (nx - 1) + i``. The slab owns the voxel layers
    ``k0 <= k < k1`` (``k1 <= nz - 1``; their x- and y-normal faces) and the
    planes ``k0 <= k < k1`` of z-normal faces (the last slab, ``k1 == nz - 1``,
    also the plane ``nz - 1``), so consecutive slabs give every face exactly
    once. The caller's points must hold sample planes ``k0 .. k1``.

    Parameters
    ----------
    plane0 : int
        First sample plane held by the caller's point array: point index of
        sample ``(i, j, k)`` is ``((k - plane0) * ny + j) * nx + i``.
    positive : numpy.ndarray, shape (3,), bool
        Whether the triangle normal of a face built along index axes (x, y, z)
        points towards ``+index`` in the world (false when the index to world
        map flips handedness).

    Returns
    -------
    faces : numpy.ndarray, shape (F, 3), int64
    cells : numpy.ndarray, shape (F, 2), int64
        ``(plus, minus)`` per face, as :func:`raster_faces` takes them.
    """
    vx, vy = nx - 1, ny - 1
    nlay = max(0, k1 - k0)
    zplanes = nlay + (1 if k1 == nz - 1 else 0)
    nf = 2 * (nlay * (nx * vy + ny * vx) + zplanes * vx * vy)
    faces = np.empty((nf, 3), np.int64)
    cells = np.empty((nf, 2), np.int64)
    f = 0

    def pid(i, j, k):
        return ((k - plane0) * ny + j) * nx + i

    def vid(i, j, k):
        return (k * vy + j) * vx + i

    for k in range(k0, k1):
        for j in range(vy):
            for i in range(nx):  # x-normal faces at plane i
                up = vid(i, j, k) if i < vx else -1
                dn = vid(i - 1, j, k) if i > 0 else -1
                a, b, c, d = pid(i, j, k), pid(i, j + 1, k), pid(i, j + 1, k + 1), pid(i, j, k + 1)
                # (a, b, c): (+y) x (+z) = +x
                plus, minus = (up, dn) if positive[0] else (dn, up)
                faces[f, 0], faces[f, 1], faces[f, 2] = a, b, c
                cells[f, 0], cells[f, 1] = plus, minus
                faces[f + 1, 0], faces[f + 1, 1], faces[f + 1, 2] = a, c, d
                cells[f + 1, 0], cells[f + 1, 1] = plus, minus
                f += 2
        for j in range(ny):  # y-normal faces at plane j
            for i in range(vx):
                up = vid(i, j, k) if j < vy else -1
                dn = vid(i, j - 1, k) if j > 0 else -1
                a, b, c, d = pid(i, j, k), pid(i, j, k + 1), pid(i + 1, j, k + 1), pid(i + 1, j, k)
                # (a, b, c): (+z) x (+x) = +y
                plus, minus = (up, dn) if positive[1] else (dn, up)
                faces[f, 0], faces[f, 1], faces[f, 2] = a, b, c
                cells[f, 0], cells[f, 1] = plus, minus
                faces[f + 1, 0], faces[f + 1, 1], faces[f + 1, 2] = a, c, d
                cells[f + 1, 0], cells[f + 1, 1] = plus, minus
                f += 2
    for k in range(k0, k0 + zplanes):
        for j in range(vy):
            for i in range(vx):
                up = vid(i, j, k) if k < nz - 1 else -1
                dn = vid(i, j, k - 1) if k > 0 else -1
                a, b, c, d = pid(i, j, k), pid(i + 1, j, k), pid(i + 1, j + 1, k), pid(i, j + 1, k)
                # (a, b, c): (+x) x (+y) = +z
                plus, minus = (up, dn) if positive[2] else (dn, up)
                faces[f, 0], faces[f, 1], faces[f, 2] = a, b, c
                cells[f, 0], cells[f, 1] = plus, minus
                faces[f + 1, 0], faces[f + 1, 1], faces[f + 1, 2] = a, c, d
                cells[f + 1, 0], cells[f + 1, 1] = plus, minus
                f += 2
    return faces[:f], cells[:f]
