"""Compositing a tetrahedral mesh's fragments in the map, exactly (numba).

A map task owns a *leaf* of the mesh (a compact set of cells, see
:mod:`mrviz.io.tets`) and rasterises the faces of its cells alone
(:func:`mrviz.kernels.tet_faces.raster_faces`), so along a ray its fragments
bound the stretches inside its own cells. :func:`bucket_by_sample` groups a
window's fragments by sample (a counting sort), :func:`composite_leaf` integrates
each sample's stretches front to back into *partials*: premultiplied RGBA of
a run of stretches, with the depth where the run starts. The reduce
composites the few partials of a sample in depth order.

Exactness where leaves interleave along a ray: leaves' bounding boxes overlap
near their split planes (cells straddle them). Another leaf's cells can lie
inside this leaf's depth span only where the ray is inside an *overlap box*
(this leaf's box intersected with a neighbour's). A stretch (or a gap between
two of this leaf's cells) whose depth range meets a ray's interval in an
overlap box is not composited: its fragments go through as fragments (entry
with its cell, exit as ``-1``), exactly as the faces method sends all, and
it ends the current run. Every partial therefore spans a depth range that
holds nothing of any other leaf, and "over" in depth order is exact.

Records (:data:`MIXED_DTYPE`): ``cell >= 0`` a fragment entering that cell,
``-1`` a fragment leaving the leaf's cells (``v[0]`` the scalar), ``-2`` a
partial (``v`` premultiplied RGBA). At equal depths the reduce orders exits,
then partials, then entries (:func:`rank`).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mrviz.kernels.composite import sort_segment, sorted_run
from mrviz.kernels.raycast import _ray
from mrviz.kernels.volume_integrate import _segment, sample_cosine

MIXED_DTYPE = np.dtype([("depth", "<f4"), ("cell", "<i4"), ("v", "<f4", (4,))])
PARTIAL = -2


@njit(cache=True, nogil=True, inline="always")
def rank(cell):
    """Order at equal depth: exits (-1), partials (-2), entries (>= 0)."""
    if cell == -1:
        return np.uint32(0)
    if cell == PARTIAL:
        return np.uint32(1)
    return np.uint32(2)


@njit(cache=True, nogil=True)
def _box_depths(o, d, cosf, boxes, eps, lo, hi):
    """Depth intervals ``[lo[b], hi[b]]`` of the ray in each box (empty: lo > hi)."""
    for b in range(boxes.shape[0]):
        t0 = -np.inf
        t1 = np.inf
        for c in range(3):
            bl = boxes[b, 0, c] - eps
            bh = boxes[b, 1, c] + eps
            if d[c] == 0.0:
                if o[c] < bl or o[c] > bh:
                    t0 = np.inf
                continue
            ta = (bl - o[c]) / d[c]
            tb = (bh - o[c]) / d[c]
            if ta > tb:
                ta, tb = tb, ta
            t0 = max(t0, ta)
            t1 = min(t1, tb)
        lo[b] = t0 * cosf
        hi[b] = t1 * cosf


@njit(cache=True, nogil=True)
def _grow(ok, od, oc, ov, m, cap):
    ok2 = np.empty(cap, np.uint64)
    od2 = np.empty(cap, np.float32)
    oc2 = np.empty(cap, np.int32)
    ov2 = np.zeros((cap, 4), np.float32)
    ok2[:m] = ok[:m]
    od2[:m] = od[:m]
    oc2[:m] = oc[:m]
    ov2[:m] = ov[:m]
    return ok2, od2, oc2, ov2


@njit(cache=True, nogil=True)
def bucket_by_sample(local, depth, scalar, cell, nsamples):
    """Stable counting sort of a window's fragments by sample.

    Parameters
    ----------
    local : numpy.ndarray, shape (n,), uint64
        Sample of each fragment in the window, ``< nsamples`` (raster order).
    depth, scalar : numpy.ndarray, shape (n,), float32
    cell : numpy.ndarray, shape (n,), int32

    Returns
    -------
    starts : numpy.ndarray, shape (nsamples + 1,), int64
        Sample ``s``'s fragments are ``starts[s]:starts[s + 1]``, in raster order.
    depth, scalar, cell : numpy.ndarray, shape (n,)
        The fields in that order.
    """
    n = local.shape[0]
    starts = np.zeros(nsamples + 1, np.int64)
    for i in range(n):
        starts[local[i] + np.uint64(1)] += 1
    for q in range(nsamples):
        starts[q + 1] += starts[q]
    pos = starts[:nsamples].copy()
    d2 = np.empty(n, np.float32)
    s2 = np.empty(n, np.float32)
    c2 = np.empty(n, np.int32)
    for i in range(n):
        k = local[i]
        q = pos[k]
        pos[k] = q + 1
        d2[q] = depth[i]
        s2[q] = scalar[i]
        c2[q] = cell[i]
    return starts, d2, s2, c2


@njit(cache=True, nogil=True)
def composite_leaf(starts, depth, scalar, cell, win, tile, ntx, width, height, cam, boxes, eps,
                   xs, rgb, sig, tmin):
    """Partials and pass-through fragments of one leaf's fragments in a window.

    Parameters
    ----------
    starts, depth, scalar, cell
        A window's fragments by sample (:func:`bucket_by_sample`); ``cell``
        is the cell behind each fragment in this leaf, ``-1`` none.
    win : numpy.ndarray, shape (4,), int64
        The window ``x0, y0, x1, y1`` (sample ``s`` is ``(x0 + s % (x1 - x0),
        y0 + s // (x1 - x0))``).
    tile, ntx : int
        Output key layout (tile-major, tile side ``tile`` samples, ``ntx`` tiles a row).
    width, height : int
        Image size in samples.
    cam : numpy.ndarray, shape (17,)
        As :mod:`mrviz.kernels.raycast`.
    boxes : numpy.ndarray, shape (k, 2, 3), float64
        Overlap boxes of this leaf with its neighbours (world).
    eps : float
        Boxes are grown by this (world units), so rounding never makes a
        stretch composable that is not.
    xs, rgb, sig, tmin : the transfer function and early termination

    Returns
    -------
    keys : numpy.ndarray, shape (m,), uint64
    depth (m,) float32, cell (m,) int32, v (m, 4) float32
        The records' fields (see :data:`MIXED_DTYPE`).
    passed : int
        Fragments passed through.
    """
    n = depth.shape[0]
    cap = n // 2 + 64
    ok = np.empty(cap, np.uint64)
    od = np.empty(cap, np.float32)
    oc = np.empty(cap, np.int32)
    ov = np.zeros((cap, 4), np.float32)
    nb = boxes.shape[0]
    blo = np.empty(nb)
    bhi = np.empty(nb)
    o = np.empty(3)
    d = np.empty(3)
    acc = np.empty(4)
    idx = np.empty(64, np.int64)
    tie = np.empty(n, np.uint32)
    for q in range(n):
        tie[q] = rank(cell[q])
    ww = win[2] - win[0]
    m = 0
    passed = 0
    for s in range(starts.shape[0] - 1):
        i = starts[s]
        cnt = starts[s + 1] - i
        if cnt == 0:
            continue
        if cnt > idx.shape[0]:
            idx = np.empty(2 * cnt, np.int64)
        run = idx[:cnt]
        for q in range(cnt):
            run[q] = i + q
        sort_segment(run, depth, tie)
        if m + 2 * cnt + 2 > ok.shape[0]:  # at most a fragment and a partial per stretch
            ok, od, oc, ov = _grow(ok, od, oc, ov, m, 2 * (m + 2 * cnt + 2))
        x = win[0] + s % ww
        y = win[1] + s // ww
        ty = y // tile
        tx = x // tile
        key = np.uint64(((ty * ntx + tx) * tile + (y - ty * tile)) * tile + (x - tx * tile))
        _ray(cam, float(x), float(y), width, height, o, d)
        cosf = d[0] * cam[9] + d[1] * cam[10] + d[2] * cam[11]
        _box_depths(o, d, cosf, boxes, eps, blo, bhi)
        cosv = sample_cosine(float(x), float(y), width, height, cam[13], cam[14], cam[12] != 0)
        acc[0] = 0.0
        acc[1] = 0.0
        acc[2] = 0.0
        acc[3] = 1.0
        run_on = False
        run_d = 0.0
        prev_raw = False
        for q in range(cnt - 1):
            f = run[q]
            g = run[q + 1]
            d0 = float(depth[f])
            d1 = float(depth[g])
            hit = False
            for b in range(nb):
                if max(d0, blo[b]) <= min(d1, bhi[b]):
                    hit = True
                    break
            inside = cell[f] >= 0
            raw = inside and hit
            if raw or (hit and not inside):  # this stretch or gap ends the run
                if run_on and acc[3] < 1.0:
                    ok[m] = key
                    od[m] = run_d
                    oc[m] = PARTIAL
                    ov[m, 0] = acc[0]
                    ov[m, 1] = acc[1]
                    ov[m, 2] = acc[2]
                    ov[m, 3] = 1.0 - acc[3]
                    m += 1
                run_on = False
                acc[0] = 0.0
                acc[1] = 0.0
                acc[2] = 0.0
                acc[3] = 1.0
            if raw or prev_raw:  # the fragment goes through: entry, or the exit of a raw stretch
                ok[m] = key
                od[m] = depth[f]
                oc[m] = cell[f] if raw else -1
                ov[m, 0] = scalar[f]
                m += 1
                passed += 1
            if inside and not raw:
                if not run_on:
                    run_on = True
                    run_d = d0
                _segment(float(scalar[f]), float(scalar[g]), (d1 - d0) / cosv, xs, rgb, sig, acc)
                if acc[3] < tmin:
                    break  # everything behind is hidden, this leaf's and any other's
            prev_raw = raw
        else:
            if prev_raw:  # the last fragment closes a raw stretch
                f = run[cnt - 1]
                ok[m] = key
                od[m] = depth[f]
                oc[m] = -1
                ov[m, 0] = scalar[f]
                m += 1
                passed += 1
        if run_on and acc[3] < 1.0:
            ok[m] = key
            od[m] = run_d
            oc[m] = PARTIAL
            ov[m, 0] = acc[0]
            ov[m, 1] = acc[1]
            ov[m, 2] = acc[2]
            ov[m, 3] = 1.0 - acc[3]
            m += 1
    return ok[:m], od[:m], oc[:m], ov[:m], passed


@njit(cache=True, nogil=True)
def composite_mixed(local, depth, cell, v, tile, x0, y0, width, height, tan_v, aspect, ortho,
                    xs, rgb, sig, tmin):
    """Reduce: each sample's partials and passed-through fragments in depth
    order (ties by :func:`rank`), front to back with early termination.

    Parameters
    ----------
    local : numpy.ndarray, shape (n,), int64, non-decreasing
        Sample index inside the tile (tile side ``tile``, first sample ``(x0, y0)``).
    depth : numpy.ndarray, shape (n,), float32
    cell : numpy.ndarray, shape (n,), int32
    v : numpy.ndarray, shape (n, 4), float32

    Returns
    -------
    numpy.ndarray, shape (tile * tile, 4), float32
        Premultiplied RGBA.
    """
    out = np.zeros((tile * tile, 4), np.float32)
    acc = np.empty(4)
    n = local.shape[0]
    buf = np.empty(64, np.int64)
    tie = np.empty(n, np.uint32)
    for q in range(n):
        tie[q] = rank(cell[q])
    i = 0
    while i < n:
        buf, idx, j = sorted_run(buf, local, i, depth, tie)
        cnt = j - i
        li = local[i]
        cosv = sample_cosine(x0 + li % tile, y0 + li // tile, width, height, tan_v, aspect,
                             ortho)
        acc[0] = 0.0
        acc[1] = 0.0
        acc[2] = 0.0
        acc[3] = 1.0
        for q in range(cnt):
            f = idx[q]
            c = cell[f]
            if c == PARTIAL:
                w = acc[3]
                acc[0] += w * v[f, 0]
                acc[1] += w * v[f, 1]
                acc[2] += w * v[f, 2]
                acc[3] = w * (1.0 - v[f, 3])
            elif c >= 0 and q + 1 < cnt:
                g = idx[q + 1]
                if cell[g] != PARTIAL:
                    length = (float(depth[g]) - float(depth[f])) / cosv
                    _segment(float(v[f, 0]), float(v[g, 0]), length, xs, rgb, sig, acc)
            if acc[3] < tmin:
                break
        out[li, 0] = acc[0]
        out[li, 1] = acc[1]
        out[li, 2] = acc[2]
        out[li, 3] = 1.0 - acc[3]
        i = j
    return out


def overlap_boxes(boxes: np.ndarray, leaf: int, eps: float) -> np.ndarray:
    """Intersections of leaf ``leaf``'s box with every other leaf box it meets
    (grown by ``eps``), shape (k, 2, 3)."""
    a = boxes[leaf]
    lo = np.maximum(boxes[:, 0], a[0])
    hi = np.minimum(boxes[:, 1], a[1])
    meet = (lo <= hi + 2 * eps).all(axis=1)
    meet[leaf] = False
    return np.ascontiguousarray(np.stack([lo[meet], hi[meet]], axis=1))

