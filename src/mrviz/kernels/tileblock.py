"""Sparse tile blocks: what one map task has of one image tile.

A block holds, for a tile of ``S`` samples, the samples the task covered
(a coverage bit mask) and for each covered sample one or more *layers* of
``C`` 32-bit words (depth and colour of a surface fragment; premultiplied
RGBA and a depth interval of a volume partial; the caller decides what the
words mean), in sample order. Uncovered samples cost one bit. The layout,
in uint32 words::

    0  S       samples in the tile
    1  L       layers in the block
    2  C       words per layer
    3  flags   1: a count word per covered sample follows the mask (several
               layers per sample); 0: exactly one layer per covered sample
    4  mask    ceil(S / 32) words, bit ``i % 32`` of word ``i // 32``
    .. counts  (flags & 1) one word per covered sample
    .. layers  L * C words, layers of a sample consecutive

As in IceT's sparse images, blocks are composited without expanding them into
dense images first: :func:`merge_nearest` z-buffers the blocks of a tile into
one dense buffer, :func:`decode_layers` lists their layers for a depth sort.
"""

from __future__ import annotations

import numpy as np
from numba import njit

HEADER_WORDS = 4


@njit(cache=True, nogil=True, inline="always")
def _less(d1, c1, d2, c2):
    return d1 < d2 or (d1 == d2 and c1 < c2)


@njit(cache=True, nogil=True)
def _popcount(x):
    n = 0
    while x:
        x &= x - np.uint32(1)
        n += 1
    return n


@njit(cache=True, nogil=True)
def encode_window(zb, cb, win, wt, tile, ntx, dirty, ty_lo, ty_hi):
    """Blocks of the flagged tiles of a dense window z-buffer, clearing them.

    Parameters
    ----------
    zb : numpy.ndarray, shape (wh * ww,), float32
        Row-major window depth (``inf`` = empty); the window
        ``win = (x0, y0, x1, y1)`` (samples) starts on a tile corner.
    cb : numpy.ndarray, shape (wh * ww,), uint32
        Its packed colour.
    wt : numpy.ndarray, shape (4,), int64
        The window in tiles ``(tx0, ty0, tx1, ty1)``.
    tile : int
        Tile side in samples.
    ntx : int
        Tiles per image row (tile id = ``ty * ntx + tx``).
    dirty : numpy.ndarray, shape ((ty1 - ty0) * (tx1 - tx0),), uint8
        Tiles to encode (cleared with them).
    ty_lo, ty_hi : int
        Only tile rows ``ty_lo .. ty_hi - 1``.

    Returns
    -------
    tile_ids : numpy.ndarray, shape (m,), int64
    words : numpy.ndarray, shape (n,), uint32
        The blocks one after another (``C = 2``: depth bits, colour).
    offsets : numpy.ndarray, shape (m + 1,), int64
        Block ``i`` is ``words[offsets[i]:offsets[i + 1]]``.
    """
    wx0, wy0, wx1, wy1 = win[0], win[1], win[2], win[3]
    ww = wx1 - wx0
    nx = wt[2] - wt[0]
    S = tile * tile
    mw = (S + 31) // 32
    r0 = max(ty_lo, wt[1])
    r1 = min(ty_hi, wt[3])
    # pass 1: covered samples of each flagged tile
    ntiles = 0
    total = 0
    for ty in range(r0, r1):
        for tx in range(wt[0], wt[2]):
            if dirty[(ty - wt[1]) * nx + (tx - wt[0])] == 0:
                continue
            m = 0
            for y in range(ty * tile, min((ty + 1) * tile, wy1)):
                row = (y - wy0) * ww - wx0
                for x in range(tx * tile, min((tx + 1) * tile, wx1)):
                    if zb[row + x] < np.inf:
                        m += 1
            if m == 0:
                dirty[(ty - wt[1]) * nx + (tx - wt[0])] = 0
                continue
            ntiles += 1
            total += HEADER_WORDS + mw + 2 * m
    tile_ids = np.empty(ntiles, np.int64)
    offsets = np.zeros(ntiles + 1, np.int64)
    words = np.zeros(total, np.uint32)
    fz = zb.view(np.uint32)
    k = 0
    pos = 0
    for ty in range(r0, r1):
        for tx in range(wt[0], wt[2]):
            f = (ty - wt[1]) * nx + (tx - wt[0])
            if dirty[f] == 0:
                continue
            dirty[f] = 0
            tile_ids[k] = ty * ntx + tx
            words[pos] = S
            words[pos + 2] = 2
            mask0 = pos + HEADER_WORDS
            lay = mask0 + mw
            m = 0
            for y in range(ty * tile, min((ty + 1) * tile, wy1)):
                row = (y - wy0) * ww - wx0
                lrow = (y - ty * tile) * tile - tx * tile
                for x in range(tx * tile, min((tx + 1) * tile, wx1)):
                    li = row + x
                    if zb[li] < np.inf:
                        s = lrow + x
                        words[mask0 + (s >> 5)] |= np.uint32(1) << np.uint32(s & 31)
                        words[lay + 2 * m] = fz[li]
                        words[lay + 2 * m + 1] = cb[li]
                        zb[li] = np.inf
                        m += 1
            words[pos + 1] = m
            pos = lay + 2 * m
            k += 1
            offsets[k] = pos
    return tile_ids, words, offsets


@njit(cache=True, nogil=True, inline="always")
def _tile_run(tile_ids, local, i):
    """End of the run of layers of tile ``tile_ids[i]`` and its covered samples."""
    n = tile_ids.shape[0]
    j = i
    covered = 0
    while j < n and tile_ids[j] == tile_ids[i]:
        if j == i or local[j] != local[j - 1]:
            covered += 1
        j += 1
    return j, covered


@njit(cache=True, nogil=True)
def encode_layers(tile_ids, local, layers, tile_samples):
    """Blocks from layers sorted by (tile, sample), several per sample allowed.

    Parameters
    ----------
    tile_ids : numpy.ndarray, shape (n,), int64
        Tile of each layer (non-decreasing).
    local : numpy.ndarray, shape (n,), int64
        Sample index within the tile (non-decreasing within a tile).
    layers : numpy.ndarray, shape (n, C), uint32
        The layers' words, in the order they are to be kept.
    tile_samples : int
        ``S``.

    Returns
    -------
    tiles, words, offsets
        As :func:`encode_window`, with a count word per covered sample.
    """
    n = tile_ids.shape[0]
    C = layers.shape[1]
    S = tile_samples
    mw = (S + 31) // 32
    ntiles = 0
    total = 0
    i = 0
    while i < n:
        j, covered = _tile_run(tile_ids, local, i)
        ntiles += 1
        total += HEADER_WORDS + mw + covered + (j - i) * C
        i = j
    tiles = np.empty(ntiles, np.int64)
    offsets = np.zeros(ntiles + 1, np.int64)
    words = np.zeros(total, np.uint32)
    k = 0
    pos = 0
    i = 0
    while i < n:
        j, covered = _tile_run(tile_ids, local, i)
        tiles[k] = tile_ids[i]
        words[pos] = S
        words[pos + 1] = j - i
        words[pos + 2] = C
        words[pos + 3] = 1
        mask0 = pos + HEADER_WORDS
        cnt = mask0 + mw
        lay = cnt + covered
        c = -1
        for q in range(i, j):
            s = local[q]
            if q == i or s != local[q - 1]:
                c += 1
                words[mask0 + (s >> 5)] |= np.uint32(1) << np.uint32(s & 31)
            words[cnt + c] += 1
            for w in range(C):
                words[lay + (q - i) * C + w] = layers[q, w]
        pos = lay + (j - i) * C
        k += 1
        offsets[k] = pos
        i = j
    return tiles, words, offsets


@njit(cache=True, nogil=True)
def merge_nearest(words, offsets, zb, cb):
    """Z-buffer single-layer depth/colour blocks into dense ``zb``/``cb``.

    Parameters
    ----------
    words : numpy.ndarray, shape (n,), uint32
    offsets : numpy.ndarray, shape (m + 1,), int64
        The blocks of one tile.
    zb, cb : numpy.ndarray, shape (S,), float32 / uint32
        Updated in place: nearest depth, ties to the smaller colour (so the
        result does not depend on the order of the blocks).
    """
    fw = words.view(np.float32)
    for b in range(offsets.shape[0] - 1):
        pos = offsets[b]
        S = words[pos]
        mw = (S + 31) // 32
        mask0 = pos + HEADER_WORDS
        if words[pos + 3] & 1:
            raise ValueError("merge_nearest: block has several layers per sample")
        lay = mask0 + mw
        for wi in range(mw):
            bits = words[mask0 + wi]
            if bits == 0:
                continue
            for j in range(32):
                if (bits >> np.uint32(j)) & np.uint32(1):
                    s = wi * 32 + j
                    d = fw[lay]
                    c = words[lay + 1]
                    if _less(d, c, zb[s], cb[s]):
                        zb[s] = d
                        cb[s] = c
                    lay += 2


@njit(cache=True, nogil=True)
def count_layers(words, offsets):
    """Total layers in the blocks ``offsets`` of ``words``."""
    n = 0
    for b in range(offsets.shape[0] - 1):
        n += words[offsets[b] + 1]
    return n


@njit(cache=True, nogil=True)
def decode_layers(words, offsets):
    """Every layer of the blocks, with its sample index, in block order.

    Returns
    -------
    local : numpy.ndarray, shape (L,), int64
        Sample index of each layer (non-decreasing within a block).
    layers : numpy.ndarray, shape (L, C), uint32
    """
    L = count_layers(words, offsets)
    C = words[offsets[0] + 2] if offsets.shape[0] > 1 else 1
    local = np.empty(L, np.int64)
    layers = np.empty((L, C), np.uint32)
    q = 0
    for b in range(offsets.shape[0] - 1):
        pos = offsets[b]
        S = words[pos]
        if words[pos + 2] != C:
            raise ValueError("decode_layers: blocks with different layer widths")
        multi = words[pos + 3] & 1
        mw = (S + 31) // 32
        mask0 = pos + HEADER_WORDS
        covered = 0
        for wi in range(mw):
            covered += _popcount(words[mask0 + wi])
        cnt = mask0 + mw
        lay = cnt + (covered if multi else 0)
        c = 0
        for wi in range(mw):
            bits = words[mask0 + wi]
            if bits == 0:
                continue
            for j in range(32):
                if (bits >> np.uint32(j)) & np.uint32(1):
                    s = wi * 32 + j
                    reps = words[cnt + c] if multi else 1
                    for _ in range(reps):
                        local[q] = s
                        for w in range(C):
                            layers[q, w] = words[lay + w]
                        lay += C
                        q += 1
                    c += 1
    return local, layers


def encode_zbuffer(zb: np.ndarray, cb: np.ndarray, tile: int) -> np.ndarray:
    """One tile's dense z-buffer ``(S,)`` as a single block (words)."""
    win = np.array([0, 0, tile, tile], np.int64)
    wt = np.array([0, 0, 1, 1], np.int64)
    dirty = np.ones(1, np.uint8)
    _, words, _ = encode_window(zb.copy(), cb, win, wt, tile, 1, dirty, 0, 1)
    return words


# --------------------------------------------------------------------------- triangle blocks
#
# The sort-first unit: a tile's triangles instead of its samples. Layout, in
# uint32 words: n, has_normals, has_scalars, alpha (0..255, or 256: none), then
# n * 9 coordinates, [n * 9 normals], [n * 3 scalars], as float32 bits.

TRI_HEADER = 4


@njit(cache=True, nogil=True)
def pack_triangles(starts, index, tris, normals, scalars, alpha):
    """Triangle blocks of every tile that has triangles.

    Parameters
    ----------
    starts, index : numpy.ndarray, int64
        Triangles of tile ``t`` are ``index[starts[t]:starts[t + 1]]``
        (:func:`mrviz.kernels.raster.bin_by_window` with one tile a window).
    tris : numpy.ndarray, shape (n, 3, 3), float32
    normals : numpy.ndarray, shape (n, 3, 3) or (0, 3, 3), float32
    scalars : numpy.ndarray, shape (n, 3) or (0, 3), float32
    alpha : int
        Fragment alpha of these triangles (256: none).

    Returns
    -------
    tiles, words, offsets
        As :func:`encode_window`.
    """
    hn = normals.shape[0] > 0
    hs = scalars.shape[0] > 0
    per = 9 + (9 if hn else 0) + (3 if hs else 0)
    nt = starts.shape[0] - 1
    ntiles = 0
    total = 0
    for t in range(nt):
        m = starts[t + 1] - starts[t]
        if m:
            ntiles += 1
            total += TRI_HEADER + per * m
    tiles = np.empty(ntiles, np.int64)
    offsets = np.zeros(ntiles + 1, np.int64)
    words = np.empty(total, np.uint32)
    fw = words.view(np.float32)
    k = 0
    pos = 0
    for t in range(nt):
        m = starts[t + 1] - starts[t]
        if m == 0:
            continue
        tiles[k] = t
        words[pos] = m
        words[pos + 1] = 1 if hn else 0
        words[pos + 2] = 1 if hs else 0
        words[pos + 3] = alpha
        q = pos + TRI_HEADER
        for i in range(starts[t], starts[t + 1]):
            j = index[i]
            for a in range(3):
                for b in range(3):
                    fw[q] = tris[j, a, b]
                    q += 1
        if hn:
            for i in range(starts[t], starts[t + 1]):
                j = index[i]
                for a in range(3):
                    for b in range(3):
                        fw[q] = normals[j, a, b]
                        q += 1
        if hs:
            for i in range(starts[t], starts[t + 1]):
                j = index[i]
                for a in range(3):
                    fw[q] = scalars[j, a]
                    q += 1
        pos = q
        k += 1
        offsets[k] = pos
    return tiles, words, offsets


def unpack_triangles(words: np.ndarray) -> tuple[np.ndarray, np.ndarray | None,
                                                 np.ndarray | None, int | None]:
    """One triangle block: ``tris (n, 3, 3)``, ``normals (n, 3, 3)`` or None,
    ``scalars (n, 3)`` or None (float32 views), and its alpha (None: none)."""
    n, hn, hs, alpha = (int(v) for v in words[:TRI_HEADER])
    f = words.view(np.float32)
    q = TRI_HEADER
    tris = f[q:q + 9 * n].reshape(n, 3, 3)
    q += 9 * n
    normals = scalars = None
    if hn:
        normals = f[q:q + 9 * n].reshape(n, 3, 3)
        q += 9 * n
    if hs:
        scalars = f[q:q + 3 * n].reshape(n, 3)
    return tris, normals, scalars, None if alpha > 255 else alpha
