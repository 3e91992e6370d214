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


@njit(cache=True, inline="always")
def _color(depth, inten, s, smode, lut, base, smin, sinv):
    if smode == COLOR_BASE:
        r, g, b = base[0], base[1], base[2]
    else:
        v = s if smode == COLOR_SCALAR else depth
        t = (v - smin) * sinv
        if not (t > 0.0):  # also catches NaN
            t = 0.0
        elif t > 1.0:
            t = 1.0
        i = int(t * (lut.shape[0] - 1) + 0.5)
        r, g, b = float(lut[i, 0]), float(lut[i, 1]), float(lut[i, 2])
    ri = min(255, int(r * inten + 0.5))
    gi = min(255, int(g * inten + 0.5))
    bi = min(255, int(b * inten + 0.5))
    return np.uint32(ri | (gi << 8) | (bi << 16) | (255 << 24))


@njit(cache=True, inline="always")
def _fill(sx, sy, att, win, mode, zb, cb, keys, dep, col, n, tile, ntx, width,
          smode, lut, base, smin, sinv, flat, cflat):
    """Rasterise one snapped screen triangle along exact spans; returns the new
    fragment count.

    ``sx, sy``: (3,) int64 fixed-point vertices; ``att``: (3, 4) float64
    ``[1/w, d/w, I/w, s/w]`` per vertex. With ``flat`` every fragment has the
    colour ``cflat``. Attributes are interpolated perspective-correctly from
    the exact integer edge values: ``a = sum(e_i a_i / w_i) / sum(e_i / w_i)``.
    """
    (area, xlo, xhi, ylo, yhi, c0, c1, c2, ex0, ex1, ex2, ey0, ey1, ey2,
     b0, b1, b2) = E.triangle_setup(sx[0], sy[0], sx[1], sy[1], sx[2], sy[2],
                                    win[0], win[1], win[2], win[3])
    if area == 0 or xlo > xhi or ylo > yhi:
        return n
    i1, i2 = (1, 2) if area > 0 else (2, 1)
    q0, q1, q2 = att[0, 0], att[i1, 0], att[i2, 0]
    d0, d1, d2 = att[0, 1], att[i1, 1], att[i2, 1]
    c0_, c1_, c2_ = att[0, 2], att[i1, 2], att[i2, 2]
    s0, s1, s2 = att[0, 3], att[i1, 3], att[i2, 3]
    v0, v1, v2 = E.inv_step(ex0), E.inv_step(ex1), E.inv_step(ex2)
    nx = xhi - xlo + 1
    wx0 = win[0]
    wy0 = win[1]
    ww = win[2] - win[0]
    for y in range(ylo, yhi + 1):
        a, b = E.row_span(c0, c1, c2, ex0, ex1, ex2, v0, v1, v2, nx)
        for i in range(a, b):
            x = xlo + i
            l0 = float(c0 - b0 + i * ex0)
            l1 = float(c1 - b1 + i * ex1)
            l2 = float(c2 - b2 + i * ex2)
            if flat:
                fd = np.float32((l0 * d0 + l1 * d1 + l2 * d2) / (l0 * q0 + l1 * q1 + l2 * q2))
                c = cflat
            else:
                iq = 1.0 / (l0 * q0 + l1 * q1 + l2 * q2)
                depth = (l0 * d0 + l1 * d1 + l2 * d2) * iq
                inten = (l0 * c0_ + l1 * c1_ + l2 * c2_) * iq
                s = (l0 * s0 + l1 * s1 + l2 * s2) * iq if smode == COLOR_SCALAR else 0.0
                c = _color(depth, inten, s, smode, lut, base, smin, sinv)
                fd = np.float32(depth)
            if mode == MODE_ZBUF:
                li = (y - wy0) * ww + (x - wx0)
                if fd < zb[li] or (fd == zb[li] and c < cb[li]):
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
        c0 += ey0
        c1 += ey1
        c2 += ey2
    return n


@njit(cache=True)
def _fill_call(sx, sy, att, win, mode, zb, cb, keys, dep, col, n, tile, ntx, width,
               smode, lut, base, smin, sinv, flat, cflat):
    """:func:`_fill` as a real call (keeps :func:`_raster` small and quick to load)."""
    return _fill(sx, sy, att, win, mode, zb, cb, keys, dep, col, n, tile, ntx, width,
                 smode, lut, base, smin, sinv, flat, cflat)


@njit(cache=True, inline="always")
def _reserve(tsx, tsy, win, keys, dep, col, n):
    """Grow the fragment arrays to hold the triangle's bounding box."""
    bw = max(tsx[0], max(tsx[1], tsx[2])) - min(tsx[0], min(tsx[1], tsx[2]))
    bh = max(tsy[0], max(tsy[1], tsy[2])) - min(tsy[0], min(tsy[1], tsy[2]))
    bound = min(bw // SUB + 2, win[2] - win[0]) * min(bh // SUB + 2, win[3] - win[1])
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


@njit(cache=True, inline="always")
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


@njit(cache=True)
def _raster(tris, vnorm, scal, order, mvp, eye, fwd, ortho, width, height, win,
            ambient, base, lut, smode, smin, smax, mode, zb, cb, tile, ntx, cap):
    cap = max(cap, 16) if mode == MODE_EMIT else 0
    keys = np.empty(cap, np.uint64)
    dep = np.empty(cap, np.float32)
    col = np.empty(cap, np.uint32)
    n = 0
    nskip = 0
    g = E.guard_band(width, height)
    sinv = 1.0 / (smax - smin) if smax > smin else 0.0
    has_vn = vnorm.shape[0] == tris.shape[0] and tris.shape[0] > 0
    has_s = scal.shape[0] == tris.shape[0] and tris.shape[0] > 0
    v = np.empty((3, 3))
    poly = np.empty((9, NATTR))
    tmp = np.empty((9, NATTR))
    sx = np.empty(9, np.int64)
    sy = np.empty(9, np.int64)
    att = np.empty((9, 4))
    tsx = np.empty(3, np.int64)
    tsy = np.empty(3, np.int64)
    tat = np.empty((3, 4))
    stage = 2048
    st_x = np.empty((stage, 3), np.int64)
    st_y = np.empty((stage, 3), np.int64)
    st_a = np.zeros((stage, 3, 4))
    st_c = np.empty(stage, np.uint32)
    ns = 0
    hw = 0.5 * width * SUB
    hh = 0.5 * height * SUB
    wx0, wy0, wx1, wy1 = win[0], win[1], win[2], win[3]
    for oi in range(order.shape[0]):
        t = order[oi]
        ok = True
        for i in range(3):
            for j in range(3):
                v[i, j] = tris[t, i, j]
            if not (np.isfinite(v[i, 0]) and np.isfinite(v[i, 1]) and np.isfinite(v[i, 2])):
                ok = False
        if not ok:
            nskip += 1
            continue
        # clip coordinates and outcodes (near plane, guard band)
        inside_all = True
        and_code = 31
        for i in range(3):
            row = poly[i]
            for r in range(4):
                row[r] = (mvp[r, 0] * v[i, 0] + mvp[r, 1] * v[i, 1] + mvp[r, 2] * v[i, 2]
                          + mvp[r, 3])
            x, y, z, w = row[0], row[1], row[2], row[3]
            code = 0
            if z + w < 0.0:
                code |= 1
            if g * w - x < 0.0:
                code |= 2
            if g * w + x < 0.0:
                code |= 4
            if g * w - y < 0.0:
                code |= 8
            if g * w + y < 0.0:
                code |= 16
            if code != 0:
                inside_all = False
            and_code &= code
        if and_code != 0:
            continue  # wholly outside one plane
        if inside_all:
            # fast rejection of triangles that cover no sample centre of the window
            minx = np.inf
            maxx = -np.inf
            miny = np.inf
            maxy = -np.inf
            for i in range(3):
                iw = 1.0 / poly[i, 3]
                att[i, 0] = iw
                px = np.rint((poly[i, 0] * iw + 1.0) * hw)
                py = np.rint((1.0 - poly[i, 1] * iw) * hh)
                sx[i] = np.int64(px)
                sy[i] = np.int64(py)
                minx = min(minx, px)
                maxx = max(maxx, px)
                miny = min(miny, py)
                maxy = max(maxy, py)
            xlo = max(wx0, -((HALF - np.int64(minx)) >> SUB_BITS))
            xhi = min(wx1 - 1, (np.int64(maxx) - HALF) >> SUB_BITS)
            if xlo > xhi:
                continue
            ylo = max(wy0, -((HALF - np.int64(miny)) >> SUB_BITS))
            yhi = min(wy1 - 1, (np.int64(maxy) - HALF) >> SUB_BITS)
            if ylo > yhi:
                continue
            if xlo == xhi and ylo == yhi and not E.covers(sx[0], sy[0], sx[1], sy[1], sx[2], sy[2],
                                                            xlo, ylo):
                continue  # the one candidate sample is outside (common for tiny triangles)
        ex, ey, ez = v[1, 0] - v[0, 0], v[1, 1] - v[0, 1], v[1, 2] - v[0, 2]
        fx, fy, fz = v[2, 0] - v[0, 0], v[2, 1] - v[0, 1], v[2, 2] - v[0, 2]
        nx = ey * fz - ez * fy
        ny = ez * fx - ex * fz
        nz = ex * fy - ey * fx
        nn = nx * nx + ny * ny + nz * nz
        if nn == 0.0:
            continue
        for i in range(3):
            poly[i, 4] = ((v[i, 0] - eye[0]) * fwd[0] + (v[i, 1] - eye[1]) * fwd[1]
                          + (v[i, 2] - eye[2]) * fwd[2])
            poly[i, 6] = scal[t, i] if has_s else 0.0
        _shade(v, t, vnorm, has_vn, nx, ny, nz, nn, eye, fwd, ortho, ambient, poly)
        flat = smode == COLOR_BASE and not has_vn
        cflat = _color(0.0, poly[0, 5], 0.0, COLOR_BASE, lut, base, smin, sinv)
        m = 3
        if not inside_all:
            m = E.clip_polygon(poly, m, tmp, g)
            if m < 3:
                continue
            for i in range(m):
                iw = 1.0 / poly[i, 3]
                att[i, 0] = iw
                sx[i] = E.snap_x(poly[i, 0], iw, hw)
                sy[i] = E.snap_y(poly[i, 1], iw, hh)
        for i in range(m):
            iw = att[i, 0]
            att[i, 1] = poly[i, 4] * iw
            att[i, 2] = poly[i, 5] * iw
            att[i, 3] = poly[i, 6] * iw
        if m == 3 and flat and mode == MODE_ZBUF:
            # stage it: a tight loop over staged triangles rasterises much faster
            for i in range(3):
                st_x[ns, i] = sx[i]
                st_y[ns, i] = sy[i]
                st_a[ns, i, 0] = att[i, 0]
                st_a[ns, i, 1] = att[i, 1]
            st_c[ns] = cflat
            ns += 1
            if ns == st_c.shape[0]:
                n = _fill_staged(st_x, st_y, st_a, st_c, ns, win, zb, cb, n, lut, base)
                ns = 0
            continue
        if m == 3:
            if mode == MODE_EMIT:
                keys, dep, col = _reserve(sx, sy, win, keys, dep, col, n)
            n = _fill_call(sx, sy, att, win, mode, zb, cb, keys, dep, col, n, tile, ntx,
                           width, smode, lut, base, smin, sinv, flat, cflat)
            continue
        for k in range(1, m - 1):
            for j in range(3):
                src = 0 if j == 0 else k + j - 1
                tsx[j] = sx[src]
                tsy[j] = sy[src]
                tat[j, :] = att[src, :]
            if mode == MODE_EMIT:
                keys, dep, col = _reserve(tsx, tsy, win, keys, dep, col, n)
            n = _fill_call(tsx, tsy, tat, win, mode, zb, cb, keys, dep, col, n, tile, ntx,
                           width, smode, lut, base, smin, sinv, flat, cflat)
    if ns:
        n = _fill_staged(st_x, st_y, st_a, st_c, ns, win, zb, cb, n, lut, base)
    if mode == MODE_EMIT:
        return keys[:n], dep[:n], col[:n], n, nskip
    return keys, dep, col, n, nskip


@njit(cache=True)
def _fill_staged(st_x, st_y, st_a, st_c, ns, win, zb, cb, n, lut, base):
    """Z-buffer ``ns`` staged flat-coloured triangles."""
    empty_k = np.empty(0, np.uint64)
    empty_d = np.empty(0, np.float32)
    empty_c = np.empty(0, np.uint32)
    for t in range(ns):
        n = _fill(st_x[t], st_y[t], st_a[t], win, MODE_ZBUF, zb, cb, empty_k, empty_d,
                  empty_c, n, 0, 0, 0, COLOR_BASE, lut, base, 0.0, 0.0, True, st_c[t])
    return n


@njit(cache=True)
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


@njit(cache=True)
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


@njit(cache=True)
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


@njit(cache=True)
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


@njit(cache=True)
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


@njit(cache=True)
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
    """

    def __init__(self, eye, forward, ortho=False, ambient=0.25, base=(200, 200, 200),
                 lut=None, color_mode=COLOR_BASE, vmin=0.0, vmax=1.0):
        self.eye = np.asarray(eye, np.float64).reshape(3)
        self.forward = np.asarray(forward, np.float64).reshape(3)
        self.ortho = bool(ortho)
        self.ambient = float(ambient)
        self.base = np.asarray(base, np.float64).reshape(3)
        self.lut = _GRAY if lut is None else np.ascontiguousarray(lut, np.uint8)
        self.color_mode = int(color_mode)
        self.vmin = float(vmin)
        self.vmax = float(vmax)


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
        max(1024, 4 * len(order)))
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
        shading.color_mode, shading.vmin, shading.vmax, MODE_ZBUF, zb, cb, 0, 0, 0)
    return zb, cb, int(nfrag), int(skipped)


# --------------------------------------------------------------------------- combine / reduce


@njit(cache=True)
def _less(d1, c1, d2, c2):
    return d1 < d2 or (d1 == d2 and c1 < c2)


@njit(cache=True)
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


@njit(cache=True)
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


@njit(cache=True)
def zbuffer_scatter(local, depth, color, zb, cb):
    """Z-buffer fragments at sample indices ``local`` into ``zb``/``cb`` in place."""
    for i in range(local.shape[0]):
        li = local[i]
        if _less(depth[i], color[i], zb[li], cb[li]):
            zb[li] = depth[i]
            cb[li] = color[i]


@njit(cache=True)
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


@njit(cache=True)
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
            # float32 average, as supersample_average stores it
            r = np.float64(np.float32(r * inv))
            g = np.float64(np.float32(g * inv))
            b = np.float64(np.float32(b * inv))
            a = np.float64(np.float32(a * inv))
            if has_bg:
                r = r + (1.0 - a) * (bg[0] / 255.0)
                g = g + (1.0 - a) * (bg[1] / 255.0)
                b = b + (1.0 - a) * (bg[2] / 255.0)
                a = 1.0
            elif a > 0.0:
                r = r / a
                g = g / a
                b = b / a
            else:
                r = 0.0
                g = 0.0
                b = 0.0
            out[py, px, 0] = np.uint8(min(255.0, max(0.0, np.rint(r * 255.0))))
            out[py, px, 1] = np.uint8(min(255.0, max(0.0, np.rint(g * 255.0))))
            out[py, px, 2] = np.uint8(min(255.0, max(0.0, np.rint(b * 255.0))))
            out[py, px, 3] = np.uint8(min(255.0, max(0.0, np.rint(a * 255.0))))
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
