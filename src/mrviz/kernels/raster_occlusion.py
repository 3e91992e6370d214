"""Occlusion culling of triangle groups against the z-buffer (one level of hierarchical z).

A chunk of triangles in Morton order of their centroids is cut into groups of
:data:`GROUP` consecutive triangles, each in a small world box
(:func:`mrviz.kernels.footprint.unit_boxes`, once for every view). For a
view, a group's box gives a rectangle of tiles of :data:`OCC_TILE` ² samples
and a lower bound of the depth of any sample its triangles can write
(:func:`group_rects`: the least eye depth of the box's corners, rounded down
to float32; every path clamps a sample's depth to at least
``float32(min(vertex depths))``). The groups are
drawn nearest bound first (:func:`draw_groups`), and a group is skipped when
every tile of its rectangle already holds only depths strictly nearer than
its bound: none of its samples could win or tie the z-test.

The z-buffer then holds the bytes of drawing every triangle, because the
z-test (nearest wins, ties to the smaller colour) does not depend on the
order and a skipped group would have changed no sample. A tile's farthest
depth is recomputed after a group is drawn over it; a stale one is never
nearer than the truth (depths only decrease), so it is a safe bound.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mrviz.kernels import raster_draw as D
from mrviz.kernels import raster_setup as S

#: Triangles a group (at most ``raster_setup.VCH``: one sub-batch of the kernel).
GROUP = 128
#: Side of a culling tile, samples.
OCC_TILE = 8
_NO_ORDER = np.empty(0, np.int64)


@njit(cache=True, nogil=True, error_model="numpy")
def group_rects(lo, hi, P, win, tile, rect, gz):
    """Each group's rectangle of culling tiles in the window and its depth bound.

    Parameters
    ----------
    lo, hi : numpy.ndarray, shape (ng, 3), float64
        The groups' boxes of finite triangles
        (:func:`mrviz.kernels.footprint.unit_boxes`; ``lo > hi``: none).
    P : numpy.ndarray, shape (raster_setup.NP,), float64
        The view (as the kernels take it).
    win : numpy.ndarray, shape (4,), int64
        ``x0, y0, x1, y1`` (half-open, samples).
    tile : int
        Culling tile side, samples.
    rect : numpy.ndarray, shape (ng, 4), int64
        Out: first and last tile ``tx0, ty0, tx1, ty1`` (inclusive, counted from
        the window's corner) that the group's samples can fall in; ``tx0 > tx1``
        when the group cannot touch the window.
    gz : numpy.ndarray, shape (ng,), float32
        Out: no sample of the group is nearer.
    """
    ntx = (win[2] - win[0] + tile - 1) // tile
    nty = (win[3] - win[1] + tile - 1) // tile
    hw = P[S.P_HW] / S.SUB  # width / 2, samples
    hh = P[S.P_HH] / S.SUB
    ex, ey, ez = P[S.P_EYE], P[S.P_EYE + 1], P[S.P_EYE + 2]
    fx, fy, fz = P[S.P_FWD], P[S.P_FWD + 1], P[S.P_FWD + 2]
    for g in range(lo.shape[0]):
        if not lo[g, 0] <= hi[g, 0]:  # no finite triangle: nothing to draw
            rect[g, 0], rect[g, 1], rect[g, 2], rect[g, 3] = 1, 1, 0, 0
            gz[g] = np.inf
            continue
        xmin, xmax, ymin, ymax = np.inf, -np.inf, np.inf, -np.inf
        zmin = np.inf
        scale = 0.0
        proj = True
        for c in range(8):
            x = hi[g, 0] if c & 1 else lo[g, 0]
            y = hi[g, 1] if c & 2 else lo[g, 1]
            z = hi[g, 2] if c & 4 else lo[g, 2]
            zmin = min(zmin, (x - ex) * fx + (y - ey) * fy + (z - ez) * fz)
            scale = max(scale, abs(x - ex) + abs(y - ey) + abs(z - ez))
            cw = P[12] * x + P[13] * y + P[14] * z + P[15]
            if not cw > 0.0:  # a corner at or behind the eye: no projected bound
                proj = False
                continue
            sx = (((P[0] * x + P[1] * y + P[2] * z + P[3]) / cw) + 1.0) * hw
            sy = (1.0 - ((P[4] * x + P[5] * y + P[6] * z + P[7]) / cw)) * hh
            xmin, xmax = min(xmin, sx), max(xmax, sx)
            ymin, ymax = min(ymin, sy), max(ymax, sy)
        # a margin for the roundings of the vertex depths (relative to the terms)
        bound = zmin - 1e-9 * scale
        b32 = np.float32(bound)
        if float(b32) > bound:
            b32 = np.nextafter(b32, np.float32(-np.inf))
        gz[g] = b32
        proj &= np.isfinite(xmin + xmax + ymin + ymax)
        if not proj:
            rect[g, 0], rect[g, 1], rect[g, 2], rect[g, 3] = 0, 0, ntx - 1, nty - 1
            continue
        # a sample of the snapped vertices' box, one sample of margin
        x0 = max(float(win[0]), np.floor(xmin) - 1.0)
        x1 = min(float(win[2] - 1), np.ceil(xmax) + 1.0)
        y0 = max(float(win[1]), np.floor(ymin) - 1.0)
        y1 = min(float(win[3] - 1), np.ceil(ymax) + 1.0)
        if x0 > x1 or y0 > y1:
            rect[g, 0], rect[g, 1], rect[g, 2], rect[g, 3] = 1, 1, 0, 0
            continue
        rect[g, 0] = (np.int64(x0) - win[0]) // tile
        rect[g, 1] = (np.int64(y0) - win[1]) // tile
        rect[g, 2] = (np.int64(x1) - win[0]) // tile
        rect[g, 3] = (np.int64(y1) - win[1]) // tile


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _tile_max(zb, ww, wh, tile, tx, ty):
    x0 = tx * tile
    y0 = ty * tile
    x1 = min(ww, x0 + tile)
    y1 = min(wh, y0 + tile)
    m = np.float32(-np.inf)
    for y in range(y0, y1):
        for x in range(x0, x1):
            m = max(m, zb[y * ww + x])
    return m


@njit(cache=True, nogil=True, error_model="numpy")
def tile_zmax(zb, ww, wh, tile, tz):
    """The farthest depth of each culling tile of a window's z-buffer.

    Parameters
    ----------
    zb : numpy.ndarray, shape (wh * ww,), float32
    ww, wh, tile : int
    tz : numpy.ndarray, shape (ceil(wh / tile) * ceil(ww / tile),), float32
        Out, row-major.
    """
    ntx = (ww + tile - 1) // tile
    nty = (wh + tile - 1) // tile
    for ty in range(nty):
        for tx in range(ntx):
            tz[ty * ntx + tx] = _tile_max(zb, ww, wh, tile, tx, ty)


@njit(cache=True, nogil=True, error_model="numpy")
def update_tiles(zb, ww, wh, tile, tz, tx0, ty0, tx1, ty1, ntris, nfrag):
    """The farthest depths of tiles ``tx0..tx1, ty0..ty1`` again after a group of
    ``ntris`` triangles covered ``nfrag`` samples there, unless that costs
    much more than drawing it did (a stale bound stays safe)."""
    if (tx1 - tx0 + 1) * (ty1 - ty0 + 1) * tile * tile > 64 * ntris + 4 * nfrag:
        return
    ntx = (ww + tile - 1) // tile
    for ty in range(ty0, ty1 + 1):
        for tx in range(tx0, tx1 + 1):
            tz[ty * ntx + tx] = _tile_max(zb, ww, wh, tile, tx, ty)


@njit(cache=True, nogil=True, error_model="numpy")
def draw_groups(tris, vnorm, starts, gorder, i0, rect, gz, P, win, cull, zb, cb, F, lists, general,
                tz, tile):
    """Z-buffer the groups ``gorder[i0:]`` in that order, skipping the hidden ones
    (:func:`mrviz.kernels.raster_draw.zbuffer` for each drawn group), until a
    group leaves triangles to the general kernel.

    Parameters
    ----------
    tris, vnorm, P, win, cull, zb, cb, F, lists, general :
        As :func:`mrviz.kernels.raster_draw.zbuffer` (``general`` holds at
        least ``raster_setup.VCH`` indices).
    starts : numpy.ndarray, shape (ng + 1,), int64
        Group ``g`` is triangles ``starts[g]:starts[g + 1]`` (at most ``VCH``).
    gorder : numpy.ndarray, shape (ng,), int64
    rect, gz :
        :func:`group_rects`.
    tz : numpy.ndarray, float32
        :func:`tile_zmax` of ``zb``, kept up to date.
    tile : int

    Returns
    -------
    i : int
        Where to resume: ``ng`` when done, else one past the group whose
        ``ngeneral`` triangles are in ``general``: the caller draws them, then
        :func:`update_tiles` that group's rectangle (``fragments`` counts the
        group's others so far).
    ngeneral, fragments, culled : int
        Triangles written to ``general``, samples covered, triangles culled.
    """
    ww = win[2] - win[0]
    wh = win[3] - win[1]
    ntx = (ww + tile - 1) // tile
    nfrag = 0
    nculled = 0
    for i in range(i0, gorder.shape[0]):
        g = gorder[i]
        a, b = starts[g], starts[g + 1]
        tx0, ty0, tx1, ty1 = rect[g, 0], rect[g, 1], rect[g, 2], rect[g, 3]
        bound = gz[g]
        hidden = True
        for ty in range(ty0, ty1 + 1):
            for tx in range(tx0, tx1 + 1):
                if not tz[ty * ntx + tx] < bound:
                    hidden = False
                    break
            if not hidden:
                break
        if hidden:  # also a group outside the window (an empty rectangle)
            nculled += b - a
            continue
        _, ng, nf, _ = D.zbuffer(tris, vnorm, _NO_ORDER, False, a, b, P, win, cull, zb, cb, F,
                                  lists, general)
        nfrag += nf
        if ng:
            return i + 1, ng, nfrag, nculled
        update_tiles(zb, ww, wh, tile, tz, tx0, ty0, tx1, ty1, b - a, nf)
    return gorder.shape[0], 0, nfrag, nculled
