"""Triangle rasterisation, z-buffering and glass blending (numba, single-threaded).

Conventions
-----------
* Image coordinates: ``x`` to the right, ``y`` down, pixel ``(x, y)`` has its
  sample at the centre ``(x + 0.5, y + 0.5)``. Sizes here are in samples (the
  sub-pixels when supersampling).
* Clip space is OpenGL's: a point is in front of the near plane when
  ``z + w >= 0``; NDC ``x, y`` in ``[-1, 1]`` map to the image with ``y`` up.
* Vertices are snapped to 1/256 of a sample and edge functions are evaluated in
  exact ``int64`` arithmetic with the top-left fill rule, so a sample on an edge
  shared by two triangles is drawn by exactly one of them.
* Triangles are clipped (in clip space) against the near plane and a guard band
  around the image, then restricted to a window ``[wx0, wx1) x [wy0, wy1)``.
* Depth is the eye-space distance along the view axis, interpolated
  perspective-correctly. A fragment is ``(depth float32, color uint32)`` with
  the colour packed ``r | g << 8 | b << 16 | a << 24``. The nearest fragment
  wins; equal depths are broken by the smaller packed colour, so the result
  does not depend on the order of the triangles or of the map tasks.
* Shading: a headlight (light at the eye) with two-sided Lambert plus ambient,
  on the face normal or, when given, interpolated per-vertex normals.
  Colour: a base colour, or a per-vertex scalar or the depth through a lookup
  table.

Keys of emitted fragments are tile-major: with tile size ``T`` samples and
``ntx`` tiles per row, ``key = ((ty * ntx + tx) * T + ly) * T + lx``; with
``T = 0`` they are row-major ``y * width + x``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mrviz.kernels import edges as E
from mrviz.kernels.composite import sort_segment
from mrviz.kernels.edges import HALF, MAX_SIDE, SUB, SUB_BITS, guard_band  # noqa: F401

#: Value of one fragment.
FRAG_DTYPE = np.dtype([("depth", "<f4"), ("color", "<u4")])


MODE_EMIT = 0  # write fragments into flat arrays
MODE_ZBUF = 1  # z-buffer into a dense window buffer

COLOR_BASE = 0  # base colour
COLOR_SCALAR = 1  # per-vertex scalar through the LUT
COLOR_DEPTH = 2  # depth through the LUT

NATTR = 7  # clip x, y, z, w, eye depth, intensity, scalar


def pack_rgba(r, g, b, a=255):
    """Pack 8-bit channels into the uint32 fragment colour."""
    return (np.uint32(r) | (np.uint32(g) << 8) | (np.uint32(b) << 16)
            | (np.uint32(a) << 24)).astype(np.uint32)


def unpack_rgba(c: np.ndarray) -> np.ndarray:
    """Unpack uint32 colours, shape (...) -> (..., 4) uint8."""
    c = np.asarray(c, np.uint32)
    return c.view(np.uint8).reshape(c.shape + (4,))


# --------------------------------------------------------------------------- rasteriser


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _lut_index(v, smin, sinv, nlut):
    """Row of the colour table for value ``v`` (range ``smin .. smin + 1/sinv``)."""
    t = (v - smin) * sinv
    if not (t > 0.0):  # also catches NaN
        t = 0.0
    elif t > 1.0:
        t = 1.0
    return int(t * (nlut - 1) + 0.5)


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _pack(r, g, b, inten):
    """Opaque packed colour of ``(r, g, b) * inten`` (scalars only: no array
    arguments, which would cost reference counting in hot loops)."""
    ri = min(255, int(r * inten + 0.5))
    gi = min(255, int(g * inten + 0.5))
    bi = min(255, int(b * inten + 0.5))
    return np.uint32(ri | (gi << 8) | (bi << 16) | (255 << 24))


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _shade(v, t, vnorm, has_vn, nx, ny, nz, nn, eye, fwd, ortho, ambient, out):
    """Headlight intensity of the three vertices of triangle ``t`` into ``out[i, 5]``."""
    lx, ly, lz = -fwd[0], -fwd[1], -fwd[2]
    if not ortho and not has_vn:  # one light direction per face: from its centroid
        lx = eye[0] - (v[0, 0] + v[1, 0] + v[2, 0]) / 3.0
        ly = eye[1] - (v[0, 1] + v[1, 1] + v[2, 1]) / 3.0
        lz = eye[2] - (v[0, 2] + v[1, 2] + v[2, 2]) / 3.0
    if not has_vn:
        ll2 = lx * lx + ly * ly + lz * lz
        lam = abs(nx * lx + ny * ly + nz * lz) / np.sqrt(nn * ll2) if ll2 > 0.0 else 1.0
        inten = ambient + (1.0 - ambient) * lam
        out[0, 5] = inten
        out[1, 5] = inten
        out[2, 5] = inten
        return
    nl = np.sqrt(nn)
    for i in range(3):
        if not ortho:
            lx = eye[0] - v[i, 0]
            ly = eye[1] - v[i, 1]
            lz = eye[2] - v[i, 2]
        ll = np.sqrt(lx * lx + ly * ly + lz * lz)
        ax, ay, az, al = nx, ny, nz, nl
        bx, by, bz = vnorm[t, i, 0], vnorm[t, i, 1], vnorm[t, i, 2]
        bl = np.sqrt(bx * bx + by * by + bz * bz)
        if bl > 0.0 and np.isfinite(bl):
            ax, ay, az, al = bx, by, bz, bl
        lam = abs(ax * lx + ay * ly + az * lz) / (al * ll) if ll > 0.0 else 1.0
        out[i, 5] = ambient + (1.0 - ambient) * lam


#: Profiling only (benchmarks/profile_raster_phases.py imports a copy of this
#: module with a smaller value): 0 stops after the vertex batches and screen
#: tests, 1 after the setup and staging of the survivors, 2 after edge setup and
#: hierarchical z (spans of wide boxes too; no rows), 3 = everything. A
#: compile-time constant: no cost.
PROFILE_PHASE = 3
HZ_BITS = 6  # hierarchical-z tiles of 64 x 64 samples
CULL_NONE, CULL_BACK, CULL_FRONT = 0, 1, 2
CULL_MODES = {"none": CULL_NONE, "back": CULL_BACK, "front": CULL_FRONT}
SPAN_MIN = 8  # rows at least this wide are walked as exact spans, narrower ones tested
BLOCK = 8  # flat z-buffered boxes up to BLOCK_MAX wide are drawn in branch-free rows of
BLOCK_MAX = 32  # whole BLOCKs (vectorised) instead of spans


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _plane3(a0, a1, a2, fx1, fy1, fx2, fy2, inv_d, ox, oy):
    """Screen-affine plane through the values ``a_k`` at the snapped vertices:
    ``(value at the reference sample, step per sample in x, in y)``.

    ``fx_k, fy_k``: vertex ``k`` minus vertex 0 (fixed point); ``inv_d``: one
    over twice the signed area; ``ox, oy``: the reference sample's centre
    minus vertex 0 (fixed point).
    """
    gx = ((a1 - a0) * fy2 - (a2 - a0) * fy1) * inv_d
    gy = ((a2 - a0) * fx1 - (a1 - a0) * fx2) * inv_d
    return a0 + gx * ox + gy * oy, gx * SUB, gy * SUB


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _depth(p, px, q, qx, fx):
    """Depth of a sample ``fx`` samples along a row from the row's values ``p``
    (depth/w) and ``q`` (1/w), with steps ``px, qx`` per sample: float32
    throughout (8 lanes a vector; the result is stored as float32 anyway), the
    one formula of every path, so a sample's depth has the same bytes in each."""
    return (p + px * fx) / (q + qx * fx)


# a staged triangle: float planes and depth range, integer vertices and box
NRF = 14  # q, p, i, s planes (value at the reference sample, d/dx, d/dy); zlo, zhi
NRI = 9  # X0, Y0, X1, Y1, X2, Y2, reference sample x, y, flat colour
RCAP = 4096  # staged triangles per flush
RST = RCAP + 40  # row stride of the staged records: not a multiple of 4 KiB (which would
# make loads and stores of neighbouring rows alias in the store buffer)


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _planes(X0, Y0, X1, Y1, X2, Y2, q0, q1, q2, p0, p1, p2, i0, i1, i2, s0, s1, s2):
    """Screen-affine planes of a snapped triangle (non-zero area): reference
    sample ``xr, yr`` and, for ``q, p, i, s``, (value there, d/dx, d/dy).

    Per vertex: ``q = 1/w``, ``p = depth/w``, ``i = intensity/w``, ``s = scalar/w``,
    all affine in screen space; a sample's depth is ``p / q`` (perspective-correct),
    its attributes ``i / q``, ``s / q``. The planes depend on the triangle only,
    not on the window, so a sample gets the same bytes in every window and split.
    """
    area = (X1 - X0) * (Y2 - Y0) - (Y1 - Y0) * (X2 - X0)
    xr = X0 >> SUB_BITS
    yr = Y0 >> SUB_BITS
    fx1, fy1 = float(X1 - X0), float(Y1 - Y0)
    fx2, fy2 = float(X2 - X0), float(Y2 - Y0)
    inv_d = 1.0 / float(area)
    ox = float(xr * SUB + HALF - X0)
    oy = float(yr * SUB + HALF - Y0)
    return (xr, yr, _plane3(q0, q1, q2, fx1, fy1, fx2, fy2, inv_d, ox, oy),
            _plane3(p0, p1, p2, fx1, fy1, fx2, fy2, inv_d, ox, oy),
            _plane3(i0, i1, i2, fx1, fy1, fx2, fy2, inv_d, ox, oy),
            _plane3(s0, s1, s2, fx1, fy1, fx2, fy2, inv_d, ox, oy))


@njit(cache=True, nogil=True, error_model="numpy")
def _record(rf, ri, r, X0, Y0, X1, Y1, X2, Y2, q0, q1, q2, p0, p1, p2, i0, i1, i2, s0, s1, s2,
            cflat, zlo, zhi):
    """Stage snapped triangle ``r`` (a real call: for clipped triangles, rare)."""
    xr, yr, pq, pp, pi, ps = _planes(X0, Y0, X1, Y1, X2, Y2, q0, q1, q2, p0, p1, p2, i0, i1, i2,
                                     s0, s1, s2)
    rf[r], rf[1 * RST + r], rf[2 * RST + r] = pq
    rf[3 * RST + r], rf[4 * RST + r], rf[5 * RST + r] = pp
    rf[6 * RST + r], rf[7 * RST + r], rf[8 * RST + r] = pi
    rf[9 * RST + r], rf[10 * RST + r], rf[11 * RST + r] = ps
    rf[12 * RST + r] = zlo
    rf[13 * RST + r] = zhi
    ri[r], ri[1 * RST + r], ri[2 * RST + r] = X0, Y0, X1
    ri[3 * RST + r], ri[4 * RST + r], ri[5 * RST + r] = Y1, X2, Y2
    ri[6 * RST + r] = xr
    ri[7 * RST + r] = yr
    ri[8 * RST + r] = cflat


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _reserve(box_w, box_h, keys, dep, col, n):
    """Grow the fragment arrays to hold ``box_w * box_h`` more fragments."""
    bound = box_w * box_h
    if n + bound <= keys.shape[0]:
        return keys, dep, col
    newcap = max(2 * keys.shape[0], n + bound)
    k2 = np.empty(newcap, np.uint64)
    d2 = np.empty(newcap, np.float32)
    c2 = np.empty(newcap, np.uint32)
    k2[:n] = keys[:n]
    d2[:n] = dep[:n]
    c2[:n] = col[:n]
    return k2, d2, c2


@njit(cache=True, nogil=True, error_model="numpy")
def _refresh_tile(zb, win, t, nhx):
    """Farthest depth in hierarchical-z tile ``t`` (``inf`` if a sample is empty)."""
    wx0, wy0, wx1, wy1 = win[0], win[1], win[2], win[3]
    ww = wx1 - wx0
    x0 = (t % nhx) << HZ_BITS
    y0 = (t // nhx) << HZ_BITS
    x1 = min(x0 + (1 << HZ_BITS), ww)
    y1 = min(y0 + (1 << HZ_BITS), wy1 - wy0)
    m = np.float32(-np.inf)
    for y in range(y0, y1):
        row = y * ww
        for x in range(x0, x1):
            m = max(m, zb[row + x])
    return m


@njit(cache=True, nogil=True, error_model="numpy")
def _flush(rf, ri, nrec, mode, win, zb, cb, keys, dep, col, n, tile, ntx, width, flat, smode,
           lut, base, smin, sinv, hz, hzn, nhx):
    """Rasterise ``nrec`` staged triangles over the window; returns the
    fragment arrays and count.

    A sample's depth is clamped to the vertices' float32 range. Rows of at least
    ``SPAN_MIN`` candidates are walked as exact spans; narrower ones test their
    few samples. MODE_ZBUF z-buffers into ``zb, cb`` and skips a triangle that
    lies in one hierarchical-z tile whose farthest depth ``hz`` is nearer than
    its nearest vertex; MODE_EMIT appends fragments. (One tight loop with no
    calls that take arrays: such calls cost reference counting per triangle.)
    """
    if PROFILE_PHASE == 1:
        return keys, dep, col, n + nrec
    for r in range(nrec):
        if mode == MODE_EMIT:
            vx0, vx1, vx2 = ri[r], ri[2 * RST + r], ri[4 * RST + r]
            vy0, vy1, vy2 = ri[RST + r], ri[3 * RST + r], ri[5 * RST + r]
            bw = max(vx0, max(vx1, vx2)) - min(vx0, min(vx1, vx2))
            bh = max(vy0, max(vy1, vy2)) - min(vy0, min(vy1, vy2))
            keys, dep, col = _reserve(min(bw // SUB + 2, win[2] - win[0]),
                                      min(bh // SUB + 2, win[3] - win[1]), keys, dep, col, n)
        (area, xlo, xhi, ylo, yhi, c0, c1, c2, ex0, ex1, ex2, ey0, ey1, ey2,
         b0, b1, b2) = E.triangle_setup(ri[r], ri[RST + r], ri[2 * RST + r], ri[3 * RST + r],
                                        ri[4 * RST + r], ri[5 * RST + r],
                                        win[0], win[1], win[2], win[3])
        if area == 0 or xlo > xhi or ylo > yhi:
            continue
        wx0 = win[0]
        wy0 = win[1]
        ww = win[2] - win[0]
        flo = np.float32(rf[12 * RST + r])
        fhi = np.float32(rf[13 * RST + r])
        ht = -1
        if mode == MODE_ZBUF:
            tx = (xlo - wx0) >> HZ_BITS
            ty = (ylo - wy0) >> HZ_BITS
            if tx == (xhi - wx0) >> HZ_BITS and ty == (yhi - wy0) >> HZ_BITS:
                ht = ty * nhx + tx
                if flo > hz[ht]:
                    continue  # behind every sample of its tile
        xr = ri[6 * RST + r]
        yr = ri[7 * RST + r]
        cflat = np.uint32(ri[8 * RST + r])
        qr, qx, qy = rf[r], rf[1 * RST + r], rf[2 * RST + r]
        pr, px, py = rf[3 * RST + r], rf[4 * RST + r], rf[5 * RST + r]
        qx32 = np.float32(qx)
        px32 = np.float32(px)
        ir, ix, iy, sr, sx, sy = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        if not flat:
            ir, ix, iy = rf[6 * RST + r], rf[7 * RST + r], rf[8 * RST + r]
            sr, sx, sy = rf[9 * RST + r], rf[10 * RST + r], rf[11 * RST + r]
        nx = xhi - xlo + 1
        lanes = (nx + BLOCK - 1) // BLOCK * BLOCK
        if mode == MODE_ZBUF and flat and lanes <= BLOCK_MAX and xlo + lanes <= win[2]:
            if PROFILE_PHASE == 2:
                continue
            # narrow box: every candidate of a row tested and z-buffered without
            # branches (a whole number of BLOCKs, so the loop vectorises; lanes
            # past the box are inside the window row and rewritten unchanged)
            n0 = n
            for y in range(ylo, yhi + 1):
                fy = float(y - yr)
                q32 = np.float32(qr + qy * fy)
                p32 = np.float32(pr + py * fy)
                li0 = (y - wy0) * ww + (xlo - wx0)
                fx0 = np.float32(xlo - xr)
                cnt = 0
                for i in range(lanes):
                    ins = ((c0 + i * ex0) | (c1 + i * ex1) | (c2 + i * ex2)) >= 0
                    ins = ins & (i < nx)
                    fd = min(max(_depth(p32, px32, q32, qx32, fx0 + np.float32(i)), flo), fhi)
                    j = np.uint64(li0 + i)  # unsigned: no negative-index wrap, so it vectorises
                    z = zb[j]
                    cc = cb[j]
                    win_ = ins & ((fd < z) | ((fd == z) & (cflat < cc)))
                    zb[j] = fd if win_ else z
                    cb[j] = cflat if win_ else cc
                    cnt += np.int64(ins)
                n += cnt
                c0 += ey0
                c1 += ey1
                c2 += ey2
            if ht >= 0:
                hzn[ht] += n - n0
                if hzn[ht] >= (1 << (2 * HZ_BITS)):
                    hz[ht] = _refresh_tile(zb, win, ht, nhx)
                    hzn[ht] = 0
            continue
        wide = nx >= SPAN_MIN
        v0, v1, v2 = 0.0, 0.0, 0.0
        if wide:
            v0, v1, v2 = E.inv_step(ex0), E.inv_step(ex1), E.inv_step(ex2)
        n0 = n
        for y in range(ylo, yhi + 1):
            if wide:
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
            if PROFILE_PHASE == 2:
                n += b - a
                continue
            fy = float(y - yr)
            qrow = qr + qy * fy
            q32 = np.float32(qrow)
            p32 = np.float32(pr + py * fy)
            row = (y - wy0) * ww - wx0
            if mode == MODE_ZBUF and flat:
                for x in range(xlo + a, xlo + b):
                    fd = min(max(_depth(p32, px32, q32, qx32, np.float32(x - xr)), flo), fhi)
                    li = row + x
                    z = zb[li]
                    if fd < z or (fd == z and cflat < cb[li]):
                        zb[li] = fd
                        cb[li] = cflat
                n += b - a
                continue
            irow = ir + iy * fy
            srow = sr + sy * fy
            for x in range(xlo + a, xlo + b):
                fx = float(x - xr)
                qv = qrow + qx * fx
                fd = min(max(_depth(p32, px32, q32, qx32, np.float32(x - xr)), flo), fhi)
                if flat:
                    c = cflat
                else:
                    iq = 1.0 / qv
                    if smode == COLOR_BASE:
                        cr, cg, cb_ = base[0], base[1], base[2]
                    else:
                        li = _lut_index((srow + sx * fx) * iq if smode == COLOR_SCALAR
                                        else float(fd), smin, sinv, lut.shape[0])
                        cr, cg, cb_ = float(lut[li, 0]), float(lut[li, 1]), float(lut[li, 2])
                    c = _pack(cr, cg, cb_, (irow + ix * fx) * iq)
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
        if ht >= 0:
            # refresh the tile's farthest depth once it has seen as many fragments
            # as it has samples (at most one extra read per fragment)
            hzn[ht] += n - n0
            if hzn[ht] >= (1 << (2 * HZ_BITS)):
                hz[ht] = _refresh_tile(zb, win, ht, nhx)
                hzn[ht] = 0
    return keys, dep, col, n


VCH = 1024  # triangles per vertex batch (vectorised transform and rejection)
VST = VCH + 24  # row stride of the batch buffers (not a multiple of 4 KiB, as RST)


@njit(cache=True, nogil=True, error_model="numpy")
def _vertex_batch(tris, order, o0, m, mvp, g, hw, hh, wx0, wy0, wx1, wy1, W, C, S):
    """Transform, snap and box-test triangles ``order[o0:o0 + m]`` (loops that
    vectorise).

    ``W`` (9, VCH): world coordinates; ``C`` (12, VCH): clip ``x, y, z + w, w``
    of the three vertices; ``S`` (6, VCH): snapped screen ``x, y`` as floats
    (whole numbers in fixed point). Returns ``state`` (VCH,) int8: 0 = nothing
    to draw, 1 = inside the guard band with candidate samples, 2 = needs
    clipping, 3 = non-finite coordinates.
    """
    for k in range(m):
        t = order[o0 + k]
        for j in range(9):
            W[j, k] = tris[t, j // 3, j % 3]
    m00, m01, m02, m03 = mvp[0, 0], mvp[0, 1], mvp[0, 2], mvp[0, 3]
    m10, m11, m12, m13 = mvp[1, 0], mvp[1, 1], mvp[1, 2], mvp[1, 3]
    m20, m21, m22, m23 = mvp[2, 0], mvp[2, 1], mvp[2, 2], mvp[2, 3]
    m30, m31, m32, m33 = mvp[3, 0], mvp[3, 1], mvp[3, 2], mvp[3, 3]
    for j in range(3):
        for k in range(m):
            x, y, z = W[3 * j, k], W[3 * j + 1, k], W[3 * j + 2, k]
            cx = m00 * x + m01 * y + m02 * z + m03
            cy = m10 * x + m11 * y + m12 * z + m13
            cz = m20 * x + m21 * y + m22 * z + m23
            cw = m30 * x + m31 * y + m32 * z + m33
            C[4 * j, k] = cx
            C[4 * j + 1, k] = cy
            C[4 * j + 2, k] = cz + cw
            C[4 * j + 3, k] = cw
            iw = 1.0 / cw
            S[2 * j, k] = np.rint((cx * iw + 1.0) * hw)
            S[2 * j + 1, k] = np.rint((1.0 - cy * iw) * hh)
    state = np.empty(m, np.int8)
    inv = 1.0 / SUB
    for k in range(m):
        fin = np.isfinite(W[0, k] + W[1, k] + W[2, k] + W[3, k] + W[4, k] + W[5, k] + W[6, k]
                          + W[7, k] + W[8, k])
        # outcodes of the three vertices: near plane, guard band
        k0 = E.outcode(C[0, k], C[1, k], C[2, k], C[3, k], g)
        k1 = E.outcode(C[4, k], C[5, k], C[6, k], C[7, k], g)
        k2 = E.outcode(C[8, k], C[9, k], C[10, k], C[11, k], g)
        out_all = (k0 & k1 & k2) != 0
        inside = (k0 | k1 | k2) == 0
        minx = min(S[0, k], min(S[2, k], S[4, k]))
        maxx = max(S[0, k], max(S[2, k], S[4, k]))
        miny = min(S[1, k], min(S[3, k], S[5, k]))
        maxy = max(S[1, k], max(S[3, k], S[5, k]))
        # first and last sample centre in the box, as E.bbox_samples (exact: whole numbers)
        xlo = max(float(wx0), np.ceil((minx - HALF) * inv))
        xhi = min(float(wx1 - 1), np.floor((maxx - HALF) * inv))
        ylo = max(float(wy0), np.ceil((miny - HALF) * inv))
        yhi = min(float(wy1 - 1), np.floor((maxy - HALF) * inv))
        boxed = xlo <= xhi and ylo <= yhi
        st = 0
        if not fin:
            st = 3
        elif out_all:
            st = 0
        elif not inside:
            st = 2
        elif boxed:
            st = 1
        state[k] = st
    return state


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _edge_in(e, dx, dy):
    """Top-left rule on an exact edge value ``e`` of edge ``(dx, dy)`` (no branches)."""
    return (e > 0) | ((e == 0) & ((dy < 0) | ((dy == 0) & (dx > 0))))


@njit(cache=True, nogil=True, error_model="numpy")
def _screen_tests(S, state, m, cull, wx0, wy0, wx1, wy1):
    """Drop (state 1 -> 0) triangles of a vertex batch with zero area, culled
    ones, and those whose box holds one sample that they do not cover: exact
    integer tests (as :func:`mrviz.kernels.edges.covers`) in a loop without
    branches, so it vectorises."""
    for k in range(m):
        live = state[k] == 1
        # other states may hold non-finite values: keep them out of the integer casts
        X0 = np.int64(S[0, k] if live else 0.0)
        Y0 = np.int64(S[1, k] if live else 0.0)
        X1 = np.int64(S[2, k] if live else 0.0)
        Y1 = np.int64(S[3, k] if live else 0.0)
        X2 = np.int64(S[4, k] if live else 0.0)
        Y2 = np.int64(S[5, k] if live else 0.0)
        area = (X1 - X0) * (Y2 - Y0) - (Y1 - Y0) * (X2 - X0)
        culled = ((cull == CULL_BACK) & (area > 0)) | ((cull == CULL_FRONT) & (area < 0))
        ok = (area != 0) & (culled == False)  # noqa: E712 (no branch, unlike `not`)
        xlo = max(wx0, -((HALF - min(X0, min(X1, X2))) >> SUB_BITS))
        xhi = min(wx1 - 1, (max(X0, max(X1, X2)) - HALF) >> SUB_BITS)
        ylo = max(wy0, -((HALF - min(Y0, min(Y1, Y2))) >> SUB_BITS))
        yhi = min(wy1 - 1, (max(Y0, max(Y1, Y2)) - HALF) >> SUB_BITS)
        # clockwise order (as triangle_setup) for the one-sample test
        neg = area < 0
        x1 = X2 if neg else X1
        y1 = Y2 if neg else Y1
        x2 = X1 if neg else X2
        y2 = Y1 if neg else Y2
        px = xlo * SUB + HALF
        py = ylo * SUB + HALF
        cov = (_edge_in((x2 - x1) * (py - y1) - (y2 - y1) * (px - x1), x2 - x1, y2 - y1)
               & _edge_in((X0 - x2) * (py - y2) - (Y0 - y2) * (px - x2), X0 - x2, Y0 - y2)
               & _edge_in((x1 - X0) * (py - Y0) - (y1 - Y0) * (px - X0), x1 - X0, y1 - Y0))
        one = (xlo == xhi) & (ylo == yhi)
        keep = ok & (cov | (one == False))  # noqa: E712
        state[k] = np.int8(0) if (live & (keep == False)) else state[k]  # noqa: E712


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _u(i, row, stride):
    """Unsigned flat index of ``(row, i)`` in rows of ``stride`` (``i`` unsigned):
    numba checks signed indices for wrap-around, which stops vectorisation."""
    return i + np.uint64(row * stride)


@njit(cache=True, nogil=True, error_model="numpy")
def _compact(state, m, W, C, S, cin):
    """Copy the columns of the state-1 triangles of a vertex batch to the front
    of the rows of ``cin`` (flat, rows of ``VCH``: world ``x, y, z`` of the
    three vertices, their clip ``w``, their snapped ``x, y``); returns their
    count. (The vectorised :func:`_setup_flat` then reads contiguous rows.)"""
    j = 0
    for k in range(m):
        for a in range(9):
            cin[a * VST + j] = W[a, k]
        cin[9 * VST + j] = C[3, k]
        cin[10 * VST + j] = C[7, k]
        cin[11 * VST + j] = C[11, k]
        for a in range(6):
            cin[(12 + a) * VST + j] = S[a, k]
        j += state[k] == 1
    return j


@njit(cache=True, nogil=True, error_model="numpy")
def _setup_flat(cin, nsel, rf, ri, r0, eye, fwd, ortho, ambient, base):
    """Stage the first ``nsel`` compacted triangles of a vertex batch (state 1,
    flat shading; :func:`_compact`) as records ``r0 ..`` of ``rf, ri``
    (flat, rows of ``RCAP``): face-normal headlight colour, depth range and
    the ``q``, ``p`` planes; the same arithmetic as the general path in
    :func:`_raster`, in one loop without branches so it vectorises. A
    triangle with a zero world normal is staged with zero area.
    """
    ex, ey, ez = eye[0], eye[1], eye[2]
    fx, fy, fz = fwd[0], fwd[1], fwd[2]
    b0, b1, b2 = base[0], base[1], base[2]
    for j in range(nsel):
        k = np.uint64(j)  # unsigned indices: no negative-index wrap, so it vectorises
        r = np.uint64(r0 + j)
        x0, y0, z0 = cin[_u(k, 0, VST)], cin[_u(k, 1, VST)], cin[_u(k, 2, VST)]
        x1, y1, z1 = cin[_u(k, 3, VST)], cin[_u(k, 4, VST)], cin[_u(k, 5, VST)]
        x2, y2, z2 = cin[_u(k, 6, VST)], cin[_u(k, 7, VST)], cin[_u(k, 8, VST)]
        ax, ay, az = x1 - x0, y1 - y0, z1 - z0
        bx, by, bz = x2 - x0, y2 - y0, z2 - z0
        nx = ay * bz - az * by
        ny = az * bx - ax * bz
        nz = ax * by - ay * bx
        nn = nx * nx + ny * ny + nz * nz
        d0 = (x0 - ex) * fx + (y0 - ey) * fy + (z0 - ez) * fz
        d1 = (x1 - ex) * fx + (y1 - ey) * fy + (z1 - ez) * fz
        d2 = (x2 - ex) * fx + (y2 - ey) * fy + (z2 - ez) * fz
        lx = -fx if ortho else ex - (x0 + x1 + x2) / 3.0
        ly = -fy if ortho else ey - (y0 + y1 + y2) / 3.0
        lz = -fz if ortho else ez - (z0 + z1 + z2) / 3.0
        ll2 = lx * lx + ly * ly + lz * lz
        lam = abs(nx * lx + ny * ly + nz * lz) / np.sqrt(nn * ll2) if ll2 > 0.0 else 1.0
        i0 = ambient + (1.0 - ambient) * lam
        X0, Y0 = np.int64(cin[_u(k, 12, VST)]), np.int64(cin[_u(k, 13, VST)])
        X1, Y1 = np.int64(cin[_u(k, 14, VST)]), np.int64(cin[_u(k, 15, VST)])
        X2, Y2 = np.int64(cin[_u(k, 16, VST)]), np.int64(cin[_u(k, 17, VST)])
        q0 = 1.0 / cin[_u(k, 9, VST)]
        q1 = 1.0 / cin[_u(k, 10, VST)]
        q2 = 1.0 / cin[_u(k, 11, VST)]
        area = (X1 - X0) * (Y2 - Y0) - (Y1 - Y0) * (X2 - X0)
        xr = X0 >> SUB_BITS
        yr = Y0 >> SUB_BITS
        gx1, gy1 = float(X1 - X0), float(Y1 - Y0)
        gx2, gy2 = float(X2 - X0), float(Y2 - Y0)
        inv_d = 1.0 / float(area)
        ox = float(xr * SUB + HALF - X0)
        oy = float(yr * SUB + HALF - Y0)
        qr, qx, qy = _plane3(q0, q1, q2, gx1, gy1, gx2, gy2, inv_d, ox, oy)
        pr, px, py = _plane3(d0 * q0, d1 * q1, d2 * q2, gx1, gy1, gx2, gy2, inv_d, ox, oy)
        rf[_u(r, 0, RST)], rf[_u(r, 1, RST)], rf[_u(r, 2, RST)] = qr, qx, qy
        rf[_u(r, 3, RST)], rf[_u(r, 4, RST)], rf[_u(r, 5, RST)] = pr, px, py
        rf[_u(r, 12, RST)] = float(np.float32(min(d0, min(d1, d2))))
        rf[_u(r, 13, RST)] = float(np.float32(max(d0, max(d1, d2))))
        live = nn != 0.0
        ri[_u(r, 0, RST)], ri[_u(r, 1, RST)] = X0, Y0
        ri[_u(r, 2, RST)] = X1 if live else X0
        ri[_u(r, 3, RST)] = Y1 if live else Y0
        ri[_u(r, 4, RST)] = X2 if live else X0
        ri[_u(r, 5, RST)] = Y2 if live else Y0
        ri[_u(r, 6, RST)] = xr
        ri[_u(r, 7, RST)] = yr
        ri[_u(r, 8, RST)] = np.int64(_pack(b0, b1, b2, i0))


@njit(cache=True, nogil=True, error_model="numpy")
def _raster(tris, vnorm, scal, order, mvp, eye, fwd, ortho, width, height, win,
            ambient, base, lut, smode, smin, smax, mode, zb, cb, tile, ntx, cap, cull):
    cap = max(cap, 16) if mode == MODE_EMIT else 0
    keys = np.empty(cap, np.uint64)
    dep = np.empty(cap, np.float32)
    col = np.empty(cap, np.uint32)
    n = np.int64(0)
    nskip = 0
    g = E.guard_band(width, height)
    sinv = 1.0 / (smax - smin) if smax > smin else 0.0
    has_vn = vnorm.shape[0] == tris.shape[0] and tris.shape[0] > 0
    has_s = scal.shape[0] == tris.shape[0] and tris.shape[0] > 0
    flat = smode == COLOR_BASE and not has_vn
    v = np.empty((3, 3))
    poly = np.empty((9, NATTR))
    tmp = np.empty((9, NATTR))
    csx = np.empty(9, np.int64)
    csy = np.empty(9, np.int64)
    rf = np.zeros(NRF * RST)  # staged triangles: rows of RST
    ri = np.zeros(NRI * RST, np.int64)
    nrec = np.int64(0)
    W = np.empty((9, VST))
    C = np.empty((12, VST))
    S = np.empty((6, VST))
    cin = np.empty(18 * VST)
    wx0, wy0, wx1, wy1 = win[0], win[1], win[2], win[3]
    nhx = max(1, (wx1 - wx0 + (1 << HZ_BITS) - 1) >> HZ_BITS)
    nhy = max(1, (wy1 - wy0 + (1 << HZ_BITS) - 1) >> HZ_BITS)
    if mode == MODE_ZBUF:
        hz = np.full(nhx * nhy, np.inf, np.float32)
        hzn = np.zeros(nhx * nhy, np.int64)
    else:
        hz = np.empty(0, np.float32)
        hzn = np.empty(0, np.int64)
    hw = 0.5 * width * SUB
    hh = 0.5 * height * SUB
    ex, ey, ez = eye[0], eye[1], eye[2]
    fx, fy, fz = fwd[0], fwd[1], fwd[2]
    base0, base1, base2 = base[0], base[1], base[2]
    for o0 in range(0, order.shape[0], VCH):
        m = min(VCH, order.shape[0] - o0)
        state = _vertex_batch(tris, order, o0, m, mvp, g, hw, hh, wx0, wy0, wx1, wy1, W, C, S)
        _screen_tests(S, state, m, cull, wx0, wy0, wx1, wy1)
        if flat and PROFILE_PHASE > 0:  # stage the unclipped triangles in one vectorised pass
            if nrec + m > RCAP - 8:
                keys, dep, col, n = _flush(rf, ri, nrec, mode, win, zb, cb, keys, dep, col, n,
                                           tile, ntx, width, flat, smode, lut, base, smin, sinv,
                                           hz, hzn, nhx)
                nrec = np.int64(0)
            nsel = _compact(state, m, W, C, S, cin)
            _setup_flat(cin, nsel, rf, ri, nrec, eye, fwd, ortho, ambient, base)
            nrec += nsel
        for k in range(m):
            st = state[k]
            if PROFILE_PHASE == 0:
                n += st
                continue
            if st == 0:
                continue
            if st == 3:
                nskip += 1
                continue
            if st == 1 and flat:
                continue  # staged by _setup_flat
            t = order[o0 + k]
            if st == 1:  # area, culling and a one-sample box tested by _screen_tests
                X0, Y0 = np.int64(S[0, k]), np.int64(S[1, k])
                X1, Y1 = np.int64(S[2, k]), np.int64(S[3, k])
                X2, Y2 = np.int64(S[4, k]), np.int64(S[5, k])
            x0, y0, z0 = W[0, k], W[1, k], W[2, k]
            x1, y1, z1 = W[3, k], W[4, k], W[5, k]
            x2, y2, z2 = W[6, k], W[7, k], W[8, k]
            # face normal, eye depths, headlight
            ax, ay, az = x1 - x0, y1 - y0, z1 - z0
            bx, by, bz = x2 - x0, y2 - y0, z2 - z0
            nx = ay * bz - az * by
            ny = az * bx - ax * bz
            nz = ax * by - ay * bx
            nn = nx * nx + ny * ny + nz * nz
            if nn == 0.0:
                continue
            d0 = (x0 - ex) * fx + (y0 - ey) * fy + (z0 - ez) * fz
            d1 = (x1 - ex) * fx + (y1 - ey) * fy + (z1 - ez) * fz
            d2 = (x2 - ex) * fx + (y2 - ey) * fy + (z2 - ez) * fz
            if has_vn:
                v[0, 0], v[0, 1], v[0, 2] = x0, y0, z0
                v[1, 0], v[1, 1], v[1, 2] = x1, y1, z1
                v[2, 0], v[2, 1], v[2, 2] = x2, y2, z2
                _shade(v, t, vnorm, has_vn, nx, ny, nz, nn, eye, fwd, ortho, ambient, poly)
                i0, i1, i2 = poly[0, 5], poly[1, 5], poly[2, 5]
            else:  # headlight on the face normal (as _shade), inline: no array arguments
                lx, ly, lz = -fx, -fy, -fz
                if not ortho:  # one light direction per face: from its centroid
                    lx = ex - (x0 + x1 + x2) / 3.0
                    ly = ey - (y0 + y1 + y2) / 3.0
                    lz = ez - (z0 + z1 + z2) / 3.0
                ll2 = lx * lx + ly * ly + lz * lz
                lam = abs(nx * lx + ny * ly + nz * lz) / np.sqrt(nn * ll2) if ll2 > 0.0 else 1.0
                i0 = ambient + (1.0 - ambient) * lam
                i1 = i0
                i2 = i0
            poly[0, 5], poly[1, 5], poly[2, 5] = i0, i1, i2
            cflat = _pack(base0, base1, base2, i0)
            s0 = scal[t, 0] if has_s else 0.0
            s1 = scal[t, 1] if has_s else 0.0
            s2 = scal[t, 2] if has_s else 0.0
            zlo = float(np.float32(min(d0, min(d1, d2))))
            zhi = float(np.float32(max(d0, max(d1, d2))))
            if st == 1:
                q0, q1, q2 = 1.0 / C[3, k], 1.0 / C[7, k], 1.0 / C[11, k]
                xr, yr, pq, pp, pi, ps = _planes(X0, Y0, X1, Y1, X2, Y2, q0, q1, q2, d0 * q0,
                                                 d1 * q1, d2 * q2, i0 * q0, i1 * q1, i2 * q2,
                                                 s0 * q0, s1 * q1, s2 * q2)
                rf[nrec], rf[1 * RST + nrec], rf[2 * RST + nrec] = pq
                rf[3 * RST + nrec], rf[4 * RST + nrec], rf[5 * RST + nrec] = pp
                rf[6 * RST + nrec], rf[7 * RST + nrec], rf[8 * RST + nrec] = pi
                rf[9 * RST + nrec], rf[10 * RST + nrec], rf[11 * RST + nrec] = ps
                rf[12 * RST + nrec] = zlo
                rf[13 * RST + nrec] = zhi
                ri[nrec], ri[1 * RST + nrec], ri[2 * RST + nrec] = X0, Y0, X1
                ri[3 * RST + nrec], ri[4 * RST + nrec], ri[5 * RST + nrec] = Y1, X2, Y2
                ri[6 * RST + nrec] = xr
                ri[7 * RST + nrec] = yr
                ri[8 * RST + nrec] = cflat
                nrec += 1
            else:
                for i in range(3):
                    for a in range(4):
                        poly[i, a] = C[4 * i + a, k]
                    poly[i, 2] -= poly[i, 3]  # back to clip z
                poly[0, 4], poly[1, 4], poly[2, 4] = d0, d1, d2
                poly[0, 6], poly[1, 6], poly[2, 6] = s0, s1, s2
                mm = E.clip_polygon(poly, 3, tmp, g)
                for i in range(mm):
                    iw = 1.0 / poly[i, 3]
                    csx[i] = E.snap_x(poly[i, 0], iw, hw)
                    csy[i] = E.snap_y(poly[i, 1], iw, hh)
                    poly[i, 3] = iw
                for j in range(1, mm - 1):
                    a, b = j, j + 1
                    ar = ((csx[a] - csx[0]) * (csy[b] - csy[0])
                          - (csy[a] - csy[0]) * (csx[b] - csx[0]))
                    if ar == 0 or (cull == CULL_BACK and ar > 0) or (cull == CULL_FRONT
                                                                     and ar < 0):
                        continue
                    _record(rf, ri, nrec, csx[0], csy[0], csx[a], csy[a], csx[b], csy[b],
                            poly[0, 3], poly[a, 3], poly[b, 3],
                            poly[0, 4] * poly[0, 3], poly[a, 4] * poly[a, 3],
                            poly[b, 4] * poly[b, 3],
                            poly[0, 5] * poly[0, 3], poly[a, 5] * poly[a, 3],
                            poly[b, 5] * poly[b, 3],
                            poly[0, 6] * poly[0, 3], poly[a, 6] * poly[a, 3],
                            poly[b, 6] * poly[b, 3], cflat, zlo, zhi)
                    nrec += 1
            if nrec > RCAP - 8:
                keys, dep, col, n = _flush(rf, ri, nrec, mode, win, zb, cb, keys, dep, col, n,
                                           tile, ntx, width, flat, smode, lut, base, smin, sinv,
                                           hz, hzn, nhx)
                nrec = np.int64(0)
    if nrec:
        keys, dep, col, n = _flush(rf, ri, nrec, mode, win, zb, cb, keys, dep, col, n, tile,
                                   ntx, width, flat, smode, lut, base, smin, sinv, hz, hzn, nhx)
    if mode == MODE_EMIT:
        return keys[:n], dep[:n], col[:n], n, nskip
    return keys, dep, col, n, nskip


@njit(cache=True, nogil=True, error_model="numpy")
def triangle_tile_ranges(tris, mvp, width, height, tile):
    """Conservative tile range of every triangle.

    Returns
    -------
    numpy.ndarray, shape (n, 4), int64
        ``tx0, ty0, tx1, ty1`` (inclusive); ``tx0 > tx1`` when the triangle is
        off-screen, behind the near plane, or has non-finite coordinates. A
        triangle crossing the near plane gets the whole image.
    """
    n = tris.shape[0]
    out = np.empty((n, 4), np.int64)
    ntx = (width + tile - 1) // tile
    nty = (height + tile - 1) // tile
    for t in range(n):
        minx = np.inf
        maxx = -np.inf
        miny = np.inf
        maxy = -np.inf
        behind = 0
        crossing = False
        bad = False
        for i in range(3):
            x = tris[t, i, 0]
            y = tris[t, i, 1]
            z = tris[t, i, 2]
            if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
                bad = True
            cx = mvp[0, 0] * x + mvp[0, 1] * y + mvp[0, 2] * z + mvp[0, 3]
            cy = mvp[1, 0] * x + mvp[1, 1] * y + mvp[1, 2] * z + mvp[1, 3]
            cz = mvp[2, 0] * x + mvp[2, 1] * y + mvp[2, 2] * z + mvp[2, 3]
            cw = mvp[3, 0] * x + mvp[3, 1] * y + mvp[3, 2] * z + mvp[3, 3]
            if cz + cw < 0.0:
                behind += 1
                crossing = True
                continue
            sxv = (cx / cw + 1.0) * 0.5 * width
            syv = (1.0 - cy / cw) * 0.5 * height
            minx = min(minx, sxv)
            maxx = max(maxx, sxv)
            miny = min(miny, syv)
            maxy = max(maxy, syv)
        if bad or behind == 3:
            out[t, 0], out[t, 1], out[t, 2], out[t, 3] = 1, 1, 0, 0
            continue
        if crossing:
            out[t, 0], out[t, 1], out[t, 2], out[t, 3] = 0, 0, ntx - 1, nty - 1
            continue
        # samples at centres: the box [minx, maxx] holds centres ceil(minx-.5)..
        x0 = max(0.0, np.floor(minx - 1.0))
        x1 = min(width - 1.0, np.ceil(maxx + 1.0))
        y0 = max(0.0, np.floor(miny - 1.0))
        y1 = min(height - 1.0, np.ceil(maxy + 1.0))
        if x0 > x1 or y0 > y1:
            out[t, 0], out[t, 1], out[t, 2], out[t, 3] = 1, 1, 0, 0
            continue
        out[t, 0] = int(x0) // tile
        out[t, 1] = int(y0) // tile
        out[t, 2] = int(x1) // tile
        out[t, 3] = int(y1) // tile
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def bin_by_window(ranges, wtiles_x, wtiles_y, nwx, nwy):
    """Group triangle indices by the windows (blocks of ``wtiles_x x wtiles_y``
    tiles, ``nwx x nwy`` of them) their tile ranges overlap.

    Returns
    -------
    starts : numpy.ndarray, shape (nwx * nwy + 1,), int64
    index : numpy.ndarray, int64
        Triangles of window ``w`` are ``index[starts[w]:starts[w + 1]]``, in
        input order.
    """
    nw = nwx * nwy
    counts = np.zeros(nw + 1, np.int64)
    for t in range(ranges.shape[0]):
        if ranges[t, 0] > ranges[t, 2]:
            continue
        for wy in range(ranges[t, 1] // wtiles_y, ranges[t, 3] // wtiles_y + 1):
            for wx in range(ranges[t, 0] // wtiles_x, ranges[t, 2] // wtiles_x + 1):
                counts[wy * nwx + wx + 1] += 1
    starts = np.cumsum(counts)
    fill = starts[:-1].copy()
    index = np.empty(starts[-1], np.int64)
    for t in range(ranges.shape[0]):
        if ranges[t, 0] > ranges[t, 2]:
            continue
        for wy in range(ranges[t, 1] // wtiles_y, ranges[t, 3] // wtiles_y + 1):
            for wx in range(ranges[t, 0] // wtiles_x, ranges[t, 2] // wtiles_x + 1):
                w = wy * nwx + wx
                index[fill[w]] = t
                fill[w] += 1
    return starts, index


@njit(cache=True, nogil=True, error_model="numpy")
def emit_window(zb, cb, win, tile, ntx, width):
    """The covered samples of a dense window z-buffer as fragments in key order.

    Parameters
    ----------
    zb, cb : numpy.ndarray, shape ((wy1 - wy0) * (wx1 - wx0),)
        Depth (``inf`` = empty) and colour of the window ``win``; a tiled
        window must be aligned to tiles.

    Returns
    -------
    keys (m,) uint64, depth (m,) float32, color (m,) uint32
    """
    wx0, wy0, wx1, wy1 = win[0], win[1], win[2], win[3]
    ww = wx1 - wx0
    m = 0
    for i in range(zb.shape[0]):
        if zb[i] < np.inf:
            m += 1
    keys = np.empty(m, np.uint64)
    dep = np.empty(m, np.float32)
    col = np.empty(m, np.uint32)
    n = 0
    if tile <= 0:
        for y in range(wy0, wy1):
            for x in range(wx0, wx1):
                li = (y - wy0) * ww + (x - wx0)
                if zb[li] < np.inf:
                    keys[n] = np.uint64(y * width + x)
                    dep[n] = zb[li]
                    col[n] = cb[li]
                    n += 1
        return keys, dep, col
    for ty in range(wy0 // tile, (wy1 + tile - 1) // tile):
        for tx in range(wx0 // tile, (wx1 + tile - 1) // tile):
            base = (ty * ntx + tx) * tile * tile
            for ly in range(tile):
                y = ty * tile + ly
                if y >= wy1:
                    break
                for lx in range(tile):
                    x = tx * tile + lx
                    if x >= wx1:
                        break
                    li = (y - wy0) * ww + (x - wx0)
                    if zb[li] < np.inf:
                        keys[n] = np.uint64(base + ly * tile + lx)
                        dep[n] = zb[li]
                        col[n] = cb[li]
                        n += 1
    return keys, dep, col


@njit(cache=True, nogil=True, error_model="numpy")
def mark_dirty(ranges, index, wt, dirty):
    """Flag the tiles of window ``wt = (tx0, ty0, tx1, ty1)`` (tile units,
    half-open) that triangles ``index`` may touch; ``dirty`` is
    ``(ty1 - ty0) * (tx1 - tx0)`` uint8, row-major."""
    nx = wt[2] - wt[0]
    for ii in range(index.shape[0]):
        t = index[ii]
        if ranges[t, 0] > ranges[t, 2]:
            continue
        for ty in range(max(ranges[t, 1], wt[1]), min(ranges[t, 3] + 1, wt[3])):
            for tx in range(max(ranges[t, 0], wt[0]), min(ranges[t, 2] + 1, wt[2])):
                dirty[(ty - wt[1]) * nx + (tx - wt[0])] = 1


@njit(cache=True, nogil=True, error_model="numpy")
def emit_dirty_tiles(zb, cb, win, wt, tile, ntx, dirty, ty_lo=-1, ty_hi=-1):
    """Fragments of the flagged tiles of a dense window z-buffer, in key order,
    clearing those tiles (depth back to ``inf``) and their flags.

    Parameters
    ----------
    zb, cb : numpy.ndarray, shape (wh * ww,)
        Window buffers; the window ``win = (x0, y0, x1, y1)`` (samples) starts
        on a tile corner and its rows are ``ww = x1 - x0`` samples wide.
    wt : (tx0, ty0, tx1, ty1)
        The window in tiles.
    dirty : numpy.ndarray, uint8
        Tile flags (see :func:`mark_dirty`).
    ty_lo, ty_hi : int
        Only tile rows ``ty_lo .. ty_hi - 1`` (default: the whole window).

    Returns
    -------
    keys (m,) uint64, depth (m,) float32, color (m,) uint32
    """
    wx0, wy0, wx1, wy1 = win[0], win[1], win[2], win[3]
    ww = wx1 - wx0
    nx = wt[2] - wt[0]
    r0 = wt[1] if ty_lo < 0 else max(ty_lo, wt[1])
    r1 = wt[3] if ty_hi < 0 else min(ty_hi, wt[3])
    m = 0
    for ty in range(r0, r1):
        for tx in range(wt[0], wt[2]):
            if dirty[(ty - wt[1]) * nx + (tx - wt[0])] == 0:
                continue
            for y in range(ty * tile, min((ty + 1) * tile, wy1)):
                row = (y - wy0) * ww - wx0
                for x in range(tx * tile, min((tx + 1) * tile, wx1)):
                    if zb[row + x] < np.inf:
                        m += 1
    keys = np.empty(m, np.uint64)
    dep = np.empty(m, np.float32)
    col = np.empty(m, np.uint32)
    n = 0
    for ty in range(r0, r1):
        for tx in range(wt[0], wt[2]):
            f = (ty - wt[1]) * nx + (tx - wt[0])
            if dirty[f] == 0:
                continue
            dirty[f] = 0
            base = (ty * ntx + tx) * tile * tile
            for y in range(ty * tile, min((ty + 1) * tile, wy1)):
                row = (y - wy0) * ww - wx0
                kb = base + (y - ty * tile) * tile - tx * tile
                for x in range(tx * tile, min((tx + 1) * tile, wx1)):
                    li = row + x
                    if zb[li] < np.inf:
                        keys[n] = np.uint64(kb + x)
                        dep[n] = zb[li]
                        col[n] = cb[li]
                        zb[li] = np.inf
                        n += 1
    return keys, dep, col


@njit(cache=True, nogil=True, error_model="numpy")
def strictly_increasing(keys):
    """True when ``keys`` has no equal or descending neighbours."""
    for i in range(1, keys.shape[0]):
        if keys[i] <= keys[i - 1]:
            return False
    return True


# --------------------------------------------------------------------------- Python front


_EMPTY_N = np.empty((0, 3, 3), np.float32)
_EMPTY_S = np.empty((0, 3), np.float32)
_GRAY = np.zeros((1, 3), np.uint8)


def _prep(tris, normals, scalars, lut, base):
    tris = np.ascontiguousarray(tris, np.float32).reshape(-1, 3, 3)
    vn = _EMPTY_N if normals is None else np.ascontiguousarray(normals, np.float32)
    sc = _EMPTY_S if scalars is None else np.ascontiguousarray(scalars, np.float32)
    lut = _GRAY if lut is None else np.ascontiguousarray(lut, np.uint8)
    base = np.asarray(base, np.float64).reshape(3)
    return tris, vn, sc, lut, base


class Shading:
    """Shading and colour parameters of a rasterisation (a plain picklable object).

    Parameters
    ----------
    eye : array (3,)
        Camera position (headlight position).
    forward : array (3,)
        Unit view direction (depth is measured along it).
    ortho : bool
        Orthographic camera: the light comes along ``forward``.
    ambient : float
        Ambient share of the intensity (``ambient + (1 - ambient) * |n.l|``).
    base : array (3,)
        Base colour, 0..255.
    lut : numpy.ndarray, shape (L, 3), uint8, optional
        Colormap table for ``color_mode`` :data:`COLOR_SCALAR` / :data:`COLOR_DEPTH`.
    color_mode : int
    vmin, vmax : float
        Range mapped onto the table.
    cull : {"none", "back", "front"}
        Skip triangles that face away from the eye ("back": clockwise on
        screen; front faces are counter-clockwise, as in OpenGL) or towards it.
    """

    def __init__(self, eye, forward, ortho=False, ambient=0.25, base=(200, 200, 200),
                 lut=None, color_mode=COLOR_BASE, vmin=0.0, vmax=1.0, cull="none"):
        self.eye = np.asarray(eye, np.float64).reshape(3)
        self.forward = np.asarray(forward, np.float64).reshape(3)
        self.ortho = bool(ortho)
        self.ambient = float(ambient)
        self.base = np.asarray(base, np.float64).reshape(3)
        self.lut = _GRAY if lut is None else np.ascontiguousarray(lut, np.uint8)
        self.color_mode = int(color_mode)
        self.vmin = float(vmin)
        self.vmax = float(vmax)
        if cull not in CULL_MODES:
            raise ValueError(f"cull: one of {sorted(CULL_MODES)}, got {cull!r}")
        self.cull = cull


def rasterize(tris, mvp, width, height, shading: Shading, normals=None, scalars=None,
              window=None, tile=0, order=None):
    """Rasterise triangles into fragments.

    Parameters
    ----------
    tris : numpy.ndarray, shape (n, 3, 3), float32
        World coordinates.
    mvp : numpy.ndarray, shape (4, 4)
        World to clip space.
    width, height : int
        Image size in samples.
    shading : Shading
    normals : numpy.ndarray, shape (n, 3, 3), optional
        Per-vertex normals.
    scalars : numpy.ndarray, shape (n, 3), optional
        Per-vertex scalar.
    window : (x0, y0, x1, y1), optional
        Only samples in this half-open window (default: the image).
    tile : int
        Key layout (see module doc); 0 = row-major.
    order : numpy.ndarray of int64, optional
        Indices of the triangles to draw (default: all).

    Returns
    -------
    keys : numpy.ndarray, shape (m,), uint64
    depth : numpy.ndarray, shape (m,), float32
    color : numpy.ndarray, shape (m,), uint32
    skipped : int
        Triangles with non-finite coordinates.
    """
    tris, vn, sc, lut, base = _prep(tris, normals, scalars, shading.lut, shading.base)
    win = np.array(window if window is not None else (0, 0, width, height), np.int64)
    order = np.arange(len(tris), dtype=np.int64) if order is None else order.astype(np.int64)
    ntx = -(-width // tile) if tile > 0 else 0
    z = np.empty(0, np.float32)
    c = np.empty(0, np.uint32)
    keys, dep, col, _, skipped = _raster(
        tris, vn, sc, order, np.asarray(mvp, np.float64), shading.eye, shading.forward,
        shading.ortho, int(width), int(height), win, shading.ambient, base, lut,
        shading.color_mode, shading.vmin, shading.vmax, MODE_EMIT, z, c, int(tile), ntx,
        max(1024, 4 * len(order)), CULL_MODES[shading.cull])
    return keys, dep, col, int(skipped)


def zbuffer_window(tris, mvp, width, height, shading: Shading, normals=None, scalars=None,
                   window=None, order=None, zb=None, cb=None):
    """Rasterise triangles straight into a dense z-buffer of a window.

    Parameters
    ----------
    (as :func:`rasterize`)
    zb, cb : numpy.ndarray, shape (wh * ww,), float32 / uint32, optional
        Buffers to update in place (default: new, empty ones).

    Returns
    -------
    zb : numpy.ndarray, shape (wh * ww,), float32
        Nearest depth per sample, ``inf`` where empty.
    cb : numpy.ndarray, shape (wh * ww,), uint32
        Its colour.
    fragments : int
        Fragments generated (before z-buffering).
    skipped : int
        Triangles with non-finite coordinates.
    """
    tris, vn, sc, lut, base = _prep(tris, normals, scalars, shading.lut, shading.base)
    win = np.array(window if window is not None else (0, 0, width, height), np.int64)
    npx = int((win[2] - win[0]) * (win[3] - win[1]))
    if zb is None:
        zb = np.full(npx, np.inf, np.float32)
        cb = np.zeros(npx, np.uint32)
    order = np.arange(len(tris), dtype=np.int64) if order is None else order.astype(np.int64)
    _, _, _, nfrag, skipped = _raster(
        tris, vn, sc, order, np.asarray(mvp, np.float64), shading.eye, shading.forward,
        shading.ortho, int(width), int(height), win, shading.ambient, base, lut,
        shading.color_mode, shading.vmin, shading.vmax, MODE_ZBUF, zb, cb, 0, 0, 0,
        CULL_MODES[shading.cull])
    return zb, cb, int(nfrag), int(skipped)


# --------------------------------------------------------------------------- combine / reduce


@njit(cache=True, nogil=True, error_model="numpy")
def _less(d1, c1, d2, c2):
    return d1 < d2 or (d1 == d2 and c1 < c2)


@njit(cache=True, nogil=True, error_model="numpy")
def nearest_per_key(keys, depth, color):
    """Z-buffer combine: index of the nearest fragment of every run of equal keys.

    Parameters
    ----------
    keys : numpy.ndarray, shape (n,), uint64, sorted
    depth : numpy.ndarray, shape (n,), float32
    color : numpy.ndarray, shape (n,), uint32

    Returns
    -------
    numpy.ndarray, shape (m,), int64
        One index per distinct key, in key order (ties: smaller colour).
    """
    n = keys.shape[0]
    out = np.empty(n, np.int64)
    m = 0
    i = 0
    while i < n:
        best = i
        j = i + 1
        while j < n and keys[j] == keys[i]:
            if _less(depth[j], color[j], depth[best], color[best]):
                best = j
            j += 1
        out[m] = best
        m += 1
        i = j
    return out[:m]


@njit(cache=True, nogil=True)
def knearest_per_key(keys, depth, color, k):
    """K-buffer combine: indices of the ``k`` nearest fragments of every key.

    Returns
    -------
    numpy.ndarray, shape (m,), int64
        In key order, and by (depth, colour) within a key.
    """
    n = keys.shape[0]
    out = np.empty(n, np.int64)
    m = 0
    i = 0
    while i < n:
        j = i + 1
        while j < n and keys[j] == keys[i]:
            j += 1
        seg = np.arange(i, j)
        sort_segment(seg, depth, color)
        for a in range(min(k, j - i)):
            out[m] = seg[a]
            m += 1
        i = j
    return out[:m]


@njit(cache=True, nogil=True, error_model="numpy")
def zbuffer_scatter(local, depth, color, zb, cb):
    """Z-buffer fragments at sample indices ``local`` into ``zb``/``cb`` in place."""
    for i in range(local.shape[0]):
        li = local[i]
        if _less(depth[i], color[i], zb[li], cb[li]):
            zb[li] = depth[i]
            cb[li] = color[i]


@njit(cache=True, nogil=True, error_model="numpy")
def opaque_rgba(zb, cb):
    """Premultiplied RGBA (0..1) of a z-buffer, shape (n,) -> (n, 4) float32;
    empty samples are transparent."""
    n = zb.shape[0]
    out = np.zeros((n, 4), np.float32)
    for i in range(n):
        if zb[i] < np.inf:
            c = cb[i]
            out[i, 0] = (c & 255) / 255.0
            out[i, 1] = ((c >> 8) & 255) / 255.0
            out[i, 2] = ((c >> 16) & 255) / 255.0
            out[i, 3] = 1.0
    return out


@njit(cache=True, nogil=True, inline="always")
def _straight_rgba(r, g, b, a, bg0, bg1, bg2, has_bg):
    """An averaged premultiplied sample (rounded to float32, as
    ``supersample_average`` stores it) to straight-alpha uint8, over the
    background ``bg0..bg2`` (0..255) when ``has_bg``. Scalars only: inlined, it
    costs no reference counting."""
    r = np.float64(np.float32(r))
    g = np.float64(np.float32(g))
    b = np.float64(np.float32(b))
    a = np.float64(np.float32(a))
    if has_bg:
        r = r + (1.0 - a) * (bg0 / 255.0)
        g = g + (1.0 - a) * (bg1 / 255.0)
        b = b + (1.0 - a) * (bg2 / 255.0)
        a = 1.0
    elif a > 0.0:
        r = r / a
        g = g / a
        b = b / a
    else:
        r = 0.0
        g = 0.0
        b = 0.0
    return (np.uint8(min(255.0, max(0.0, np.rint(r * 255.0)))),
            np.uint8(min(255.0, max(0.0, np.rint(g * 255.0)))),
            np.uint8(min(255.0, max(0.0, np.rint(b * 255.0)))),
            np.uint8(min(255.0, max(0.0, np.rint(a * 255.0)))))


@njit(cache=True, nogil=True)
def resolve_uint8(premult, side, k, th, tw, bg, has_bg):
    """Average ``k x k`` samples and convert to straight-alpha uint8 RGBA in one pass.

    Parameters
    ----------
    premult : numpy.ndarray, shape (side * side, 4), float32
        Premultiplied samples of a square tile, row-major.
    side : int
        Tile side in samples.
    k : int
        Supersampling factor.
    th, tw : int
        Output size in pixels (``th * k, tw * k <= side``).
    bg : numpy.ndarray, shape (3,), float64
        Background colour 0..255, composited when ``has_bg``.

    Returns
    -------
    numpy.ndarray, shape (th, tw, 4), uint8
        Same values as ``to_uint8_rgba(supersample_average(...), bg)``.
    """
    out = np.empty((th, tw, 4), np.uint8)
    inv = 1.0 / (k * k)
    for py in range(th):
        for px in range(tw):
            r = 0.0
            g = 0.0
            b = 0.0
            a = 0.0
            for sy in range(k):
                row = (py * k + sy) * side + px * k
                for sx in range(k):
                    i = row + sx
                    r += premult[i, 0]
                    g += premult[i, 1]
                    b += premult[i, 2]
                    a += premult[i, 3]
            out[py, px, 0], out[py, px, 1], out[py, px, 2], out[py, px, 3] = _straight_rgba(
                r * inv, g * inv, b * inv, a * inv, bg[0], bg[1], bg[2], has_bg)
    return out



@njit(cache=True, nogil=True)
def opaque_pixels(zb, cb, stride, k, th, tw, bg, has_bg):
    """A z-buffer straight to uint8 RGBA pixels: the bytes of
    ``resolve_uint8(opaque_rgba(zb, cb), ...)`` without the float samples between.

    Parameters
    ----------
    zb : numpy.ndarray, shape (n,), float32
        Depths, ``inf`` where empty; rows of ``stride`` samples.
    cb : numpy.ndarray, shape (n,), uint32
        Packed colours (red in the low byte).
    stride : int
        Samples per row of ``zb``/``cb``.
    k : int
        Supersampling factor.
    th, tw : int
        Output size in pixels (``tw * k <= stride``).
    bg : numpy.ndarray, shape (3,), float64
        Background colour 0..255, composited when ``has_bg``.

    Returns
    -------
    numpy.ndarray, shape (th, tw, 4), uint8
    """
    out = np.empty((th, tw, 4), np.uint8)
    if k == 1:  # a covered sample keeps its bytes; an empty one is the background or clear
        e0, e1, e2, e3 = _straight_rgba(0.0, 0.0, 0.0, 0.0, bg[0], bg[1], bg[2], has_bg)
        for py in range(th):
            row = py * stride
            for px in range(tw):
                i = row + px
                if zb[i] < np.inf:
                    c = cb[i]
                    out[py, px, 0] = c & 255
                    out[py, px, 1] = (c >> 8) & 255
                    out[py, px, 2] = (c >> 16) & 255
                    out[py, px, 3] = 255
                else:
                    out[py, px, 0] = e0
                    out[py, px, 1] = e1
                    out[py, px, 2] = e2
                    out[py, px, 3] = e3
        return out
    inv = 1.0 / (k * k)
    for py in range(th):
        for px in range(tw):
            r = 0.0
            g = 0.0
            b = 0.0
            a = 0.0
            for sy in range(k):
                row = (py * k + sy) * stride + px * k
                for sx in range(k):
                    i = row + sx
                    if zb[i] < np.inf:
                        c = cb[i]
                        r += np.float32((c & 255) / 255.0)
                        g += np.float32(((c >> 8) & 255) / 255.0)
                        b += np.float32(((c >> 16) & 255) / 255.0)
                        a += 1.0
            out[py, px, 0], out[py, px, 1], out[py, px, 2], out[py, px, 3] = _straight_rgba(
                r * inv, g * inv, b * inv, a * inv, bg[0], bg[1], bg[2], has_bg)
    return out

def supersample_average(img: np.ndarray, k: int) -> np.ndarray:
    """Average ``k x k`` blocks of samples.

    Parameters
    ----------
    img : numpy.ndarray, shape (h * k, w * k, c), float
        Premultiplied samples.

    Returns
    -------
    numpy.ndarray, shape (h, w, c), float32
    """
    if k == 1:
        return img.astype(np.float32, copy=False)
    hk, wk, c = img.shape
    return img.reshape(hk // k, k, wk // k, k, c).mean(axis=(1, 3), dtype=np.float64) \
        .astype(np.float32)


def to_uint8_rgba(premult: np.ndarray, background=None) -> np.ndarray:
    """Premultiplied float RGBA (0..1) to straight-alpha uint8 RGBA.

    Parameters
    ----------
    premult : numpy.ndarray, shape (..., 4)
    background : (r, g, b) 0..255, optional
        Composite over this opaque colour instead of leaving transparency.
    """
    p = premult.astype(np.float64)
    a = p[..., 3:4]
    if background is not None:
        bg = np.asarray(background, np.float64) / 255.0
        rgb = p[..., :3] + (1.0 - a) * bg
        alpha = np.ones_like(a)
    else:
        rgb = np.divide(p[..., :3], a, out=np.zeros_like(p[..., :3]), where=a > 0)
        alpha = a
    out = np.concatenate([rgb, alpha], axis=-1)
    return np.clip(np.rint(out * 255.0), 0, 255).astype(np.uint8)
