"""Compositing of per-sample layer lists (numba, single-threaded).

Every renderer that blends several things along one ray — glass surfaces,
surfaces with their own opacity, sort-last partial images of a volume — does
the same two things: put each sample's layers in depth order (one segmented
sort, :func:`sort_segment`), then blend them front to back with "over".
Both live here, once.

Layers arrive as parallel arrays with the sample index of each layer
(``local``), sorted by sample so each sample's layers are contiguous; use
:func:`group_by_sample` when they are not. Within a sample the order is by
depth, ties by a second key (the packed colour for surfaces, so any split of
the work gives the same bytes), then by arrival.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, inline="always")
def _before(d1, t1, d2, t2):
    return d1 < d2 or (d1 == d2 and t1 < t2)


@njit(cache=True, nogil=True)
def sort_segment(idx, depth, tie):
    """Sort the layer indices ``idx`` in place by (depth, tie), stably.

    Parameters
    ----------
    idx : numpy.ndarray, shape (m,), int64
    depth : numpy.ndarray, shape (n,), float32
    tie : numpy.ndarray, shape (n,), uint32
        Second key (all zeros: by depth, ties in arrival order).
    """
    m = idx.shape[0]
    if m > 32:
        o = np.argsort(depth[idx], kind="mergesort")
        idx[:] = idx[o]
    for a in range(1, m):  # insertion sort; after the argsort it only fixes depth ties
        cur = idx[a]
        b = a - 1
        while b >= 0 and _before(depth[cur], tie[cur], depth[idx[b]], tie[idx[b]]):
            idx[b + 1] = idx[b]
            b -= 1
        idx[b + 1] = cur


@njit(cache=True, nogil=True, inline="always")
def sorted_run(buf, keys, i, depth, tie):
    """The run of equal ``keys`` starting at ``i`` (one sample's layers), its
    indices sorted by (depth, tie).

    Parameters
    ----------
    buf : numpy.ndarray, int64
        Scratch for the indices; a larger one is made when the run is longer.
    keys : numpy.ndarray, shape (n,)
        Sample of each layer, non-decreasing.

    Returns
    -------
    buf : numpy.ndarray, int64
        The scratch to pass next time.
    run : numpy.ndarray, int64
        A view of ``buf``: the run's indices in depth order.
    j : int
        The index after the run.
    """
    n = keys.shape[0]
    j = i + 1
    while j < n and keys[j] == keys[i]:
        j += 1
    if j - i > buf.shape[0]:
        buf = np.empty(2 * (j - i), np.int64)
    run = buf[:j - i]
    for q in range(j - i):
        run[q] = i + q
    sort_segment(run, depth, tie)
    return buf, run, j


@njit(cache=True, nogil=True)
def group_by_sample(local, nsamples):
    """Stable counting sort of layers by sample.

    Parameters
    ----------
    local : numpy.ndarray, shape (n,), int64
        Sample index of each layer, in ``[0, nsamples)``.

    Returns
    -------
    numpy.ndarray, shape (n,), int64
        Order that makes ``local`` non-decreasing, keeping arrival order.
    """
    count = np.zeros(nsamples + 1, np.int64)
    for i in range(local.shape[0]):
        count[local[i] + 1] += 1
    for s in range(nsamples):
        count[s + 1] += count[s]
    order = np.empty(local.shape[0], np.int64)
    for i in range(local.shape[0]):
        s = local[i]
        order[count[s]] = i
        count[s] += 1
    return order


@njit(cache=True, nogil=True)
def blend_colors(local, depth, color, npix, opacity, k):
    """Front-to-back "over" of packed-colour surface layers.

    Parameters
    ----------
    local : numpy.ndarray, shape (n,), int64, non-decreasing
        Sample index of each layer.
    depth : numpy.ndarray, shape (n,), float32
    color : numpy.ndarray, shape (n,), uint32
        Packed ``r | g << 8 | b << 16 | a << 24``.
    npix : int
        Samples in the output.
    opacity : float
        Opacity of every layer, in (0, 1]; a negative value means each
        layer's own opacity ``a / 255`` from its alpha byte.
    k : int
        Blend only the ``k`` nearest layers of a sample (0 = all).

    Returns
    -------
    numpy.ndarray, shape (npix, 4), float32
        Premultiplied RGBA: ``C = sum_i a_i c_i prod_{j<i} (1 - a_j)``,
        alpha ``1 - prod_i (1 - a_i)``.
    """
    out = np.zeros((npix, 4), np.float32)
    n = local.shape[0]
    buf = np.empty(64, np.int64)
    i = 0
    while i < n:
        buf, seg, j = sorted_run(buf, local, i, depth, color)
        m = j - i if k <= 0 else min(k, j - i)
        trans = 1.0
        r = 0.0
        g = 0.0
        b = 0.0
        for q in range(m):
            c = color[seg[q]]
            a = opacity if opacity >= 0.0 else ((c >> 24) & 255) / 255.0
            w = trans * a
            r += w * (c & 255) / 255.0
            g += w * ((c >> 8) & 255) / 255.0
            b += w * ((c >> 16) & 255) / 255.0
            trans *= 1.0 - a
            if trans <= 0.0:
                trans = 0.0
                break
        li = local[i]
        out[li, 0] = r
        out[li, 1] = g
        out[li, 2] = b
        out[li, 3] = 1.0 - trans
        i = j
    return out


@njit(cache=True, nogil=True)
def blend_premultiplied(local, depth, rgba, npix, tmin):
    """Front-to-back "over" of premultiplied RGBA layers (sort-last partial
    images), stable on depth ties.

    Parameters
    ----------
    local : numpy.ndarray, shape (n,), int64, non-decreasing
    depth : numpy.ndarray, shape (n,), float32
        Where each partial starts along the ray.
    rgba : numpy.ndarray, shape (n, 4), float32
        Premultiplied partials.
    npix : int
    tmin : float
        Stop a sample once its transmittance falls below this.

    Returns
    -------
    numpy.ndarray, shape (npix, 4), float32
    """
    out = np.zeros((npix, 4), np.float32)
    n = local.shape[0]
    buf = np.empty(64, np.int64)
    zero = np.zeros(n, np.uint32)
    i = 0
    while i < n:
        buf, seg, j = sorted_run(buf, local, i, depth, zero)
        r = 0.0
        g = 0.0
        b = 0.0
        tr = 1.0
        for q in range(j - i):
            f = seg[q]
            r += tr * rgba[f, 0]
            g += tr * rgba[f, 1]
            b += tr * rgba[f, 2]
            tr *= 1.0 - rgba[f, 3]
            if tr < tmin:
                break
        li = local[i]
        out[li, 0] = r
        out[li, 1] = g
        out[li, 2] = b
        out[li, 3] = 1.0 - tr
        i = j
    return out
