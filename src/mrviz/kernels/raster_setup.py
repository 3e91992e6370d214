"""The rasteriser's vertex stage and triangle setup: many triangles at once.

A *sub-batch* of at most :data:`VCH` triangles is set up in one loop over the
triangles that LLVM vectorises (float64 lanes), from structure-of-arrays rows
of one flat scratch array ``F`` (row ``r`` of triangle ``k`` is
``F[r * ST + k]``): the world coordinates are copied in as rows (the one
scalar loop), then every triangle is transformed, snapped, tested and set up
with no branches and no indirect reads:

* clip coordinates, outcodes (near plane, guard band), the fixed-point vertices
  (:func:`mrviz.kernels.edges.snap_x` in floating point: whole numbers);
* the candidate box of sample centres inside the window, the signed area,
  culling, and the one-sample test of a box of one sample;
* the edges with their top-left biases (:func:`mrviz.kernels.edges.triangle_setup`
  in float64, exact for boxes under ``2**18`` samples: every product of
  fixed-point differences is then below ``2**53``);
* the face-normal headlight colour, the depth range and the screen-affine
  planes of ``1/w`` and ``depth/w`` (:func:`plane3`).

Each triangle gets a state (:data:`DROP`, :data:`DRAW`, :data:`GENERAL`,
:data:`NONFINITE`); the drawing kernels (:mod:`mrviz.kernels.raster_draw`) read
the rows of the ``DRAW`` ones. ``GENERAL`` triangles (crossing the near plane
or the guard band, or too large for the float64 setup) take the exact int64
path with clipping.

The sample depth of every path is :func:`sample_depth` of the same plane rows,
so a sample has the same depth bytes whichever kernel draws it.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mrviz.kernels import edges as E
from mrviz.kernels.edges import HALF, SUB

VCH = 512  # triangles per sub-batch
ST = VCH + 24  # row stride of F: not a multiple of 4 KiB (rows would alias in the store buffer)

# rows of F
R_W = 0  # 9 rows: world x, y, z of vertex 0, 1, 2
R_N = 9  # 9 rows: per-vertex normals (when given)
R_X = 18  # 3 rows: fixed-point x of the vertices (whole numbers), original order
R_Y = 21  # 3 rows: fixed-point y
R_Q = 24  # 3 rows: 1 / w of the vertices
R_D = 27  # 3 rows: eye depth of the vertices
R_I = 30  # 3 rows: headlight intensity of the vertices (all the face's without normals)
R_STATE = 33  # DROP, DRAW, GENERAL, NONFINITE
R_BOX = 34  # 4 rows: xlo, ylo (first candidate sample), w, h (candidates per row, rows)
R_C = 38  # 3 rows: biased edge values at sample (xlo, ylo), edges of the clockwise order
R_EX = 41  # 3 rows: their steps per sample in x
R_EY = 44  # 3 rows: in y
R_REF = 47  # 2 rows: reference sample xr, yr of the planes
R_QP = 49  # 9 rows: planes of 1/w, depth/w and intensity/w: value at the reference
#            sample, d/dx, d/dy
R_Z = 58  # 2 rows: depth range zlo, zhi (float32 values)
R_COL = 60  # face colour (the packed uint32's bits as an int32)
R_EXT = 61  # the triangle's extent: the larger side of its box, in whole samples, unclipped
NROWS = 62

DROP, DRAW, GENERAL, NONFINITE = 0, 1, 2, 3
CULL_NONE, CULL_BACK, CULL_FRONT = 0, 1, 2
#: Boxes this wide or tall (samples) or more take the GENERAL path: below it the
#: float64 edge setup is exact.
BIG = 1 << 18

# P, the float parameters of a call
P_MVP = 0  # 16: world to clip, row-major
P_EYE = 16  # 3
P_FWD = 19  # 3
P_HW = 22  # width * SUB / 2
P_HH = 23  # height * SUB / 2
P_G = 24  # guard band (edges.guard_band)
P_AMB = 25  # ambient share
P_BASE = 26  # 3: base colour 0..255
P_ORTHO = 29  # 1.0 for an orthographic camera
NP = 30


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def pack(r, g, b, inten):
    """Opaque packed colour of ``(r, g, b) * inten`` (``r | g << 8 | b << 16 | 255 << 24``)."""
    inten = min(inten, 256.0)  # int32 casts (which vectorise) without overflow
    ri = min(255, np.int32(r * inten + 0.5))
    gi = min(255, np.int32(g * inten + 0.5))
    bi = min(255, np.int32(b * inten + 0.5))
    return np.uint32(ri | (gi << 8) | (bi << 16) | (255 << 24))


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def plane3(a0, a1, a2, fx1, fy1, fx2, fy2, inv_d, ox, oy):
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
def row_planes(qr, qy, pr, py, fy):
    """The ``1/w`` and ``depth/w`` planes at the start of a row ``fy`` rows below
    the reference sample, as float32 (the first half of :func:`sample_depth`)."""
    return np.float32(qr + qy * fy), np.float32(pr + py * fy)


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def sample_depth(p32, px32, q32, qx32, fx, flo, fhi):
    """Depth of a sample ``fx`` (float32) samples along a row from the row's
    values ``p32`` (depth/w) and ``q32`` (1/w), steps ``px32, qx32`` per sample,
    clamped to the triangle's range: float32 throughout (8 lanes a vector), the
    one formula of every path."""
    return min(max((p32 + px32 * fx) / (q32 + qx32 * fx), flo), fhi)


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def headlight(ax, ay, az, alen, lx, ly, lz, ambient, per_vertex):
    """Two-sided Lambert plus ambient of normal ``a`` (length ``alen``) and light
    direction ``l``.

    A face's light divides by ``sqrt(|a|^2 |l|^2)``, a vertex's by ``|a| |l|``
    with ``|a|`` of its float32 normal (``alen``): the roundings of earlier
    renders, whose bytes the images keep."""
    ll2 = lx * lx + ly * ly + lz * lz
    den = alen * np.sqrt(ll2) if per_vertex else np.sqrt((ax * ax + ay * ay + az * az) * ll2)
    lam = abs(ax * lx + ay * ly + az * lz) / den if ll2 > 0.0 else 1.0
    return ambient + (1.0 - ambient) * lam


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _edge(xa, ya, xb, yb, px, py):
    """Biased edge value of the edge ``a -> b`` at ``(px, py)`` and its steps
    (top-left rule as :func:`mrviz.kernels.edges.triangle_setup`), float64."""
    dx = xb - xa
    dy = yb - ya
    tl = (dy < 0.0) | ((dy == 0.0) & (dx > 0.0))
    c = dx * (py - ya) - dy * (px - xa) + (0.0 if tl else -1.0)
    return c, -dy * SUB, dx * SUB


@njit(cache=True, nogil=True, error_model="numpy")
def load_batch(tris, vnorm, has_vn, order, use_order, o0, m, F):
    """Copy the world coordinates (and the normals, when ``has_vn``) of
    triangles ``order[o0:o0 + m]`` (or ``o0 .. o0 + m - 1`` when not
    ``use_order``) into rows ``R_W`` (``R_N``) of ``F``."""
    for k in range(m):
        t = order[o0 + k] if use_order else o0 + k
        for j in range(9):
            F[j * ST + k] = tris[t, j // 3, j % 3]
        if has_vn:
            for j in range(9):
                F[(R_N + j) * ST + k] = vnorm[t, j // 3, j % 3]


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _light(x, y, z, bx, by, bz, cx, cy, cz, e, f, ortho, amb, has_vn, nx, ny, nz, nn):
    """Headlight intensity at vertex ``(x, y, z)`` of normal ``b`` (when ``has_vn``;
    else the face normal ``n`` lit from the centroid ``c``): the light from the
    eye ``e``, or along the view axis ``f`` for an orthographic camera; the face
    normal where ``b`` is zero or not finite."""
    lx = -f[0] if ortho else e[0] - (x if has_vn else cx)
    ly = -f[1] if ortho else e[1] - (y if has_vn else cy)
    lz = -f[2] if ortho else e[2] - (z if has_vn else cz)
    bx = bx if has_vn else nx
    by = by if has_vn else ny
    bz = bz if has_vn else nz
    b32x, b32y, b32z = np.float32(bx), np.float32(by), np.float32(bz)
    bl = float(np.sqrt(b32x * b32x + b32y * b32y + b32z * b32z))
    good = (bl > 0.0) & np.isfinite(bl)
    return headlight(bx if good else nx, by if good else ny, bz if good else nz,
                     bl if good else np.sqrt(nn), lx, ly, lz, amb, has_vn)


@njit(cache=True, nogil=True, error_model="numpy")
def setup_batch(F, m, P, has_vn, wx0, wy0, wx1, wy1, cull):
    """Transform, snap, test and set up the ``m`` triangles of rows ``R_W``
    (one loop without branches, vectorised): every other row of ``F``.

    A triangle is ``DRAW`` when it lies inside the guard band and in front of
    the near plane, has a non-zero area and world normal, is not culled, has a
    candidate sample in the window and, if that is its only one, covers it.
    (Indices are unsigned, ``k + row * ST``: numba checks signed indices for
    wrap-around, which stops vectorisation.)
    """
    m00, m01, m02, m03 = P[0], P[1], P[2], P[3]
    m10, m11, m12, m13 = P[4], P[5], P[6], P[7]
    m20, m21, m22, m23 = P[8], P[9], P[10], P[11]
    m30, m31, m32, m33 = P[12], P[13], P[14], P[15]
    ex, ey, ez = P[P_EYE], P[P_EYE + 1], P[P_EYE + 2]
    fx, fy, fz = P[P_FWD], P[P_FWD + 1], P[P_FWD + 2]
    hw, hh, g, amb = P[P_HW], P[P_HH], P[P_G], P[P_AMB]
    b0, b1, b2 = P[P_BASE], P[P_BASE + 1], P[P_BASE + 2]
    ortho = P[P_ORTHO] != 0.0
    eye = (ex, ey, ez)
    fwd = (fx, fy, fz)
    fwx0, fwy0 = float(wx0), float(wy0)
    fwx1, fwy1 = float(wx1 - 1), float(wy1 - 1)
    inv = 1.0 / SUB
    back = cull == CULL_BACK
    front = cull == CULL_FRONT
    for j in range(m):
        k = np.uint64(j)
        # world normal (zero: a degenerate triangle, not drawn) and centroid
        x0, y0, z0 = F[k], F[k + np.uint64(ST)], F[k + np.uint64(2 * ST)]
        x1, y1, z1 = F[k + np.uint64(3 * ST)], F[k + np.uint64(4 * ST)], F[k + np.uint64(5 * ST)]
        x2, y2, z2 = F[k + np.uint64(6 * ST)], F[k + np.uint64(7 * ST)], F[k + np.uint64(8 * ST)]
        ux, uy, uz = x1 - x0, y1 - y0, z1 - z0
        vx, vy, vz = x2 - x0, y2 - y0, z2 - z0
        nx = uy * vz - uz * vy
        ny = uz * vx - ux * vz
        nz = ux * vy - uy * vx
        nn = nx * nx + ny * ny + nz * nz
        # the vertex normals (rows of garbage without them, never used), read before
        # any row is written: a read after a write of the same iteration defeats
        # LLVM's dependence analysis ("unknown data dependence"): no vectorisation
        a0x, a0y, a0z = F[k + np.uint64(R_N * ST)], F[k + np.uint64((R_N + 1) * ST)], \
            F[k + np.uint64((R_N + 2) * ST)]
        a1x, a1y, a1z = F[k + np.uint64((R_N + 3) * ST)], F[k + np.uint64((R_N + 4) * ST)], \
            F[k + np.uint64((R_N + 5) * ST)]
        a2x, a2y, a2z = F[k + np.uint64((R_N + 6) * ST)], F[k + np.uint64((R_N + 7) * ST)], \
            F[k + np.uint64((R_N + 8) * ST)]
        sx = x0 + x1 + x2
        sy = y0 + y1 + y2
        sz = z0 + z1 + z2
        # per vertex: clip coordinates, outcodes, snapped position, 1/w and eye depth
        code_and = 31
        code_or = 0
        for v in range(3):
            x = F[k + np.uint64((3 * v) * ST)]
            y = F[k + np.uint64((3 * v + 1) * ST)]
            z = F[k + np.uint64((3 * v + 2) * ST)]
            cx = m00 * x + m01 * y + m02 * z + m03
            cy = m10 * x + m11 * y + m12 * z + m13
            cz = m20 * x + m21 * y + m22 * z + m23
            cw = m30 * x + m31 * y + m32 * z + m33
            code = E.outcode(cx, cy, cz + cw, cw, g)
            code_and &= code
            code_or |= code
            q = 1.0 / cw
            F[k + np.uint64((R_X + v) * ST)] = np.rint((cx * q + 1.0) * hw)
            F[k + np.uint64((R_Y + v) * ST)] = np.rint((1.0 - cy * q) * hh)
            F[k + np.uint64((R_Q + v) * ST)] = q
            F[k + np.uint64((R_D + v) * ST)] = (x - ex) * fx + (y - ey) * fy + (z - ez) * fz
        # headlight (from the face's centroid, the vertex with normals, or along the
        # view axis; on the vertex normal where it is non-zero and finite)
        ctx, cty, ctz = sx / 3.0, sy / 3.0, sz / 3.0  # the centroid
        F[k + np.uint64(R_I * ST)] = _light(x0, y0, z0, a0x, a0y, a0z, ctx, cty, ctz, eye, fwd,
                                            ortho, amb, has_vn, nx, ny, nz, nn)
        F[k + np.uint64((R_I + 1) * ST)] = _light(x1, y1, z1, a1x, a1y, a1z, ctx, cty, ctz, eye,
                                                  fwd, ortho, amb, has_vn, nx, ny, nz, nn)
        F[k + np.uint64((R_I + 2) * ST)] = _light(x2, y2, z2, a2x, a2y, a2z, ctx, cty, ctz, eye,
                                                  fwd, ortho, amb, has_vn, nx, ny, nz, nn)
        fin = np.isfinite(sx + sy + sz)
        X0, X1, X2 = F[k + np.uint64(R_X * ST)], F[k + np.uint64((R_X + 1) * ST)], \
            F[k + np.uint64((R_X + 2) * ST)]
        Y0, Y1, Y2 = F[k + np.uint64(R_Y * ST)], F[k + np.uint64((R_Y + 1) * ST)], \
            F[k + np.uint64((R_Y + 2) * ST)]
        # candidate box: first and last sample centre (as edges.bbox_samples), window
        minx = min(X0, min(X1, X2))
        maxx = max(X0, max(X1, X2))
        miny = min(Y0, min(Y1, Y2))
        maxy = max(Y0, max(Y1, Y2))
        xlo = max(fwx0, np.ceil((minx - HALF) * inv))
        xhi = min(fwx1, np.floor((maxx - HALF) * inv))
        ylo = max(fwy0, np.ceil((miny - HALF) * inv))
        yhi = min(fwy1, np.floor((maxy - HALF) * inv))
        boxed = (xlo <= xhi) & (ylo <= yhi)
        big = (maxx - minx >= BIG * SUB) | (maxy - miny >= BIG * SUB)
        area = (X1 - X0) * (Y2 - Y0) - (Y1 - Y0) * (X2 - X0)
        # edges of the clockwise order (vertices 1 and 2 swapped when area < 0)
        neg = area < 0.0
        sx1 = X2 if neg else X1
        sy1 = Y2 if neg else Y1
        sx2 = X1 if neg else X2
        sy2 = Y1 if neg else Y2
        px = xlo * SUB + HALF
        py = ylo * SUB + HALF
        ec0, ex0, ey0 = _edge(sx1, sy1, sx2, sy2, px, py)
        ec1, ex1, ey1 = _edge(sx2, sy2, X0, Y0, px, py)
        ec2, ex2, ey2 = _edge(X0, Y0, sx1, sy1, px, py)
        one = (xlo == xhi) & (ylo == yhi)
        covers = (ec0 >= 0.0) & (ec1 >= 0.0) & (ec2 >= 0.0)
        culled = (back & (area > 0.0)) | (front & (area < 0.0))
        live = boxed & (area != 0.0) & (nn != 0.0) & (culled == False) & (  # noqa: E712
            covers | (one == False))  # noqa: E712
        st = DRAW if live else DROP
        st = GENERAL if (((code_or != 0) | big) & (nn != 0.0)) else st
        st = DROP if code_and != 0 else st
        st = NONFINITE if (fin == False) else st  # noqa: E712
        # planes of 1/w, depth/w and intensity/w (original vertex order)
        i0 = F[k + np.uint64(R_I * ST)]
        drawn = (st == DRAW) | (st == GENERAL)
        i0 = i0 if drawn & np.isfinite(i0) else 0.0  # keep NaN out of the integer casts
        q0, q1, q2 = F[k + np.uint64(R_Q * ST)], F[k + np.uint64((R_Q + 1) * ST)], \
            F[k + np.uint64((R_Q + 2) * ST)]
        d0, d1, d2 = F[k + np.uint64(R_D * ST)], F[k + np.uint64((R_D + 1) * ST)], \
            F[k + np.uint64((R_D + 2) * ST)]
        xr = np.floor(X0 * inv)
        yr = np.floor(Y0 * inv)
        gx1, gy1 = X1 - X0, Y1 - Y0
        gx2, gy2 = X2 - X0, Y2 - Y0
        inv_d = 1.0 / area
        ox = xr * SUB + HALF - X0
        oy = yr * SUB + HALF - Y0
        qr, qx, qy = plane3(q0, q1, q2, gx1, gy1, gx2, gy2, inv_d, ox, oy)
        pr, ppx, ppy = plane3(d0 * q0, d1 * q1, d2 * q2, gx1, gy1, gx2, gy2, inv_d, ox, oy)
        ir, ix, iy = plane3(i0 * q0, F[k + np.uint64((R_I + 1) * ST)] * q1,
                            F[k + np.uint64((R_I + 2) * ST)] * q2, gx1, gy1, gx2, gy2, inv_d,
                            ox, oy)
        F[k + np.uint64(R_STATE * ST)] = st
        F[k + np.uint64(R_BOX * ST)] = xlo
        F[k + np.uint64((R_BOX + 1) * ST)] = ylo
        F[k + np.uint64((R_BOX + 2) * ST)] = xhi - xlo + 1.0
        F[k + np.uint64((R_BOX + 3) * ST)] = yhi - ylo + 1.0
        F[k + np.uint64(R_C * ST)] = ec0
        F[k + np.uint64((R_C + 1) * ST)] = ec1
        F[k + np.uint64((R_C + 2) * ST)] = ec2
        F[k + np.uint64(R_EX * ST)] = ex0
        F[k + np.uint64((R_EX + 1) * ST)] = ex1
        F[k + np.uint64((R_EX + 2) * ST)] = ex2
        F[k + np.uint64(R_EY * ST)] = ey0
        F[k + np.uint64((R_EY + 1) * ST)] = ey1
        F[k + np.uint64((R_EY + 2) * ST)] = ey2
        F[k + np.uint64(R_REF * ST)] = xr
        F[k + np.uint64((R_REF + 1) * ST)] = yr
        F[k + np.uint64(R_QP * ST)] = qr
        F[k + np.uint64((R_QP + 1) * ST)] = qx
        F[k + np.uint64((R_QP + 2) * ST)] = qy
        F[k + np.uint64((R_QP + 3) * ST)] = pr
        F[k + np.uint64((R_QP + 4) * ST)] = ppx
        F[k + np.uint64((R_QP + 5) * ST)] = ppy
        F[k + np.uint64((R_QP + 6) * ST)] = ir
        F[k + np.uint64((R_QP + 7) * ST)] = ix
        F[k + np.uint64((R_QP + 8) * ST)] = iy
        F[k + np.uint64(R_Z * ST)] = float(np.float32(min(d0, min(d1, d2))))
        F[k + np.uint64((R_Z + 1) * ST)] = float(np.float32(max(d0, max(d1, d2))))
        # the colour's bits as a signed int32: that conversion vectorises
        F[k + np.uint64(R_COL * ST)] = float(np.int32(pack(b0, b1, b2, i0)))
        F[k + np.uint64(R_EXT * ST)] = np.ceil(max(maxx - minx, maxy - miny) * inv)
