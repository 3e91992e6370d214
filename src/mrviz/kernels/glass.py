"""Glass blending with an opacity per fragment (numba, single-threaded).

:func:`mrviz.kernels.raster.glass_blend` gives every surface layer the same
opacity. Here each fragment carries its own in the alpha byte of its packed
colour (``r | g << 8 | b << 16 | a << 24``, opacity ``a / 255``), so some
surfaces can be glass and others opaque in one image (an opaque fragment hides
everything behind it).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def _less(d0, c0, d1, c1):
    return d0 < d1 or (d0 == d1 and c0 < c1)


@njit(cache=True)
def _sort_segment(idx, depth, color):
    """Sort fragment indices ``idx`` in place by (depth, packed colour)."""
    m = idx.shape[0]
    if m > 32:
        o = np.argsort(depth[idx], kind="mergesort")
        idx[:] = idx[o]
    for a in range(1, m):
        cur = idx[a]
        b = a - 1
        while b >= 0 and _less(depth[cur], color[cur], depth[idx[b]], color[idx[b]]):
            idx[b + 1] = idx[b]
            b -= 1
        idx[b + 1] = cur


@njit(cache=True)
def glass_blend_alpha(local, depth, color, npix, k):
    """Front-to-back blending, each fragment with the opacity in its alpha byte.

    Parameters
    ----------
    local : numpy.ndarray, shape (n,), int64, sorted
        Sample index of each fragment (fragments of a sample are contiguous).
    depth : numpy.ndarray, shape (n,), float32
    color : numpy.ndarray, shape (n,), uint32
        Packed RGBA; ``a / 255`` is the fragment's opacity.
    npix : int
        Samples in the output.
    k : int
        Blend only the ``k`` nearest fragments of a sample (0 = all).

    Returns
    -------
    numpy.ndarray, shape (npix, 4), float32
        Premultiplied RGBA: ``C = sum_i a_i c_i prod_{j<i} (1 - a_j)``,
        alpha ``1 - prod_i (1 - a_i)``.
    """
    out = np.zeros((npix, 4), np.float32)
    n = local.shape[0]
    i = 0
    while i < n:
        j = i + 1
        while j < n and local[j] == local[i]:
            j += 1
        seg = np.arange(i, j)
        _sort_segment(seg, depth, color)
        m = j - i if k <= 0 else min(k, j - i)
        trans = 1.0
        r = 0.0
        g = 0.0
        b = 0.0
        for q in range(m):
            c = color[seg[q]]
            w = trans * ((c >> 24) & 255) / 255.0
            r += w * (c & 255) / 255.0
            g += w * ((c >> 8) & 255) / 255.0
            b += w * ((c >> 16) & 255) / 255.0
            trans -= w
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


def set_alpha(color: np.ndarray, alpha: int) -> np.ndarray:
    """Packed colours with their alpha byte replaced by ``alpha`` (0..255).

    Parameters
    ----------
    color : numpy.ndarray, shape (n,), uint32

    Returns
    -------
    numpy.ndarray, shape (n,), uint32
    """
    return (color & np.uint32(0x00FFFFFF)) | np.uint32((int(alpha) & 255) << 24)
