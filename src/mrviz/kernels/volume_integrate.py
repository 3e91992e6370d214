"""Emission-absorption integration (numba, single-threaded).

The optical model: along a ray, the emission colour ``c(t)`` and the
extinction ``sigma(t)`` (per unit length) come from a piecewise-linear
transfer function of a scalar ``s(t)``; the premultiplied colour is
``C = int c sigma T dt`` with transmittance ``T(t) = exp(-int_0^t sigma)`` and
alpha ``1 - T(end)``.

Segments
--------
:func:`segment` integrates one segment along which ``s`` varies linearly (a
ray's stretch inside one tetrahedron, or between two samples of a grid). It
splits the segment at the transfer function's breakpoints, so on each piece
``c`` and ``sigma`` are linear in ``t``. On a piece of length ``l``:

* the transmittance is exact: ``T = exp(-(sigma_a + sigma_b) l / 2)``;
* the colour is ``c_a (1 - T) + (c_b - c_a) (int_0^l T(t) dt / l - T)`` (an
  integration by parts, exact), where the remaining integral of
  ``exp(-quadratic)`` is closed-form for constant ``sigma``, the exponential
  series to fourth order below an optical depth of 0.05 (relative error
  below 3e-9), and otherwise composite 5-point Gauss-Legendre with pieces of
  optical depth at most 1/2 (relative error below 1e-9), truncated where the
  optical depth passes 40 (``T < 5e-18``).

Front to back, a ray stops when its transmittance falls below ``tmin``.

Keys and samples
----------------
Reduce kernels take ``local``: the sample index of each fragment inside a tile
(sorted, so a sample's fragments are contiguous) and return premultiplied
RGBA per sample. The ray of sample ``(x, y)`` goes through the sample centre
``(x + 0.5, y + 0.5)``; ``depth`` is the eye-space distance along the view
axis, so a depth difference ``dd`` is a ray length ``dd / cos(theta)``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from mrviz.kernels.composite import sorted_run

#: Rays stop when the transmittance drops below this: what is left behind
#: could change a pixel's colour and alpha by at most TMIN, under half a level
#: of an 8-bit image.
TMIN = 1.0 / 512.0

_GL_X = np.array([-0.9061798459386640, -0.5384693101056831, 0.0,
                  0.5384693101056831, 0.9061798459386640])
_GL_W = np.array([0.2369268850561891, 0.4786286704993665, 0.5688888888888889,
                  0.4786286704993665, 0.2369268850561891])



@njit(cache=True, nogil=True, inline="always")
def _tf_piece(xs, s):
    """Index ``i`` with ``xs[i] <= s < xs[i+1]`` (-1 below, n-1 above)."""
    lo = 0
    hi = xs.shape[0]
    while lo < hi:  # first index with xs > s
        mid = (lo + hi) // 2
        if xs[mid] <= s:
            lo = mid + 1
        else:
            hi = mid
    return lo - 1


@njit(cache=True, nogil=True, _nrt=False)
def _tf_at(xs, rgb, sig, s):
    """Colour and sigma ``(r, g, b, sigma)`` at scalar ``s`` (constant beyond the ends)."""
    n = xs.shape[0]
    if s <= xs[0] or n == 1:
        return rgb[0, 0], rgb[0, 1], rgb[0, 2], sig[0]
    if s >= xs[n - 1]:
        return rgb[n - 1, 0], rgb[n - 1, 1], rgb[n - 1, 2], sig[n - 1]
    i = _tf_piece(xs, s)
    w = (s - xs[i]) / (xs[i + 1] - xs[i])
    return (rgb[i, 0] + w * (rgb[i + 1, 0] - rgb[i, 0]),
            rgb[i, 1] + w * (rgb[i + 1, 1] - rgb[i, 1]),
            rgb[i, 2] + w * (rgb[i + 1, 2] - rgb[i, 2]),
            sig[i] + w * (sig[i + 1] - sig[i]))


@njit(cache=True, nogil=True)
def _int_transmittance(sa, sb, ell):
    """``int_0^ell exp(-(sa t + (sb - sa) t^2 / (2 ell))) dt``."""
    a = sa
    b = (sb - sa) / (2.0 * ell)
    tau = (sa + sb) * 0.5 * ell
    end = ell
    if tau > 40.0:
        disc = a * a + 160.0 * b
        if disc > 0.0:
            end = min(ell, 80.0 / (a + math.sqrt(disc)))
    qend = a * end + b * end * end
    if qend < 1e-12:
        return end
    if b == 0.0:  # constant sigma: closed form
        return -math.expm1(-qend) / a
    if qend < 0.05:
        # ell * int_0^1 exp(-(A u + B u^2)) du by the series of exp to Q^4
        # (truncation below qend^5 / 120 < 3e-9 relative)
        A = a * ell
        Bq = b * ell * ell
        A2 = A * A
        B2 = Bq * Bq
        m1 = A / 2.0 + Bq / 3.0
        m2 = A2 / 3.0 + A * Bq / 2.0 + B2 / 5.0
        m3 = A2 * A / 4.0 + 0.6 * A2 * Bq + A * B2 / 2.0 + B2 * Bq / 7.0
        m4 = (A2 * A2 / 5.0 + 2.0 * A2 * A * Bq / 3.0 + 6.0 * A2 * B2 / 7.0
              + A * B2 * Bq / 2.0 + B2 * B2 / 9.0)
        return ell * (1.0 - m1 + m2 / 2.0 - m3 / 6.0 + m4 / 24.0)
    npieces = 1 + int(qend * 2.0)
    h = end / npieces
    total = 0.0
    for p in range(npieces):
        mid = (p + 0.5) * h
        for g in range(5):
            t = mid + 0.5 * h * _GL_X[g]
            total += _GL_W[g] * math.exp(-(a * t + b * t * t))
    return total * 0.5 * h


@njit(cache=True, nogil=True, inline="always")
def _piece(r0, g0, b0, sa, r1, g1, b1, sb, ell, acc):
    """Integrate one piece with linear colour and sigma into ``acc``."""
    tau = (sa + sb) * 0.5 * ell
    if tau <= 0.0:
        return
    one_minus_t = -math.expm1(-tau)
    tr = 1.0 - one_minus_t
    lin = 0.0
    if r0 != r1 or g0 != g1 or b0 != b1:
        lin = _int_transmittance(sa, sb, ell) / ell - tr
    w = acc[3]
    acc[0] += w * (r0 * one_minus_t + (r1 - r0) * lin)
    acc[1] += w * (g0 * one_minus_t + (g1 - g0) * lin)
    acc[2] += w * (b0 * one_minus_t + (b1 - b0) * lin)
    acc[3] = w * tr


@njit(cache=True, nogil=True, _nrt=False)
def _piece_call(r0, g0, b0, sa, r1, g1, b1, sb, ell, acc):
    """:func:`_piece` as a call (the rare paths: one copy of its code)."""
    _piece(r0, g0, b0, sa, r1, g1, b1, sb, ell, acc)


@njit(cache=True, nogil=True)
def segment(s0, s1, length, xs, rgb, sig, acc):
    """Integrate a segment of ``length`` along which the scalar goes linearly
    from ``s0`` to ``s1``; front-to-back into ``acc``.

    Parameters
    ----------
    acc : numpy.ndarray, shape (4,), float64
        ``r, g, b`` premultiplied colour so far and the transmittance ``T``
        (start with ``(0, 0, 0, 1)``).
    """
    _segment(s0, s1, length, xs, rgb, sig, acc)


@njit(cache=True, nogil=True, inline="always")
def _tf_in(xs, rgb, sig, i, s):
    """As :func:`_tf_at`, ``s`` known to lie in piece ``i`` (:func:`_tf_piece`)."""
    n = xs.shape[0]
    if i < 0 or n == 1:
        return rgb[0, 0], rgb[0, 1], rgb[0, 2], sig[0]
    if i >= n - 1:
        return rgb[n - 1, 0], rgb[n - 1, 1], rgb[n - 1, 2], sig[n - 1]
    w = (s - xs[i]) / (xs[i + 1] - xs[i])
    return (rgb[i, 0] + w * (rgb[i + 1, 0] - rgb[i, 0]),
            rgb[i, 1] + w * (rgb[i + 1, 1] - rgb[i, 1]),
            rgb[i, 2] + w * (rgb[i + 1, 2] - rgb[i, 2]),
            sig[i] + w * (sig[i + 1] - sig[i]))


@njit(cache=True, nogil=True, _nrt=False)
def _segment(s0, s1, length, xs, rgb, sig, acc):
    # Not inlined and compiled without reference counting: an array passed to
    # an inlined helper costs its caller an atomic incref/decref pair per call
    # (here 4 arrays, about 30 ns a stretch, as much as the integration).
    if length > 0.0 and acc[3] > 0.0:
        i0 = _tf_piece(xs, s0)
        i1 = _tf_piece(xs, s1)
        if i0 == i1:  # the common case: no breakpoint inside, one piece
            ra, ga, ba, sa = _tf_in(xs, rgb, sig, i0, s0)
            rb, gb, bb, sb = _tf_in(xs, rgb, sig, i1, s1)
            _piece(ra, ga, ba, sa, rb, gb, bb, sb, length, acc)
        else:
            _segment_split(s0, s1, length, xs, rgb, sig, acc)


@njit(cache=True, nogil=True, _nrt=False)
def _segment_split(s0, s1, length, xs, rgb, sig, acc):
    """:func:`_segment` across breakpoints (apart: the inlined common case stays small)."""
    ra, ga, ba, sa = _tf_at(xs, rgb, sig, s0)
    n = xs.shape[0]
    if s0 == s1 or n == 1 or (s0 <= xs[0] and s1 <= xs[0]) or \
            (s0 >= xs[n - 1] and s1 >= xs[n - 1]):
        _piece_call(ra, ga, ba, sa, ra, ga, ba, sa, length, acc)
        return
    lo = min(s0, s1)
    hi = max(s0, s1)
    inv = 1.0 / (s1 - s0)
    # breakpoints strictly inside (lo, hi), in ray order
    i_lo = _tf_piece(xs, lo) + 1
    i_hi = _tf_piece(xs, hi)
    if i_hi >= 0 and xs[i_hi] == hi:
        i_hi -= 1
    t_prev = 0.0
    cnt = i_hi - i_lo + 1
    for q in range(cnt + 1):
        if q < cnt:
            k = i_lo + q if s1 > s0 else i_hi - q
            sk = xs[k]
            if sk <= lo or sk >= hi:
                continue
            t = (sk - s0) * inv
            rb, gb, bb, sb = rgb[k, 0], rgb[k, 1], rgb[k, 2], sig[k]
        else:
            t = 1.0
            rb, gb, bb, sb = _tf_at(xs, rgb, sig, s1)
        ell = (t - t_prev) * length
        if ell > 0.0:
            _piece_call(ra, ga, ba, sa, rb, gb, bb, sb, ell, acc)
        ra, ga, ba, sa = rb, gb, bb, sb
        t_prev = t


@njit(cache=True, nogil=True, inline="always")
def sample_cosine(x, y, width, height, tan_v, aspect, ortho):
    """Cosine between the ray of sample ``(x, y)`` and the view axis."""
    if ortho:
        return 1.0
    dx = (2.0 * (x + 0.5) / width - 1.0) * tan_v * aspect
    dy = (1.0 - 2.0 * (y + 0.5) / height) * tan_v
    return 1.0 / math.sqrt(1.0 + dx * dx + dy * dy)


@njit(cache=True, nogil=True)
def composite_fragments(local, depth, scalar, cell, tile, x0, y0, width, height, tan_v, aspect,
                        ortho, xs, rgb, sig, tmin):
    """Volume-render the fragments of one tile (faces method).

    Each fragment is a crossing of a cell face by a sample's ray; ``cell`` is
    the cell behind the face (the one the ray enters), ``-1`` when the ray
    leaves the mesh there. The stretch between consecutive fragments (by
    depth, exits first at equal depth, then stable) lies inside ``cell`` of
    the first, where the scalar is linear: it is integrated with :func:`segment`. Gaps add nothing.

    Parameters
    ----------
    local : numpy.ndarray, shape (n,), int64, sorted
        Sample index ``ly * tile + lx`` inside the tile.
    depth, scalar : numpy.ndarray, shape (n,), float32
    cell : numpy.ndarray, shape (n,), int32 (or int64)
    tile : int
        Tile side in samples; the tile's first sample is ``(x0, y0)``.
    width, height : int
        Image size in samples (for the ray directions).
    xs, rgb, sig : transfer function (see :class:`mrviz.kernels.transfer.ResolvedTF`)

    Returns
    -------
    numpy.ndarray, shape (tile * tile, 4), float32
        Premultiplied RGBA.
    """
    out = np.zeros((tile * tile, 4), np.float32)
    acc = np.empty(4)
    n = local.shape[0]
    buf = np.empty(64, np.int64)
    # at equal depth a fragment leaving the mesh comes first: two map tasks that
    # both hold a face (a face between their cells) give one exit, one entry
    tie = np.empty(n, np.uint32)
    for q in range(n):
        tie[q] = 1 if cell[q] >= 0 else 0
    i = 0
    while i < n:
        buf, idx, j = sorted_run(buf, local, i, depth, tie)
        li = local[i]
        cosv = sample_cosine(x0 + li % tile, y0 + li // tile, width, height, tan_v, aspect,
                             ortho)
        acc[0] = 0.0
        acc[1] = 0.0
        acc[2] = 0.0
        acc[3] = 1.0
        for q in range(j - i - 1):
            f = idx[q]
            if cell[f] < 0:
                continue
            g = idx[q + 1]
            length = (float(depth[g]) - float(depth[f])) / cosv
            _segment(float(scalar[f]), float(scalar[g]), length, xs, rgb, sig, acc)
            if acc[3] < tmin:
                break
        out[li, 0] = acc[0]
        out[li, 1] = acc[1]
        out[li, 2] = acc[2]
        out[li, 3] = 1.0 - acc[3]
        i = j
    return out
