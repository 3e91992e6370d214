"""Pre-integrated transfer functions (Engel, Kraus and Ertl 2001) and empty space.

A ray through a grid is sampled at a fixed step ``dt``; between two samples
the scalar is taken linear, from ``sf`` (front) to ``sb`` (back). The colour
and opacity of such a segment depend only on ``(sf, sb)`` for a given
``dt``, so they are tabulated once per transfer function:
``table[i, j] = segment(s_i, s_j, dt)`` on ``n`` scalar nodes
``s_i = lo + i h`` over the transfer function's own range (it is constant
beyond its ends, so clamping the scalars is exact), each entry integrated by
the exact integrator :func:`mrviz.kernels.volume_integrate.segment` (the
oracle), stored in float32 as premultiplied ``(r, g, b, alpha)``.

A sample looks its segment up either at the nearest nodes of ``(sf, sb)``
(one 16-byte read) or bilinearly (four; about 40 % more time per sample).
Nearest moves a scalar by at most half a node spacing ``h / 2``, which changes
a segment's opacity by up to ``h / 2 * max|d sigma / ds| * dt`` and its
premultiplied colour by ``h / 2 * max|d c / ds| * max sigma * dt``; the
table is read nearest when both are below :data:`NEAREST_TOLERANCE` (smooth
transfer functions at fine steps, as on large grids), else bilinearly (steep
ramps, coarse steps).

Empty space: :func:`opaque_cells` marks which blocks of the grid can emit or
absorb anything: a block whose scalar range ``[min, max]``, joined with its
neighbours', lies where the extinction is zero is transparent (between two
samples inside it or its neighbours the scalar stays in that range, so every
segment there is exactly empty).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from mrviz.kernels.volume_integrate import _segment, _tf_at

#: Most scalar nodes per axis of a pre-integration table (512^2 x 16 bytes =
#: 4 MiB; a ray reads a narrow band around the diagonal, as its scalar changes
#: little per step).
TABLE_NODES = 512
#: Node counts tried, fewest first (128: 256 KiB, within a core's L2 cache).
NODE_CHOICES = (128, 256, TABLE_NODES)
#: Largest error of a bilinear lookup at a table cell's centre that lets a
#: smaller table be used (on a 1024^2 MRI view with the grey and viridis ramps
#: it kept images within 0.1/255 of the exact integrator).
MIDPOINT_TOLERANCE = 2e-5
#: Largest change of a segment's opacity or colour that nearest-node lookup may
#: make (else the table is read bilinearly).
NEAREST_TOLERANCE = 2e-4


@dataclass(frozen=True)
class PreTable:
    """A pre-integration table for one transfer function and step.

    Attributes
    ----------
    table : numpy.ndarray, shape (n, n, 4), float32
        Premultiplied ``r, g, b, alpha`` of a segment of length ``step`` from
        scalar node ``i`` (front) to node ``j`` (back).
    lo, inv_h : float
        Node ``i`` is at scalar ``lo + i / inv_h``.
    step : float
    nearest : bool
        Read at the nearest nodes (else bilinearly); see the module doc.
    """

    table: np.ndarray
    lo: float
    inv_h: float
    step: float
    nearest: bool


def build_table(xs: np.ndarray, rgb: np.ndarray, sigma: np.ndarray, step: float,
                nodes: int | None = None) -> PreTable:
    """Tabulate segment colour and opacity for a resolved transfer function.

    Parameters
    ----------
    xs, rgb, sigma : numpy.ndarray, shapes (m,), (m, 3), (m,)
        See :class:`mrviz.kernels.transfer.ResolvedTF`.
    step : float
        Segment length (world units).
    nodes : int, optional
        Scalar nodes per axis. Default: the fewest of :data:`NODE_CHOICES`
        whose bilinear lookup is within :data:`MIDPOINT_TOLERANCE` of the
        exact integrator at the centres of the table's cells (where bilinear
        interpolation is worst), else :data:`TABLE_NODES`. A small table
        stays in the caches.
    """
    xs = np.ascontiguousarray(xs, np.float64)
    rgb = np.ascontiguousarray(rgb, np.float64)
    sigma = np.ascontiguousarray(sigma, np.float64)
    lo, hi = float(xs[0]), float(xs[-1])
    for n in ((int(nodes),) if nodes else NODE_CHOICES):
        h = (hi - lo) / (n - 1) if hi > lo else 1.0
        tab = _build(xs, rgb, sigma, float(step), lo, h, n)
        if nodes or _midpoint_error(tab, xs, rgb, sigma, float(step), lo, h) <= \
                MIDPOINT_TOLERANCE:
            break
    ds = np.diff(xs)
    with np.errstate(divide="ignore", invalid="ignore"):
        dsig = np.where(ds > 0, np.abs(np.diff(sigma)) / ds, 0.0)
        dcol = np.where(ds[:, None] > 0, np.abs(np.diff(rgb, axis=0)) / ds[:, None], 0.0)
    steps_jump = bool(((ds == 0) & ((np.diff(sigma) != 0) | (np.diff(rgb, axis=0) != 0).any(1)))
                      .any())
    worst = 0.5 * h * step * max(float(dsig.max(initial=0.0)),
                                 float(dcol.max(initial=0.0)) * float(sigma.max()))
    return PreTable(tab, lo, 1.0 / h, float(step),
                    bool(worst <= NEAREST_TOLERANCE and not steps_jump))


@njit(cache=True, nogil=True)
def _midpoint_error(tab, xs, rgb, sig, step, lo, h):
    """Largest difference between the bilinear value at the centre of each
    table cell and the exact integrator there."""
    n = tab.shape[0]
    acc = np.empty(4)
    worst = 0.0
    for i in range(n - 1):
        for j in range(n - 1):
            acc[0] = 0.0
            acc[1] = 0.0
            acc[2] = 0.0
            acc[3] = 1.0
            _segment(lo + (i + 0.5) * h, lo + (j + 0.5) * h, step, xs, rgb, sig, acc)
            for c in range(4):
                mid = 0.25 * (float(tab[i, j, c]) + float(tab[i + 1, j, c])
                              + float(tab[i, j + 1, c]) + float(tab[i + 1, j + 1, c]))
                ex = acc[c] if c < 3 else 1.0 - acc[3]
                worst = max(worst, abs(mid - ex))
    return worst


@njit(cache=True, nogil=True)
def _build(xs, rgb, sig, step, lo, h, n):
    tab = np.empty((n, n, 4), np.float32)
    acc = np.empty(4)
    for i in range(n):
        for j in range(n):
            acc[0] = 0.0
            acc[1] = 0.0
            acc[2] = 0.0
            acc[3] = 1.0
            _segment(lo + i * h, lo + j * h, step, xs, rgb, sig, acc)
            tab[i, j, 0] = acc[0]
            tab[i, j, 1] = acc[1]
            tab[i, j, 2] = acc[2]
            tab[i, j, 3] = 1.0 - acc[3]
    return tab


@njit(cache=True, nogil=True, inline="always")
def lookup(tab, lo, inv_h, sf, sb):
    """Bilinear ``(r, g, b, alpha)`` of the segment from ``sf`` to ``sb``."""
    top = tab.shape[0] - 1
    u = min(max((sf - lo) * inv_h, 0.0), float(top))
    v = min(max((sb - lo) * inv_h, 0.0), float(top))
    i = min(int(u), top - 1) if top > 0 else 0
    j = min(int(v), top - 1) if top > 0 else 0
    fu = u - i
    fv = v - j
    i1 = i + 1 if top > 0 else i
    j1 = j + 1 if top > 0 else j
    w00 = (1.0 - fu) * (1.0 - fv)
    w01 = (1.0 - fu) * fv
    w10 = fu * (1.0 - fv)
    w11 = fu * fv
    r = w00 * tab[i, j, 0] + w01 * tab[i, j1, 0] + w10 * tab[i1, j, 0] + w11 * tab[i1, j1, 0]
    g = w00 * tab[i, j, 1] + w01 * tab[i, j1, 1] + w10 * tab[i1, j, 1] + w11 * tab[i1, j1, 1]
    b = w00 * tab[i, j, 2] + w01 * tab[i, j1, 2] + w10 * tab[i1, j, 2] + w11 * tab[i1, j1, 2]
    a = w00 * tab[i, j, 3] + w01 * tab[i, j1, 3] + w10 * tab[i1, j, 3] + w11 * tab[i1, j1, 3]
    return r, g, b, a


@njit(cache=True, nogil=True)
def lookup_many(tab, lo, inv_h, sf, sb):
    """:func:`lookup` of arrays ``sf, sb`` (n,) -> (n, 4) float64 (for tests)."""
    out = np.empty((sf.shape[0], 4))
    for q in range(sf.shape[0]):
        r, g, b, a = lookup(tab, lo, inv_h, sf[q], sb[q])
        out[q, 0] = r
        out[q, 1] = g
        out[q, 2] = b
        out[q, 3] = a
    return out


# --------------------------------------------------------------------------- empty space


@njit(cache=True, nogil=True)
def max_sigma(xs, rgb, sig, a, b):
    """Largest extinction of the transfer function over scalars ``[a, b]``."""
    m = max(_tf_at(xs, rgb, sig, a)[3], _tf_at(xs, rgb, sig, b)[3])
    for k in range(xs.shape[0]):
        if a < xs[k] < b:
            m = max(m, sig[k])
    return m


@njit(cache=True, nogil=True)
def opaque_cells(bmin, bmax, xs, rgb, sig):
    """0 where a block and its 26 neighbours hold only scalars of zero
    extinction, else 1.

    Dilated by one block, so that a segment between two samples that lie in
    a transparent block or its neighbours is empty: a ray can skip from where
    it meets the block to the block's last sample.

    Parameters
    ----------
    bmin, bmax : numpy.ndarray, shape (nz, ny, nx), float32
        Scalar range of each block (its finite samples, boundary included;
        ``bmin > bmax``: none).

    Returns
    -------
    numpy.ndarray, shape (nz, ny, nx), uint8
    """
    nz, ny, nx = bmin.shape
    out = np.zeros(bmin.shape, np.uint8)
    for z in range(nz):
        for y in range(ny):
            for x in range(nx):
                lo = np.inf
                hi = -np.inf
                for c in range(max(0, z - 1), min(nz, z + 2)):
                    for b in range(max(0, y - 1), min(ny, y + 2)):
                        for a in range(max(0, x - 1), min(nx, x + 2)):
                            if bmin[c, b, a] <= bmax[c, b, a]:
                                lo = min(lo, float(bmin[c, b, a]))
                                hi = max(hi, float(bmax[c, b, a]))
                if lo <= hi and max_sigma(xs, rgb, sig, lo, hi) > 0.0:
                    out[z, y, x] = 1
    return out


@njit(cache=True, nogil=True)
def block_minmax(planes, k0, cell, bmin, bmax, count_planes):
    """Fold sample planes into per-block ranges of their finite values.

    Block ``(c, b, a)`` holds samples ``a*cell .. a*cell + cell`` along x (and
    likewise along y, z; neighbours share their boundary samples). A block
    with no finite sample keeps ``bmin > bmax``.

    Parameters
    ----------
    planes : numpy.ndarray, shape (m, n1, n2)
        Sample planes ``k0 .. k0 + m - 1`` of axis 0 (any real dtype).
    bmin, bmax : numpy.ndarray, shape (nbz, nby, nbx), float32
        Updated in place (start at +inf / -inf).
    count_planes : int
        NaN and infinite samples are counted in the first this many planes
        (the last plane of a layer is the first of the next).

    Returns
    -------
    int
        NaN or infinite samples counted.
    """
    m, n1, n2 = planes.shape
    nbz, nby, nbx = bmin.shape
    bad = 0
    for kk in range(count_planes):
        for j in range(n1):
            for i in range(n2):
                if not math.isfinite(float(planes[kk, j, i])):
                    bad += 1
    cz0 = k0 // cell
    cz1 = min(nbz - 1, (k0 + m - 1) // cell)
    for cz in range(cz0, cz1 + 1):
        ka = max(cz * cell, k0) - k0
        kb = min(cz * cell + cell, k0 + m - 1) - k0
        if kb < ka:
            continue
        for cy in range(nby):
            ja = cy * cell
            jb = min(ja + cell, n1 - 1)
            for cx in range(nbx):
                ia = cx * cell
                ib = min(ia + cell, n2 - 1)
                lo = float(bmin[cz, cy, cx])
                hi = float(bmax[cz, cy, cx])
                for k in range(ka, kb + 1):
                    for j in range(ja, jb + 1):
                        for i in range(ia, ib + 1):
                            v = float(planes[k, j, i])
                            if bad == 0 or math.isfinite(v):
                                lo = min(lo, v)
                                hi = max(hi, v)
                bmin[cz, cy, cx] = lo
                bmax[cz, cy, cx] = hi
    return bad
