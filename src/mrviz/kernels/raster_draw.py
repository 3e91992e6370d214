"""The rasteriser's drawing kernels: set-up triangles to samples (numba).

Two kernels, each a loop over sub-batches set up by
:func:`mrviz.kernels.raster_setup.setup_batch`:

* :func:`zbuffer`, the opaque case in the base colour. The ``DRAW`` triangles
  of a sub-batch are drawn by size, each class in its own loop so its branches
  are predictable: a box of one sample (already known to be covered; flat
  shading only) is one depth and one z-test; a triangle up to :data:`BOX_MAX`
  samples a side is drawn in rows of whole 8-lane blocks without branches
  (int32 edges, exact for such triangles; float32 depth; the z-buffer read,
  compared and written back whole, so LLVM vectorises it), with the face's
  colour or, with per-vertex normals, the interpolated intensity. Larger and
  ``GENERAL`` triangles are handed back to the caller for :func:`general`.
  (With a colour table every triangle goes to :func:`general`.)
* :func:`general`: fragments written out (:data:`MODE_EMIT`) instead of
  z-buffered, and the ``GENERAL`` triangles of either mode (clipped against
  the near plane and the guard band, int64 setup). It stops before a triangle
  whose fragments would not fit the output arrays and says where to resume.

Both draw exactly the samples of :func:`mrviz.kernels.edges.triangle_setup`
and give each the depth of :func:`mrviz.kernels.raster_setup.sample_depth`, so
a sample has the same bytes whichever kernel, window or split draws it.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mrviz.kernels import edges as E
from mrviz.kernels import raster_setup as S
from mrviz.kernels.raster_setup import (
    DRAW,
    GENERAL,
    NONFINITE,
    R_BOX,
    R_C,
    R_COL,
    R_D,
    R_EX,
    R_EXT,
    R_EY,
    R_I,
    R_Q,
    R_QP,
    R_REF,
    R_STATE,
    R_X,
    R_Y,
    R_Z,
    ST,
    VCH,
)

MODE_EMIT = 0  # write fragments into flat arrays
MODE_ZBUF = 1  # z-buffer into a dense window buffer

COLOR_BASE = 0  # base colour
COLOR_SCALAR = 1  # per-vertex scalar through the LUT
COLOR_DEPTH = 2  # depth through the LUT

#: Profiling only (benchmarks/profile_raster_phases.py imports a copy of this
#: module with a smaller value): :func:`zbuffer` stops after loading the
#: sub-batch (0), setting it up (1), making the class lists (2); 3 = everything.
#: A compile-time constant: no cost.
PROFILE_PHASE = 3
BOX_MAX = 64  # boxes up to this many samples a side are drawn in rows of 8-lane blocks
SPAN_MIN = 8  # rows at least this wide are walked as exact spans, narrower ones tested
NATTR = 7  # clip x, y, z, w, eye depth, intensity, scalar (clipping)
_ZERO32 = np.float32(0.0)


# --------------------------------------------------------------------------- spans


@njit(cache=True, nogil=True, error_model="numpy", _nrt=False)
def draw_spans(X0, Y0, X1, Y1, X2, Y2, pl, flo, fhi, cflat, flat, smode, b0, b1, b2, lut, smin,
               sinv, mode, win, zb, cb, keys, dep, col, n, tile, ntx, width):
    """Draw one snapped triangle (int64 fixed-point vertices) along exact spans
    with its colour per sample; returns the new fragment count.

    ``pl``: its planes (:func:`planes`); ``flo, fhi``: its float32 depth range;
    ``cflat``: its colour when ``flat``, else the colour is the base colour
    ``b0..b2`` (``smode`` COLOR_BASE) or the table row of the sample's scalar or
    depth, times the interpolated intensity. MODE_ZBUF z-buffers into ``zb, cb``
    (the window ``win``), MODE_EMIT appends to ``keys, dep, col`` from index
    ``n`` (room for every candidate sample must be there). A call, compiled
    without reference counting: with its array arguments it would otherwise
    cost an atomic incref/decref pair per array and triangle.
    """
    (area, xlo, xhi, ylo, yhi, c0, c1, c2, ex0, ex1, ex2, ey0, ey1, ey2,
     _, _, _) = E.triangle_setup(X0, Y0, X1, Y1, X2, Y2, win[0], win[1], win[2], win[3])
    if area == 0 or xlo > xhi or ylo > yhi:
        return n
    xr, yr, pq, pp, pi, ps = pl
    qr, qx, qy = pq
    pr, px, py = pp
    ir, ix, iy = pi
    sr, sx, sy = ps
    qx32 = np.float32(qx)
    px32 = np.float32(px)
    wx0, wy0 = win[0], win[1]
    ww = win[2] - win[0]
    nx = xhi - xlo + 1
    v0, v1, v2 = E.inv_step(ex0), E.inv_step(ex1), E.inv_step(ex2)
    for y in range(ylo, yhi + 1):
        if nx >= SPAN_MIN:
            a, b = E.row_span(c0, c1, c2, ex0, ex1, ex2, v0, v1, v2, nx)
        else:  # test the few samples, stopping at the end of the run
            e0, e1, e2 = c0, c1, c2
            a = 0
            while a < nx and (e0 | e1 | e2) < 0:
                e0 += ex0
                e1 += ex1
                e2 += ex2
                a += 1
            b = a
            while b < nx and (e0 | e1 | e2) >= 0:
                e0 += ex0
                e1 += ex1
                e2 += ex2
                b += 1
        c0 += ey0
        c1 += ey1
        c2 += ey2
        if a >= b:
            continue
        fy = float(y - yr)
        qrow = qr + qy * fy
        q32, p32 = S.row_planes(qr, qy, pr, py, fy)
        irow = ir + iy * fy
        srow = sr + sy * fy
        row = (y - wy0) * ww - wx0
        for x in range(xlo + a, xlo + b):
            fd = S.sample_depth(p32, px32, q32, qx32, np.float32(x - xr), flo, fhi)
            c = cflat
            if not flat:
                fx = float(x - xr)
                iq = 1.0 / (qrow + qx * fx)
                cr, cg, cb_ = b0, b1, b2
                if smode != COLOR_BASE:
                    li = _lut_index((srow + sx * fx) * iq if smode == COLOR_SCALAR
                                    else float(fd), smin, sinv, lut.shape[0])
                    cr, cg, cb_ = float(lut[li, 0]), float(lut[li, 1]), float(lut[li, 2])
                c = S.pack(cr, cg, cb_, (irow + ix * fx) * iq)
            if mode == MODE_ZBUF:
                li = row + x
                z = zb[li]
                if fd < z or (fd == z and c < cb[li]):
                    zb[li] = fd
                    cb[li] = c
            else:
                if tile > 0:
                    tx = x // tile
                    ty = y // tile
                    k = ((ty * ntx + tx) * tile + (y - ty * tile)) * tile + (x - tx * tile)
                else:
                    k = y * width + x
                keys[n] = np.uint64(k)
                dep[n] = fd
                col[n] = c
            n += 1
    return n


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _lut_index(v, smin, sinv, nlut):
    """Row of the colour table for value ``v`` (range ``smin .. smin + 1/sinv``)."""
    t = (v - smin) * sinv
    if not (t > 0.0):  # also catches NaN
        t = 0.0
    elif t > 1.0:
        t = 1.0
    return int(t * (nlut - 1) + 0.5)


@njit(cache=True, nogil=True, error_model="numpy")
def planes(X0, Y0, X1, Y1, X2, Y2, q0, q1, q2, p0, p1, p2, i0, i1, i2, s0, s1, s2):
    """Screen-affine planes of a snapped triangle (int64 vertices, non-zero
    area): reference sample ``xr, yr`` and, for ``q = 1/w``, ``p = depth/w``,
    ``i = intensity/w``, ``s = scalar/w``, (value there, d/dx, d/dy). The
    arithmetic of :func:`mrviz.kernels.raster_setup.setup_batch` (the same
    values where its float64 setup is exact)."""
    area = (X1 - X0) * (Y2 - Y0) - (Y1 - Y0) * (X2 - X0)
    xr = X0 >> E.SUB_BITS
    yr = Y0 >> E.SUB_BITS
    fx1, fy1 = float(X1 - X0), float(Y1 - Y0)
    fx2, fy2 = float(X2 - X0), float(Y2 - Y0)
    inv_d = 1.0 / float(area)
    ox = float(xr * E.SUB + E.HALF - X0)
    oy = float(yr * E.SUB + E.HALF - Y0)
    return (xr, yr, S.plane3(q0, q1, q2, fx1, fy1, fx2, fy2, inv_d, ox, oy),
            S.plane3(p0, p1, p2, fx1, fy1, fx2, fy2, inv_d, ox, oy),
            S.plane3(i0, i1, i2, fx1, fy1, fx2, fy2, inv_d, ox, oy),
            S.plane3(s0, s1, s2, fx1, fy1, fx2, fy2, inv_d, ox, oy))


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _draw_set_up(F, k, scal, t, has_s, P, flat, smode, lut, smin, sinv, mode, win, zb, cb,
                 keys, dep, col, n, tile, ntx, width):
    """Draw triangle ``k`` of a sub-batch (``DRAW``: no clipping) along exact
    spans with its colour per sample."""
    s0 = scal[t, 0] if has_s else 0.0
    s1 = scal[t, 1] if has_s else 0.0
    s2 = scal[t, 2] if has_s else 0.0
    q0, q1, q2 = F[R_Q * ST + k], F[(R_Q + 1) * ST + k], F[(R_Q + 2) * ST + k]
    d0, d1, d2 = F[R_D * ST + k], F[(R_D + 1) * ST + k], F[(R_D + 2) * ST + k]
    i0, i1, i2 = F[R_I * ST + k], F[(R_I + 1) * ST + k], F[(R_I + 2) * ST + k]
    X0, Y0 = np.int64(F[R_X * ST + k]), np.int64(F[R_Y * ST + k])
    X1, Y1 = np.int64(F[(R_X + 1) * ST + k]), np.int64(F[(R_Y + 1) * ST + k])
    X2, Y2 = np.int64(F[(R_X + 2) * ST + k]), np.int64(F[(R_Y + 2) * ST + k])
    pl = planes(X0, Y0, X1, Y1, X2, Y2, q0, q1, q2, d0 * q0, d1 * q1, d2 * q2,
                i0 * q0, i1 * q1, i2 * q2, s0 * q0, s1 * q1, s2 * q2)
    return draw_spans(X0, Y0, X1, Y1, X2, Y2, pl, np.float32(F[R_Z * ST + k]),
                      np.float32(F[(R_Z + 1) * ST + k]), np.uint32(np.int32(F[R_COL * ST + k])),
                      flat, smode, P[S.P_BASE], P[S.P_BASE + 1], P[S.P_BASE + 2], lut, smin, sinv,
                      mode, win, zb, cb, keys, dep, col, n, tile, ntx, width)


# --------------------------------------------------------------------------- flat z-buffer


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _zwrite(zb, cb, j, fd, col, ins):
    """Z-test and write one sample (nearest wins, ties to the smaller colour)
    when ``ins``, without branches. The depth written back when the test fails
    is ``z + 0.0``, not the loaded ``z`` itself: LLVM would otherwise turn the
    store into a masked one, which is slow on this CPU family."""
    z = zb[j]
    c = cb[j]
    win = ins & ((fd < z) | ((fd == z) & (col < c)))
    zb[j] = fd if win else z + _ZERO32
    cb[j] = col if win else c


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _draw_one(F, lst, n, zb, cb, wx0, wy0, ww):
    """Triangles ``lst[:n]``, each with a box of one sample that it covers."""
    for a in range(n):
        k = lst[a]
        x = np.int64(F[R_BOX * ST + k])
        y = np.int64(F[(R_BOX + 1) * ST + k])
        q32, p32 = S.row_planes(F[R_QP * ST + k], F[(R_QP + 2) * ST + k],
                                F[(R_QP + 3) * ST + k], F[(R_QP + 5) * ST + k],
                                float(y) - F[(R_REF + 1) * ST + k])
        fd = S.sample_depth(p32, np.float32(F[(R_QP + 4) * ST + k]), q32,
                            np.float32(F[(R_QP + 1) * ST + k]),
                            np.float32(float(x) - F[R_REF * ST + k]),
                            np.float32(F[R_Z * ST + k]), np.float32(F[(R_Z + 1) * ST + k]))
        _zwrite(zb, cb, np.uint64((y - wy0) * ww + (x - wx0)), fd,
                np.uint32(np.int32(F[R_COL * ST + k])), True)
    return n


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _draw_blocks(F, lst, n, zb, cb, wx0, wy0, wx1, ww, flat, b0, b1, b2):
    """Triangles ``lst[:n]``, at most ``BOX_MAX`` samples a side: every candidate of a
    row tested and z-buffered without branches in whole 8-lane blocks (int32
    edges; lanes past the box rewrite their samples unchanged; at the window's
    right edge the last block is cut short), the face colour or, when not
    ``flat``, the base colour times the interpolated intensity."""
    nfrag = 0
    for a in range(n):
        k = lst[a]
        xlo = np.int64(F[R_BOX * ST + k])
        ylo = np.int64(F[(R_BOX + 1) * ST + k])
        w = np.int32(F[(R_BOX + 2) * ST + k])
        c0 = np.int32(F[R_C * ST + k])
        c1 = np.int32(F[(R_C + 1) * ST + k])
        c2 = np.int32(F[(R_C + 2) * ST + k])
        ex0 = np.int32(F[R_EX * ST + k])
        ex1 = np.int32(F[(R_EX + 1) * ST + k])
        ex2 = np.int32(F[(R_EX + 2) * ST + k])
        ey0 = np.int32(F[R_EY * ST + k])
        ey1 = np.int32(F[(R_EY + 1) * ST + k])
        ey2 = np.int32(F[(R_EY + 2) * ST + k])
        flo = np.float32(F[R_Z * ST + k])
        fhi = np.float32(F[(R_Z + 1) * ST + k])
        col = np.uint32(np.int32(F[R_COL * ST + k]))
        qr, qx, qy = F[R_QP * ST + k], F[(R_QP + 1) * ST + k], F[(R_QP + 2) * ST + k]
        pr, px, py = F[(R_QP + 3) * ST + k], F[(R_QP + 4) * ST + k], F[(R_QP + 5) * ST + k]
        ir, ix, iy = F[(R_QP + 6) * ST + k], F[(R_QP + 7) * ST + k], F[(R_QP + 8) * ST + k]
        qx32 = np.float32(qx)
        px32 = np.float32(px)
        fxd = float(xlo) - F[R_REF * ST + k]
        fx0 = np.float32(fxd)
        fy0 = float(ylo) - F[(R_REF + 1) * ST + k]
        wm1 = np.int32(w - 1)
        lanes = min((w + 7) & ~7, wx1 - xlo)  # whole 8-lane blocks inside the window row
        cnt = np.int32(0)
        for r in range(np.int64(F[(R_BOX + 3) * ST + k])):
            fy = fy0 + r
            q32, p32 = S.row_planes(qr, qy, pr, py, fy)
            qrow = qr + qy * fy
            irow = ir + iy * fy
            base = (ylo + r - wy0) * ww + (xlo - wx0)
            for i in range(lanes):
                ii = np.int32(i)
                e0 = np.int32(c0 + np.int32(ii * ex0))
                e1 = np.int32(c1 + np.int32(ii * ex1))
                e2 = np.int32(c2 + np.int32(ii * ex2))
                ins = np.int32(e0 | e1 | e2 | np.int32(wm1 - ii)) >= 0
                fd = S.sample_depth(p32, px32, q32, qx32, fx0 + np.float32(ii), flo, fhi)
                c = col
                if not flat:  # the interpolated intensity (as draw_spans)
                    fx = fxd + float(ii)
                    c = S.pack(b0, b1, b2, (irow + ix * fx) / (qrow + qx * fx))
                _zwrite(zb, cb, np.uint64(base + i), fd, c, ins)
                cnt = np.int32(cnt + np.int32(ins))
            c0 = np.int32(c0 + ey0)
            c1 = np.int32(c1 + ey1)
            c2 = np.int32(c2 + ey2)
        nfrag += cnt
    return nfrag


@njit(cache=True, nogil=True, error_model="numpy")
def zbuffer(tris, vnorm, order, use_order, o0, o1, P, win, cull, zb, cb, F, lists, general):
    """Z-buffer triangles ``order[o0:o1]`` (or ``o0 .. o1 - 1`` when not
    ``use_order``) of the base colour into the window ``win``; the GENERAL ones
    and those over ``BOX_MAX`` samples a side are left to :func:`general`.

    Parameters
    ----------
    tris : numpy.ndarray, shape (t, 3, 3), float32
    vnorm : numpy.ndarray, shape (t, 3, 3) or (0, 3, 3), float32
        Per-vertex normals (none: face normals, one colour a face).
    order : numpy.ndarray, shape (m,), int64
    P : numpy.ndarray, shape (raster_setup.NP,), float64
        Camera, image and shading parameters.
    win : numpy.ndarray, shape (4,), int64
        ``x0, y0, x1, y1`` (half-open, samples).
    zb, cb : numpy.ndarray, shape ((y1 - y0) * (x1 - x0),), float32 / uint32
        The window's depth and colour, updated in place.
    F : numpy.ndarray, shape (raster_setup.NROWS * ST,), float64
        Scratch.
    lists : numpy.ndarray, shape (2 * VCH,), int64
        Scratch.
    general : numpy.ndarray, shape (g,), int64, g >= VCH
        Out: indices (into ``tris``) of the triangles left to :func:`general`.

    Returns
    -------
    o : int
        Where to resume (``o1`` when done; earlier when ``general`` is full).
    ngeneral, fragments, skipped : int
        Triangles written to ``general``, samples covered, triangles with
        non-finite coordinates.
    """
    has_vn = vnorm.shape[0] == tris.shape[0] and tris.shape[0] > 0
    flat = not has_vn
    b0, b1, b2 = P[S.P_BASE], P[S.P_BASE + 1], P[S.P_BASE + 2]
    wx0, wy0, wx1, wy1 = win[0], win[1], win[2], win[3]
    ww = wx1 - wx0
    ngen = 0
    nfrag = 0
    nskip = 0
    o = o0
    while o < o1 and ngen + VCH <= general.shape[0]:
        m = min(VCH, o1 - o)
        S.load_batch(tris, vnorm, has_vn, order, use_order, o, m, F)
        if PROFILE_PHASE == 0:
            o += m
            continue
        S.setup_batch(F, m, P, has_vn, wx0, wy0, wx1, wy1, cull)
        if PROFILE_PHASE == 1:
            o += m
            continue
        n1 = 0
        nb = 0
        for k in range(m):  # class lists, without branches
            st = np.int64(F[R_STATE * ST + k])
            draw = st == DRAW
            w = np.int64(F[(R_BOX + 2) * ST + k]) if draw else 0
            h = np.int64(F[(R_BOX + 3) * ST + k]) if draw else 0
            one = draw & flat & (w == 1) & (h == 1)
            # the block rows' int32 edges are exact when the whole triangle (not
            # only its box in the window) is at most BOX_MAX samples a side
            small = draw & (F[R_EXT * ST + k] <= BOX_MAX)
            lists[n1] = k
            n1 += one
            lists[VCH + nb] = k
            nb += small & (one == False)  # noqa: E712
            general[ngen] = order[o + k] if use_order else o + k
            ngen += (st == GENERAL) | (draw & (small == False))  # noqa: E712
            nskip += st == NONFINITE
        if PROFILE_PHASE == 2:
            o += m
            continue
        nfrag += _draw_one(F, lists, n1, zb, cb, wx0, wy0, ww)
        nfrag += _draw_blocks(F, lists[VCH:], nb, zb, cb, wx0, wy0, wx1, ww, flat, b0, b1, b2)
        o += m
    return o, ngen, nfrag, nskip


# --------------------------------------------------------------------------- general


@njit(cache=True, nogil=True, error_model="numpy")
def general(tris, vnorm, scal, order, use_order, o0, o1, P, win, cull, mode, zb, cb, keys, dep,
            col, n, tile, ntx, width, smode, lut, smin, sinv, F, poly, tmp, csx, csy):
    """Rasterise triangles ``order[o0:o1]`` (or ``o0 .. o1 - 1``) in any mode,
    one at a time along exact spans, clipping where needed.

    Parameters
    ----------
    tris, vnorm, order, P, win, zb, cb, F :
        As :func:`zbuffer`.
    scal : numpy.ndarray, shape (t, 3) or (0, 3), float32
        Per-vertex scalar.
    mode : int
        ``MODE_ZBUF`` (into ``zb, cb``) or ``MODE_EMIT`` (into ``keys, dep,
        col`` from index ``n``, keys tile-major with tiles of ``tile`` samples
        and ``ntx`` tiles a row, or row-major ``y * width + x`` when 0).
    smode, lut, smin, sinv :
        Colour mode, table (L, 3) uint8, its range start and one over its width.
    poly, tmp : numpy.ndarray, shape (9, NATTR), float64
    csx, csy : numpy.ndarray, shape (9,), int64
        Scratch for clipping.

    Returns
    -------
    o : int
        Where to resume: ``o1``, or the first triangle whose fragments might
        not fit the output arrays.
    n : int
        Fragments (MODE_EMIT: the new length of the outputs).
    skipped : int
        Triangles with non-finite coordinates.
    need : int
        The fragments the triangle at ``o`` may need (0 when done).
    """
    has_vn = vnorm.shape[0] == tris.shape[0] and tris.shape[0] > 0
    has_s = scal.shape[0] == tris.shape[0] and tris.shape[0] > 0
    flat = smode == COLOR_BASE and not has_vn
    hw, hh, g = P[S.P_HW], P[S.P_HH], P[S.P_G]
    b0, b1, b2 = P[S.P_BASE], P[S.P_BASE + 1], P[S.P_BASE + 2]
    cap = keys.shape[0] if mode == MODE_EMIT else 1 << 62
    nskip = 0
    o = o0
    while o < o1:
        m = min(VCH, o1 - o)
        S.load_batch(tris, vnorm, has_vn, order, use_order, o, m, F)
        S.setup_batch(F, m, P, has_vn, win[0], win[1], win[2], win[3], cull)
        for k in range(m):
            st = np.int64(F[R_STATE * ST + k])
            nskip += st == NONFINITE
            t = order[o + k] if use_order else o + k
            if st == DRAW:
                need = np.int64(F[(R_BOX + 2) * ST + k]) * np.int64(F[(R_BOX + 3) * ST + k])
                if n + need > cap:
                    return o + k, n, nskip, need
                n = _draw_set_up(F, k, scal, t, has_s, P, flat, smode, lut, smin, sinv, mode,
                                 win, zb, cb, keys, dep, col, n, tile, ntx, width)
            if st != GENERAL:
                continue
            # clip in clip space (nothing is cut from a triangle that is only very
            # large), then draw the fan of snapped triangles
            for v in range(3):
                xv, yv, zv = F[(3 * v) * ST + k], F[(3 * v + 1) * ST + k], F[(3 * v + 2) * ST + k]
                for a in range(4):
                    poly[v, a] = P[4 * a] * xv + P[4 * a + 1] * yv + P[4 * a + 2] * zv \
                        + P[4 * a + 3]
                # clip z as the outcodes saw it, (z + w) - w: the rounding of every
                # earlier render
                poly[v, 2] = (poly[v, 2] + poly[v, 3]) - poly[v, 3]
                poly[v, 4] = F[(R_D + v) * ST + k]
                poly[v, 5] = F[(R_I + v) * ST + k]
                poly[v, 6] = scal[t, v] if has_s else 0.0
            mm = E.clip_polygon(poly, 3, tmp, g)
            need = 0
            for i in range(mm):
                iw = 1.0 / poly[i, 3]
                csx[i] = E.snap_x(poly[i, 0], iw, hw)
                csy[i] = E.snap_y(poly[i, 1], iw, hh)
                poly[i, 3] = iw
                if i >= 2:
                    need += _box_bound(csx[0], csy[0], csx[i - 1], csy[i - 1], csx[i], csy[i],
                                       win)
            if n + need > cap:
                return o + k, n, nskip, need
            d0, d1, d2 = F[R_D * ST + k], F[(R_D + 1) * ST + k], F[(R_D + 2) * ST + k]
            flo = np.float32(min(d0, min(d1, d2)))
            fhi = np.float32(max(d0, max(d1, d2)))
            cflat = np.uint32(np.int32(F[R_COL * ST + k]))
            for j in range(1, mm - 1):
                a, b = j, j + 1
                ar = ((csx[a] - csx[0]) * (csy[b] - csy[0]) - (csy[a] - csy[0])
                      * (csx[b] - csx[0]))
                if ar == 0 or (cull == S.CULL_BACK and ar > 0) or (cull == S.CULL_FRONT
                                                                   and ar < 0):
                    continue
                pl = planes(csx[0], csy[0], csx[a], csy[a], csx[b], csy[b],
                            poly[0, 3], poly[a, 3], poly[b, 3],
                            poly[0, 4] * poly[0, 3], poly[a, 4] * poly[a, 3],
                            poly[b, 4] * poly[b, 3],
                            poly[0, 5] * poly[0, 3], poly[a, 5] * poly[a, 3],
                            poly[b, 5] * poly[b, 3],
                            poly[0, 6] * poly[0, 3], poly[a, 6] * poly[a, 3],
                            poly[b, 6] * poly[b, 3])
                n = draw_spans(csx[0], csy[0], csx[a], csy[a], csx[b], csy[b], pl, flo, fhi,
                               cflat, flat, smode, b0, b1, b2, lut, smin, sinv, mode, win, zb, cb,
                               keys, dep, col, n, tile, ntx, width)
        o += m
    return o, n, nskip, 0


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _box_bound(X0, Y0, X1, Y1, X2, Y2, win):
    """At most this many samples of the window are covered by the triangle."""
    bw = max(X0, max(X1, X2)) - min(X0, min(X1, X2))
    bh = max(Y0, max(Y1, Y2)) - min(Y0, min(Y1, Y2))
    return min(bw // E.SUB + 2, win[2] - win[0]) * min(bh // E.SUB + 2, win[3] - win[1])
