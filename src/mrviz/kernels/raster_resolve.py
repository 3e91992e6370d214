"""From drawn samples to fragments and pixels: a z-buffer window as fragments,
the per-key combines (nearest, k nearest), and the resolve of samples to uint8
pixels (supersampling, background, straight alpha).

Kernels that return new arrays are split into a numba pass that fills
arrays allocated here in Python (a kernel that allocates compiles numba's
shape-checking helpers too).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mrviz.kernels.composite import sort_segment

# --------------------------------------------------------------------------- z-buffer to fragments


@njit(cache=True, nogil=True, error_model="numpy")
def _count_covered(zb):
    m = 0
    for i in range(zb.shape[0]):
        m += zb[i] < np.inf
    return m


@njit(cache=True, nogil=True, error_model="numpy")
def _emit_window(zb, cb, win, tile, ntx, width, keys, dep, col):
    wx0, wy0, wx1, wy1 = win[0], win[1], win[2], win[3]
    ww = wx1 - wx0
    n = 0
    if tile <= 0:
        for y in range(wy0, wy1):
            for x in range(wx0, wx1):
                li = (y - wy0) * ww + (x - wx0)
                if zb[li] < np.inf:
                    keys[n] = np.uint64(y * width + x)
                    dep[n] = zb[li]
                    col[n] = cb[li]
                    n += 1
        return
    for ty in range(wy0 // tile, (wy1 + tile - 1) // tile):
        for tx in range(wx0 // tile, (wx1 + tile - 1) // tile):
            base = (ty * ntx + tx) * tile * tile
            for ly in range(tile):
                y = ty * tile + ly
                if y >= wy1:
                    break
                for lx in range(tile):
                    x = tx * tile + lx
                    if x >= wx1:
                        break
                    li = (y - wy0) * ww + (x - wx0)
                    if zb[li] < np.inf:
                        keys[n] = np.uint64(base + ly * tile + lx)
                        dep[n] = zb[li]
                        col[n] = cb[li]
                        n += 1


def emit_window(zb: np.ndarray, cb: np.ndarray, win: np.ndarray, tile: int, ntx: int,
                width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The covered samples of a dense window z-buffer as fragments in key order.

    Parameters
    ----------
    zb, cb : numpy.ndarray, shape ((wy1 - wy0) * (wx1 - wx0),)
        Depth (``inf`` = empty) and colour of the window ``win``; a tiled
        window must be aligned to tiles.
    win : numpy.ndarray, shape (4,), int64
    tile, ntx, width : int
        Key layout (tile-major, or row-major when ``tile`` is 0).

    Returns
    -------
    keys (m,) uint64, depth (m,) float32, color (m,) uint32
    """
    m = _count_covered(zb)
    keys = np.empty(m, np.uint64)
    dep = np.empty(m, np.float32)
    col = np.empty(m, np.uint32)
    _emit_window(zb, cb, np.asarray(win, np.int64), int(tile), int(ntx), int(width), keys, dep,
                 col)
    return keys, dep, col


@njit(cache=True, nogil=True, error_model="numpy")
def _dirty_rows(wt, ty_lo, ty_hi):
    r0 = wt[1] if ty_lo < 0 else max(ty_lo, wt[1])
    r1 = wt[3] if ty_hi < 0 else min(ty_hi, wt[3])
    return r0, r1


@njit(cache=True, nogil=True, error_model="numpy")
def _count_dirty(zb, win, wt, tile, dirty, ty_lo, ty_hi):
    wx0, wy0, wx1, wy1 = win[0], win[1], win[2], win[3]
    ww = wx1 - wx0
    nx = wt[2] - wt[0]
    r0, r1 = _dirty_rows(wt, ty_lo, ty_hi)
    m = 0
    for ty in range(r0, r1):
        for tx in range(wt[0], wt[2]):
            if dirty[(ty - wt[1]) * nx + (tx - wt[0])] == 0:
                continue
            for y in range(ty * tile, min((ty + 1) * tile, wy1)):
                row = (y - wy0) * ww - wx0
                for x in range(tx * tile, min((tx + 1) * tile, wx1)):
                    m += zb[row + x] < np.inf
    return m


@njit(cache=True, nogil=True, error_model="numpy")
def _emit_dirty(zb, cb, win, wt, tile, ntx, dirty, ty_lo, ty_hi, keys, dep, col):
    wx0, wy0, wx1, wy1 = win[0], win[1], win[2], win[3]
    ww = wx1 - wx0
    nx = wt[2] - wt[0]
    r0, r1 = _dirty_rows(wt, ty_lo, ty_hi)
    n = 0
    for ty in range(r0, r1):
        for tx in range(wt[0], wt[2]):
            f = (ty - wt[1]) * nx + (tx - wt[0])
            if dirty[f] == 0:
                continue
            dirty[f] = 0
            base = (ty * ntx + tx) * tile * tile
            for y in range(ty * tile, min((ty + 1) * tile, wy1)):
                row = (y - wy0) * ww - wx0
                kb = base + (y - ty * tile) * tile - tx * tile
                for x in range(tx * tile, min((tx + 1) * tile, wx1)):
                    li = row + x
                    if zb[li] < np.inf:
                        keys[n] = np.uint64(kb + x)
                        dep[n] = zb[li]
                        col[n] = cb[li]
                        zb[li] = np.inf
                        n += 1


def emit_dirty_tiles(zb: np.ndarray, cb: np.ndarray, win: np.ndarray, wt: np.ndarray, tile: int,
                     ntx: int, dirty: np.ndarray, ty_lo: int = -1, ty_hi: int = -1
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fragments of the flagged tiles of a dense window z-buffer, in key order,
    clearing those tiles (depth back to ``inf``) and their flags.

    Parameters
    ----------
    zb, cb : numpy.ndarray, shape (wh * ww,)
        Window buffers; the window ``win = (x0, y0, x1, y1)`` (samples) starts
        on a tile corner and its rows are ``ww = x1 - x0`` samples wide.
    wt : (tx0, ty0, tx1, ty1)
        The window in tiles.
    dirty : numpy.ndarray, uint8
        Tile flags (see :func:`mrviz.kernels.raster_bins.mark_dirty`).
    ty_lo, ty_hi : int
        Only tile rows ``ty_lo .. ty_hi - 1`` (default: the whole window).

    Returns
    -------
    keys (m,) uint64, depth (m,) float32, color (m,) uint32
    """
    win = np.asarray(win, np.int64)
    wt = np.asarray(wt, np.int64)
    m = _count_dirty(zb, win, wt, int(tile), dirty, int(ty_lo), int(ty_hi))
    keys = np.empty(m, np.uint64)
    dep = np.empty(m, np.float32)
    col = np.empty(m, np.uint32)
    _emit_dirty(zb, cb, win, wt, int(tile), int(ntx), dirty, int(ty_lo), int(ty_hi), keys, dep,
                col)
    return keys, dep, col


# --------------------------------------------------------------------------- combines


@njit(cache=True, nogil=True, error_model="numpy")
def strictly_increasing(keys):
    """True when ``keys`` has no equal or descending neighbours."""
    for i in range(1, keys.shape[0]):
        if keys[i] <= keys[i - 1]:
            return False
    return True


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _less(d1, c1, d2, c2):
    return d1 < d2 or (d1 == d2 and c1 < c2)


@njit(cache=True, nogil=True, error_model="numpy")
def _nearest_per_key(keys, depth, color, out):
    n = keys.shape[0]
    m = 0
    i = 0
    while i < n:
        best = i
        j = i + 1
        while j < n and keys[j] == keys[i]:
            if _less(depth[j], color[j], depth[best], color[best]):
                best = j
            j += 1
        out[m] = best
        m += 1
        i = j
    return m


def nearest_per_key(keys: np.ndarray, depth: np.ndarray, color: np.ndarray) -> np.ndarray:
    """Z-buffer combine: index of the nearest fragment of every run of equal keys.

    Parameters
    ----------
    keys : numpy.ndarray, shape (n,), uint64, sorted
    depth : numpy.ndarray, shape (n,), float32
    color : numpy.ndarray, shape (n,), uint32

    Returns
    -------
    numpy.ndarray, shape (m,), int64
        One index per distinct key, in key order (ties: smaller colour).
    """
    out = np.empty(len(keys), np.int64)
    return out[:_nearest_per_key(keys, depth, color, out)]


@njit(cache=True, nogil=True)
def _knearest_per_key(keys, depth, color, k, seg, out):
    n = keys.shape[0]
    m = 0
    i = 0
    while i < n:
        j = i + 1
        while j < n and keys[j] == keys[i]:
            j += 1
        s = seg[:j - i]
        for a in range(j - i):
            s[a] = i + a
        sort_segment(s, depth, color)
        for a in range(min(k, j - i)):
            out[m] = s[a]
            m += 1
        i = j
    return m


def knearest_per_key(keys: np.ndarray, depth: np.ndarray, color: np.ndarray, k: int
                     ) -> np.ndarray:
    """K-buffer combine: indices of the ``k`` nearest fragments of every key.

    Parameters
    ----------
    keys : numpy.ndarray, shape (n,), uint64, sorted
    depth : numpy.ndarray, shape (n,), float32
    color : numpy.ndarray, shape (n,), uint32
    k : int

    Returns
    -------
    numpy.ndarray, shape (m,), int64
        In key order, and by (depth, colour) within a key.
    """
    n = len(keys)
    out = np.empty(n, np.int64)
    seg = np.empty(n, np.int64)
    return out[:_knearest_per_key(keys, depth, color, int(k), seg, out)]


@njit(cache=True, nogil=True, error_model="numpy")
def zbuffer_scatter(local, depth, color, zb, cb):
    """Z-buffer fragments at sample indices ``local`` into ``zb``/``cb`` in place."""
    for i in range(local.shape[0]):
        li = local[i]
        if _less(depth[i], color[i], zb[li], cb[li]):
            zb[li] = depth[i]
            cb[li] = color[i]


# --------------------------------------------------------------------------- to pixels


@njit(cache=True, nogil=True, error_model="numpy")
def _opaque_rgba(zb, cb, out):
    for i in range(zb.shape[0]):
        if zb[i] < np.inf:
            c = cb[i]
            out[i, 0] = (c & 255) / 255.0
            out[i, 1] = ((c >> 8) & 255) / 255.0
            out[i, 2] = ((c >> 16) & 255) / 255.0
            out[i, 3] = 1.0


def opaque_rgba(zb: np.ndarray, cb: np.ndarray) -> np.ndarray:
    """Premultiplied RGBA (0..1) of a z-buffer, shape (n,) -> (n, 4) float32;
    empty samples are transparent."""
    out = np.zeros((len(zb), 4), np.float32)
    _opaque_rgba(zb, cb, out)
    return out


@njit(cache=True, nogil=True, inline="always")
def _straight_rgba(r, g, b, a, bg0, bg1, bg2, has_bg):
    """An averaged premultiplied sample (rounded to float32, as
    ``supersample_average`` stores it) to straight-alpha uint8, over the
    background ``bg0..bg2`` (0..255) when ``has_bg``. Scalars only: inlined, it
    costs no reference counting."""
    r = np.float64(np.float32(r))
    g = np.float64(np.float32(g))
    b = np.float64(np.float32(b))
    a = np.float64(np.float32(a))
    if has_bg:
        r = r + (1.0 - a) * (bg0 / 255.0)
        g = g + (1.0 - a) * (bg1 / 255.0)
        b = b + (1.0 - a) * (bg2 / 255.0)
        a = 1.0
    elif a > 0.0:
        r = r / a
        g = g / a
        b = b / a
    else:
        r = 0.0
        g = 0.0
        b = 0.0
    return (np.uint8(min(255.0, max(0.0, np.rint(r * 255.0)))),
            np.uint8(min(255.0, max(0.0, np.rint(g * 255.0)))),
            np.uint8(min(255.0, max(0.0, np.rint(b * 255.0)))),
            np.uint8(min(255.0, max(0.0, np.rint(a * 255.0)))))


@njit(cache=True, nogil=True)
def _resolve_uint8(premult, side, k, th, tw, bg, has_bg, out):
    inv = 1.0 / (k * k)
    for py in range(th):
        for px in range(tw):
            r = 0.0
            g = 0.0
            b = 0.0
            a = 0.0
            for sy in range(k):
                row = (py * k + sy) * side + px * k
                for sx in range(k):
                    i = row + sx
                    r += premult[i, 0]
                    g += premult[i, 1]
                    b += premult[i, 2]
                    a += premult[i, 3]
            out[py, px, 0], out[py, px, 1], out[py, px, 2], out[py, px, 3] = _straight_rgba(
                r * inv, g * inv, b * inv, a * inv, bg[0], bg[1], bg[2], has_bg)


def resolve_uint8(premult: np.ndarray, side: int, k: int, th: int, tw: int, bg: np.ndarray,
                  has_bg: bool) -> np.ndarray:
    """Average ``k x k`` samples and convert to straight-alpha uint8 RGBA in one pass.

    Parameters
    ----------
    premult : numpy.ndarray, shape (side * side, 4), float32
        Premultiplied samples of a square tile, row-major.
    side : int
        Tile side in samples.
    k : int
        Supersampling factor.
    th, tw : int
        Output size in pixels (``th * k, tw * k <= side``).
    bg : numpy.ndarray, shape (3,), float64
        Background colour 0..255, composited when ``has_bg``.

    Returns
    -------
    numpy.ndarray, shape (th, tw, 4), uint8
        Same values as ``to_uint8_rgba(supersample_average(...), bg)``.
    """
    out = np.empty((th, tw, 4), np.uint8)
    _resolve_uint8(premult, int(side), int(k), int(th), int(tw),
                   np.asarray(bg, np.float64), bool(has_bg), out)
    return out


@njit(cache=True, nogil=True)
def _opaque_pixels(zb, cb, stride, k, th, tw, bg, has_bg, out):
    if k == 1:  # a covered sample keeps its bytes; an empty one is the background or clear
        e0, e1, e2, e3 = _straight_rgba(0.0, 0.0, 0.0, 0.0, bg[0], bg[1], bg[2], has_bg)
        for py in range(th):
            row = py * stride
            for px in range(tw):
                i = row + px
                if zb[i] < np.inf:
                    c = cb[i]
                    out[py, px, 0] = c & 255
                    out[py, px, 1] = (c >> 8) & 255
                    out[py, px, 2] = (c >> 16) & 255
                    out[py, px, 3] = 255
                else:
                    out[py, px, 0] = e0
                    out[py, px, 1] = e1
                    out[py, px, 2] = e2
                    out[py, px, 3] = e3
        return
    inv = 1.0 / (k * k)
    for py in range(th):
        for px in range(tw):
            r = 0.0
            g = 0.0
            b = 0.0
            a = 0.0
            for sy in range(k):
                row = (py * k + sy) * stride + px * k
                for sx in range(k):
                    i = row + sx
                    if zb[i] < np.inf:
                        c = cb[i]
                        r += np.float32((c & 255) / 255.0)
                        g += np.float32(((c >> 8) & 255) / 255.0)
                        b += np.float32(((c >> 16) & 255) / 255.0)
                        a += 1.0
            out[py, px, 0], out[py, px, 1], out[py, px, 2], out[py, px, 3] = _straight_rgba(
                r * inv, g * inv, b * inv, a * inv, bg[0], bg[1], bg[2], has_bg)


def opaque_pixels(zb: np.ndarray, cb: np.ndarray, stride: int, k: int, th: int, tw: int,
                  bg: np.ndarray, has_bg: bool) -> np.ndarray:
    """A z-buffer straight to uint8 RGBA pixels: the bytes of
    ``resolve_uint8(opaque_rgba(zb, cb), ...)`` without the float samples between.

    Parameters
    ----------
    zb : numpy.ndarray, shape (n,), float32
        Depths, ``inf`` where empty; rows of ``stride`` samples.
    cb : numpy.ndarray, shape (n,), uint32
        Packed colours (red in the low byte).
    stride : int
        Samples per row of ``zb``/``cb``.
    k : int
        Supersampling factor.
    th, tw : int
        Output size in pixels (``tw * k <= stride``).
    bg : numpy.ndarray, shape (3,), float64
        Background colour 0..255, composited when ``has_bg``.

    Returns
    -------
    numpy.ndarray, shape (th, tw, 4), uint8
    """
    out = np.empty((th, tw, 4), np.uint8)
    _opaque_pixels(zb, cb, int(stride), int(k), int(th), int(tw), np.asarray(bg, np.float64),
                   bool(has_bg), out)
    return out


def supersample_average(img: np.ndarray, k: int) -> np.ndarray:
    """Average ``k x k`` blocks of samples.

    Parameters
    ----------
    img : numpy.ndarray, shape (h * k, w * k, c), float
        Premultiplied samples.

    Returns
    -------
    numpy.ndarray, shape (h, w, c), float32
    """
    if k == 1:
        return img.astype(np.float32, copy=False)
    hk, wk, c = img.shape
    return img.reshape(hk // k, k, wk // k, k, c).mean(axis=(1, 3), dtype=np.float64) \
        .astype(np.float32)


def to_uint8_rgba(premult: np.ndarray, background=None) -> np.ndarray:
    """Premultiplied float RGBA (0..1) to straight-alpha uint8 RGBA.

    Parameters
    ----------
    premult : numpy.ndarray, shape (..., 4)
    background : (r, g, b) 0..255, optional
        Composite over this opaque colour instead of leaving transparency.
    """
    p = premult.astype(np.float64)
    a = p[..., 3:4]
    if background is not None:
        bg = np.asarray(background, np.float64) / 255.0
        rgb = p[..., :3] + (1.0 - a) * bg
        alpha = np.ones_like(a)
    else:
        rgb = np.divide(p[..., :3], a, out=np.zeros_like(p[..., :3]), where=a > 0)
        alpha = a
    out = np.concatenate([rgb, alpha], axis=-1)
    return np.clip(np.rint(out * 255.0), 0, 255).astype(np.uint8)
