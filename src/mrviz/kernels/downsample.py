"""Halving RGBA images for image pyramids (numba)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def halve_rgba(block, eh, ew, h, w):
    """Average 2 x 2 pixels of a straight-alpha RGBA block in premultiplied colour.

    Parameters
    ----------
    block : numpy.ndarray, shape (H, W, 4), uint8
        The children, straight alpha; only ``block[:eh, :ew]`` is image (the
        last row and column are repeated past it, as a box filter at an odd
        edge needs).
    h, w : int
        Output size (``2h >= eh``, ``2w >= ew``).

    Returns
    -------
    numpy.ndarray, shape (h, w, 4), uint8
        Straight alpha, rounded to nearest (transparent pixels do not darken
        their neighbours: colour is averaged premultiplied).
    """
    out = np.zeros((h, w, 4), np.uint8)
    inv = np.float32(1.0 / 255.0)
    for y in range(h):
        y0 = min(2 * y, eh - 1)
        y1 = min(2 * y + 1, eh - 1)
        for x in range(w):
            x0 = min(2 * x, ew - 1)
            x1 = min(2 * x + 1, ew - 1)
            r = np.float32(0.0)
            g = np.float32(0.0)
            b = np.float32(0.0)
            a = np.float32(0.0)
            for yy in (y0, y1):
                for xx in (x0, x1):
                    al = np.float32(block[yy, xx, 3]) * inv
                    r += np.float32(block[yy, xx, 0]) * inv * al
                    g += np.float32(block[yy, xx, 1]) * inv * al
                    b += np.float32(block[yy, xx, 2]) * inv * al
                    a += al
            a *= np.float32(0.25)
            if a <= 0.0:
                continue
            s = np.float32(0.25) / a
            out[y, x, 0] = np.uint8(min(255.0, np.rint(r * s * 255.0)))
            out[y, x, 1] = np.uint8(min(255.0, np.rint(g * s * 255.0)))
            out[y, x, 2] = np.uint8(min(255.0, np.rint(b * s * 255.0)))
            out[y, x, 3] = np.uint8(min(255.0, np.rint(a * 255.0)))
    return out
