"""Triangle setup shared by every rasteriser: clipping, fixed-point snapping,
edge functions with the top-left rule, and exact spans (numba).

Used by :mod:`mrviz.kernels.raster` (surfaces) and :mod:`mrviz.kernels.tet_faces`
(cell faces), so both cover exactly the same samples for the same triangle.

Conventions
-----------
* Sample ``(x, y)`` has its centre at ``(x + 0.5, y + 0.5)``; ``y`` points down.
* Vertices are snapped to ``1 / SUB`` of a sample (:func:`snap_x`,
  :func:`snap_y`); edge functions of snapped vertices are exact ``int64``.
* Clip space is OpenGL's; :func:`clip_polygon` clips against the near plane
  (``z + w >= 0``) and a guard band ``|x|, |y| <= g w`` (:func:`guard_band`) that
  keeps snapped coordinates below ``2**29`` and edge values inside ``int64``.
* Top-left rule: a sample exactly on an edge belongs to the triangle when the
  edge is a left edge or a top edge, so a sample on an edge shared by two
  triangles is drawn by exactly one of them.

:func:`triangle_setup` returns the edge functions of a snapped triangle at the
first candidate sample of its bounding box, biased so that a sample is covered
when all three are ``>= 0``; :func:`row_span` turns one row's values into the
exact run of covered samples, so no sample outside the triangle is tested.
"""

from __future__ import annotations

import numpy as np
from numba import njit

SUB_BITS = 8  # sub-sample snapping: 8 fractional bits
SUB = 1 << SUB_BITS
HALF = SUB // 2
MAX_SIDE = 1 << 20  # samples per image side (keeps fixed point inside int64)


@njit(cache=True, nogil=True, error_model="numpy")
def guard_band(width, height):
    """Guard-band half-width in NDC units: keeps snapped coordinates below 2**29."""
    return max(1.5, float(1 << 22) / max(width, height, 1) - 1.0)


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def snap_x(cx, iw, hw):
    """Fixed-point screen x of clip ``cx`` with ``iw = 1 / w``, ``hw = width * SUB / 2``."""
    return np.int64(np.rint((cx * iw + 1.0) * hw))


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def snap_y(cy, iw, hh):
    """Fixed-point screen y (down) of clip ``cy``, ``hh = height * SUB / 2``."""
    return np.int64(np.rint((1.0 - cy * iw) * hh))


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def outcode(cx, cy, cn, cw, g):
    """Bit set of the clip planes a clip-space vertex is outside: the near plane
    (``cn = z + w < 0``) and the four guard-band planes ``|x|, |y| <= g * w``."""
    k = 0
    if cn < 0.0:
        k |= 1
    if g * cw - cx < 0.0:
        k |= 2
    if g * cw + cx < 0.0:
        k |= 4
    if g * cw - cy < 0.0:
        k |= 8
    if g * cw + cy < 0.0:
        k |= 16
    return k


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _plane(p, poly, i, g):
    """Signed distance of vertex ``i`` of ``poly`` to clip plane ``p`` (>= 0 inside)."""
    x, y, z, w = poly[i, 0], poly[i, 1], poly[i, 2], poly[i, 3]
    if p == 0:
        return z + w
    if p == 1:
        return g * w - x
    if p == 2:
        return g * w + x
    if p == 3:
        return g * w - y
    return g * w + y


@njit(cache=True, nogil=True, error_model="numpy")
def clip_polygon(poly, m, tmp, g):
    """Clip polygon ``poly[:m]`` against the near plane and the guard band.

    Parameters
    ----------
    poly, tmp : numpy.ndarray, shape (9, k), float64
        Vertices: clip ``x, y, z, w`` then ``k - 4`` attributes, interpolated
        linearly in clip space; ``tmp`` is scratch.
    m : int
        Vertex count (3 for a triangle).
    g : float
        Guard band (:func:`guard_band`).

    Returns
    -------
    int
        The new vertex count (result in ``poly``); below 3 when nothing is left.

    (Rows are copied in loops: numba compiles a slice assignment from an
    array with its shape-checking error messages, seconds of compile.)
    """
    k = poly.shape[1]
    for p in range(5):
        if m == 0:
            return 0
        out = 0
        for i in range(m):
            j = (i + 1) % m
            dp = _plane(p, poly, i, g)
            dq = _plane(p, poly, j, g)
            if dp >= 0.0:
                for a in range(k):
                    tmp[out, a] = poly[i, a]
                out += 1
            if (dp >= 0.0) != (dq >= 0.0):
                # interpolate from the inside vertex, so the two triangles that
                # share this edge compute the same point
                if dp >= 0.0:
                    t = dp / (dp - dq)
                    for a in range(k):
                        tmp[out, a] = poly[i, a] + t * (poly[j, a] - poly[i, a])
                else:
                    t = dq / (dq - dp)
                    for a in range(k):
                        tmp[out, a] = poly[j, a] + t * (poly[i, a] - poly[j, a])
                out += 1
        m = out
        for i in range(m):
            for a in range(k):
                poly[i, a] = tmp[i, a]
    return m


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def bbox_samples(minx, maxx, win0, win1):
    """First and last sample index whose centre lies in the fixed-point range
    ``[minx, maxx]``, restricted to ``[win0, win1)``."""
    lo = max(win0, -((HALF - minx) >> SUB_BITS))  # ceil((minx - HALF) / SUB)
    hi = min(win1 - 1, (maxx - HALF) >> SUB_BITS)
    return lo, hi


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def triangle_setup(x0, y0, x1, y1, x2, y2, win0, win1, win2, win3):
    """Edge functions of a snapped triangle (either winding) over a window.

    Parameters
    ----------
    x0, y0, x1, y1, x2, y2 : int64
        Fixed-point vertices (:func:`snap_x`, :func:`snap_y`).
    win0, win1, win2, win3 : int64
        Half-open sample window ``x0, y0, x1, y1``.

    Returns
    -------
    tuple
        ``(area, xlo, xhi, ylo, yhi, c0, c1, c2, ex0, ex1, ex2, ey0, ey1, ey2,
        b0, b1, b2)``: ``area`` is twice the signed area in fixed point
        (``> 0``: clockwise on screen with ``y`` down; 0 = nothing to draw,
        then the rest is meaningless); ``xlo..xhi, ylo..yhi`` the candidate
        samples (empty when ``xlo > xhi`` or ``ylo > yhi``); ``c_k`` edge ``k``
        (opposite vertex ``k`` after ordering the vertices clockwise) at sample
        ``(xlo, ylo)`` plus its top-left bias ``b_k`` (0 or -1), so the sample
        ``(xlo + i, ylo + j)`` is covered iff all ``c_k + i ex_k + j ey_k >= 0``.
        The exact edge value (for barycentrics) is ``c_k - b_k``; it is
        ``|area|`` times the barycentric of vertex ``k`` (in the original
        order when ``area > 0``, with vertices 1 and 2 swapped otherwise).
    """
    area = (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0)
    if area < 0:
        x1, y1, x2, y2 = x2, y2, x1, y1
    minx = min(x0, min(x1, x2))
    maxx = max(x0, max(x1, x2))
    miny = min(y0, min(y1, y2))
    maxy = max(y0, max(y1, y2))
    xlo, xhi = bbox_samples(minx, maxx, win0, win2)
    ylo, yhi = bbox_samples(miny, maxy, win1, win3)
    # edge k is opposite vertex k: e0 = v1->v2, e1 = v2->v0, e2 = v0->v1
    dx0, dy0 = x2 - x1, y2 - y1
    dx1, dy1 = x0 - x2, y0 - y2
    dx2, dy2 = x1 - x0, y1 - y0
    # top-left rule: include samples exactly on left edges (dy < 0) and top edges
    b0 = 0 if (dy0 < 0 or (dy0 == 0 and dx0 > 0)) else -1
    b1 = 0 if (dy1 < 0 or (dy1 == 0 and dx1 > 0)) else -1
    b2 = 0 if (dy2 < 0 or (dy2 == 0 and dx2 > 0)) else -1
    px = xlo * SUB + HALF
    py = ylo * SUB + HALF
    c0 = dx0 * (py - y1) - dy0 * (px - x1) + b0
    c1 = dx1 * (py - y2) - dy1 * (px - x2) + b1
    c2 = dx2 * (py - y0) - dy2 * (px - x0) + b2
    return (area, xlo, xhi, ylo, yhi, c0, c1, c2, -dy0 * SUB, -dy1 * SUB, -dy2 * SUB,
            dx0 * SUB, dx1 * SUB, dx2 * SUB, b0, b1, b2)


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _edge_span(c, ex, inv, lo, hi):
    """Narrow ``[lo, hi)`` (sample offsets along a row) to where ``c + i ex >= 0``."""
    if ex > 0:
        if c < 0:
            # first i with c + i ex >= 0: estimate in floating point, then make it exact
            i = np.int64(np.ceil(min(max(-float(c) * inv, 0.0), float(hi))))
            while i < hi and c + i * ex < 0:
                i += 1
            while i > 0 and c + (i - 1) * ex >= 0:
                i -= 1
            lo = max(lo, i)
    elif ex < 0:
        if c < 0:
            return lo, lo
        # last i with c + i ex >= 0, plus one
        i = np.int64(np.floor(min(max(-float(c) * inv, -1.0), float(hi)))) + 1
        while i > 0 and c + (i - 1) * ex < 0:
            i -= 1
        while i < hi and c + i * ex >= 0:
            i += 1
        hi = min(hi, i)
    elif c < 0:
        return lo, lo
    return lo, hi


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def row_span(c0, c1, c2, ex0, ex1, ex2, inv0, inv1, inv2, n):
    """Covered samples of one row.

    Parameters
    ----------
    c0, c1, c2 : int64
        Biased edge values at the row's first candidate sample.
    ex0, ex1, ex2 : int64
        Their steps per sample in ``x``.
    inv0, inv1, inv2 : float
        ``1 / ex_k`` (any value where ``ex_k == 0``).
    n : int
        Candidate samples in the row.

    Returns
    -------
    (a, b) : int
        Samples ``a <= i < b`` of the row are covered (none when ``a >= b``).
    """
    lo, hi = _edge_span(c0, ex0, inv0, 0, n)
    lo, hi = _edge_span(c1, ex1, inv1, lo, hi)
    lo, hi = _edge_span(c2, ex2, inv2, lo, hi)
    return lo, hi


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def inv_step(ex):
    """``1 / ex`` for :func:`row_span` (0 when ``ex == 0``)."""
    return 1.0 / float(ex) if ex != 0 else 0.0


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def covers(x0, y0, x1, y1, x2, y2, x, y):
    """Whether the snapped triangle covers the centre of sample ``(x, y)``
    (same arithmetic and fill rule as :func:`triangle_setup`)."""
    area = (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0)
    if area == 0:
        return False
    if area < 0:
        x1, y1, x2, y2 = x2, y2, x1, y1
    px = x * SUB + HALF
    py = y * SUB + HALF
    dx, dy = x2 - x1, y2 - y1
    e = dx * (py - y1) - dy * (px - x1)
    if e < 0 or (e == 0 and not (dy < 0 or (dy == 0 and dx > 0))):
        return False
    dx, dy = x0 - x2, y0 - y2
    e = dx * (py - y2) - dy * (px - x2)
    if e < 0 or (e == 0 and not (dy < 0 or (dy == 0 and dx > 0))):
        return False
    dx, dy = x1 - x0, y1 - y0
    e = dx * (py - y0) - dy * (px - x0)
    return not (e < 0 or (e == 0 and not (dy < 0 or (dy == 0 and dx > 0))))
