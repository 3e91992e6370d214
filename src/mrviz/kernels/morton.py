"""Morton (Z-order) codes of points, for space-filling-curve orders (numba)."""

from __future__ import annotations

import numpy as np
from numba import njit

#: Bits per axis (3 * 21 = 63 bits in a uint64).
BITS = 21


@njit(cache=True, nogil=True, inline="always")
def _spread(v):
    """The low 21 bits of ``v`` spread to every third bit."""
    v &= np.uint64(0x1FFFFF)
    v = (v | (v << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
    v = (v | (v << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
    v = (v | (v << np.uint64(2))) & np.uint64(0x1249249249249249)
    return v


@njit(cache=True, nogil=True)
def triangle_codes(tris, lo, hi):
    """Morton codes of triangle centroids on a ``2**21`` grid per axis over a box.

    Parameters
    ----------
    tris : numpy.ndarray, shape (n, 3, 3), float32
    lo, hi : numpy.ndarray, shape (3,), float64
        The box (the soup's bounds); centroids outside are clamped to it.

    Returns
    -------
    numpy.ndarray, shape (n,), uint64
        Codes below ``2**63``; a triangle with a non-finite coordinate gets
        ``2**63`` (after every finite one).
    """
    n = tris.shape[0]
    out = np.empty(n, np.uint64)
    top = float((1 << BITS) - 1)
    scale = np.empty(3)
    for a in range(3):
        span = hi[a] - lo[a]
        scale[a] = top / span if span > 0 else 0.0
    for i in range(n):
        code = np.uint64(0)
        bad = False
        for a in range(3):
            c = (float(tris[i, 0, a]) + float(tris[i, 1, a]) + float(tris[i, 2, a])) / 3.0
            if not np.isfinite(c):
                bad = True
                break
            q = (c - lo[a]) * scale[a]
            q = min(top, max(0.0, q))
            code |= _spread(np.uint64(q)) << np.uint64(a)
        out[i] = np.uint64(1) << np.uint64(63) if bad else code
    return out
