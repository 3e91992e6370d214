"""Which tiles and windows a triangle may touch: conservative tile ranges and
window bins (numba, with the output arrays allocated in Python: a kernel that
allocates compiles numba's shape-checking helpers too)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, error_model="numpy")
def _tile_ranges(tris, mvp, width, height, tile, out):
    ntx = (width + tile - 1) // tile
    nty = (height + tile - 1) // tile
    for t in range(tris.shape[0]):
        minx = np.inf
        maxx = -np.inf
        miny = np.inf
        maxy = -np.inf
        behind = 0
        bad = False
        for i in range(3):
            x = tris[t, i, 0]
            y = tris[t, i, 1]
            z = tris[t, i, 2]
            bad |= not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z))
            cx = mvp[0, 0] * x + mvp[0, 1] * y + mvp[0, 2] * z + mvp[0, 3]
            cy = mvp[1, 0] * x + mvp[1, 1] * y + mvp[1, 2] * z + mvp[1, 3]
            cz = mvp[2, 0] * x + mvp[2, 1] * y + mvp[2, 2] * z + mvp[2, 3]
            cw = mvp[3, 0] * x + mvp[3, 1] * y + mvp[3, 2] * z + mvp[3, 3]
            if cz + cw < 0.0:
                behind += 1
                continue
            sxv = (cx / cw + 1.0) * 0.5 * width
            syv = (1.0 - cy / cw) * 0.5 * height
            minx = min(minx, sxv)
            maxx = max(maxx, sxv)
            miny = min(miny, syv)
            maxy = max(maxy, syv)
        # samples at centres: the box [minx, maxx] holds centres ceil(minx - .5) ..
        x0 = max(0.0, np.floor(minx - 1.0))
        x1 = min(width - 1.0, np.ceil(maxx + 1.0))
        y0 = max(0.0, np.floor(miny - 1.0))
        y1 = min(height - 1.0, np.ceil(maxy + 1.0))
        if bad or behind == 3:
            out[t, 0], out[t, 1], out[t, 2], out[t, 3] = 1, 1, 0, 0
        elif behind:  # crossing the near plane: the whole image
            out[t, 0], out[t, 1], out[t, 2], out[t, 3] = 0, 0, ntx - 1, nty - 1
        elif not (x0 <= x1 and y0 <= y1):
            out[t, 0], out[t, 1], out[t, 2], out[t, 3] = 1, 1, 0, 0
        else:
            out[t, 0] = int(x0) // tile
            out[t, 1] = int(y0) // tile
            out[t, 2] = int(x1) // tile
            out[t, 3] = int(y1) // tile


def triangle_tile_ranges(tris: np.ndarray, mvp: np.ndarray, width: int, height: int,
                         tile: int) -> np.ndarray:
    """Conservative tile range of every triangle.

    Parameters
    ----------
    tris : numpy.ndarray, shape (n, 3, 3), float32
    mvp : numpy.ndarray, shape (4, 4), float64
    width, height, tile : int
        Image and tile size in samples.

    Returns
    -------
    numpy.ndarray, shape (n, 4), int64
        ``tx0, ty0, tx1, ty1`` (inclusive); ``tx0 > tx1`` when the triangle is
        off-screen, behind the near plane, or has non-finite coordinates. A
        triangle crossing the near plane gets the whole image.
    """
    tris = np.ascontiguousarray(tris, np.float32).reshape(-1, 3, 3)
    out = np.empty((len(tris), 4), np.int64)
    _tile_ranges(tris, np.ascontiguousarray(mvp, np.float64), int(width), int(height),
                 int(tile), out)
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def _bin_count(ranges, wtiles_x, wtiles_y, nwx, counts):
    for t in range(ranges.shape[0]):
        if ranges[t, 0] > ranges[t, 2]:
            continue
        for wy in range(ranges[t, 1] // wtiles_y, ranges[t, 3] // wtiles_y + 1):
            for wx in range(ranges[t, 0] // wtiles_x, ranges[t, 2] // wtiles_x + 1):
                counts[wy * nwx + wx + 1] += 1


@njit(cache=True, nogil=True, error_model="numpy")
def _bin_fill(ranges, wtiles_x, wtiles_y, nwx, fill, index):
    for t in range(ranges.shape[0]):
        if ranges[t, 0] > ranges[t, 2]:
            continue
        for wy in range(ranges[t, 1] // wtiles_y, ranges[t, 3] // wtiles_y + 1):
            for wx in range(ranges[t, 0] // wtiles_x, ranges[t, 2] // wtiles_x + 1):
                w = wy * nwx + wx
                index[fill[w]] = t
                fill[w] += 1


def bin_by_window(ranges: np.ndarray, wtiles_x: int, wtiles_y: int, nwx: int, nwy: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Group triangle indices by the windows (blocks of ``wtiles_x x wtiles_y``
    tiles, ``nwx x nwy`` of them) their tile ranges overlap.

    Parameters
    ----------
    ranges : numpy.ndarray, shape (n, 4), int64
        :func:`triangle_tile_ranges`.

    Returns
    -------
    starts : numpy.ndarray, shape (nwx * nwy + 1,), int64
    index : numpy.ndarray, int64
        Triangles of window ``w`` are ``index[starts[w]:starts[w + 1]]``, in
        input order.
    """
    counts = np.zeros(nwx * nwy + 1, np.int64)
    _bin_count(ranges, wtiles_x, wtiles_y, nwx, counts)
    starts = np.cumsum(counts)
    index = np.empty(starts[-1], np.int64)
    _bin_fill(ranges, wtiles_x, wtiles_y, nwx, starts[:-1].copy(), index)
    return starts, index


@njit(cache=True, nogil=True, error_model="numpy")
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
