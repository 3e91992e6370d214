"""Where runs of triangles lie: the world bounding box of each unit of
consecutive triangles, in one pass (for the render map's window-major
drawing, which reads again only the units that may touch a window)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def unit_boxes(tris, unit):
    """Bounding box of the finite triangles of every run of ``unit`` triangles.

    Parameters
    ----------
    tris : numpy.ndarray, shape (n, 3, 3), float32
    unit : int
        Triangles per run (the last run may be shorter).

    Returns
    -------
    lo, hi : numpy.ndarray, shape (ceil(n / unit), 3), float64
        Min and max corner of each run's triangles with finite coordinates
        (``lo > hi`` when a run has none).
    bad : int
        Triangles with a non-finite coordinate (left out of the boxes).
    """
    n = tris.shape[0]
    k = (n + unit - 1) // unit
    lo = np.empty((k, 3), np.float64)
    hi = np.empty((k, 3), np.float64)
    bad = 0
    for u in range(k):
        l0 = l1 = l2 = np.inf
        h0 = h1 = h2 = -np.inf
        for t in range(u * unit, min(n, (u + 1) * unit)):
            f = 0.0
            for i in range(3):
                for j in range(3):
                    f += np.float64(tris[t, i, j])
            if f - f != 0.0:  # a NaN or an infinity among the nine (no float32 sum overflows)
                bad += 1
                continue
            for i in range(3):
                x, y, z = tris[t, i, 0], tris[t, i, 1], tris[t, i, 2]
                l0, l1, l2 = min(l0, x), min(l1, y), min(l2, z)
                h0, h1, h2 = max(h0, x), max(h1, y), max(h2, z)
        lo[u, 0], lo[u, 1], lo[u, 2] = l0, l1, l2
        hi[u, 0], hi[u, 1], hi[u, 2] = h0, h1, h2
    return lo, hi, bad
