"""Ray casting of structured grids (numba; ``nogil``, so threads can cast bands at once).

One ray march, :func:`_march`, serves both splits of a grid render:

* :func:`cast_rays` (image space, sort-first): the rays of whole image tiles
  through the whole volume, so early termination and empty-space skipping
  are complete and each sample's finished colour is the output;
* :func:`cast_brick` (object space, sort-last): the rays that meet one brick,
  through that brick only, into a partial image composited later.

Samples sit at ``t = k * dt`` along every ray (``t`` the distance from the
ray origin), shared by all bricks, plus the entry and exit of the box being
marched. Between two samples the scalar is linear (trilinear interpolation at
the samples). A full step is looked up in the pre-integration table
(:mod:`mrviz.kernels.preintegrate`: nearest nodes where that is accurate,
else bilinear); the shorter first and last pieces, and
every piece when ``exact`` is set, are integrated exactly
(:func:`mrviz.kernels.volume_integrate._segment`, the oracle).

Empty space: the grid is cut into blocks of ``cell`` voxels per side with a
flag each (``opaque``, from :func:`mrviz.kernels.preintegrate.opaque_cells`).
The flags are dilated by one block (a block is transparent only when the
scalar range of it and its 26 neighbours is), so every segment between two
samples in a transparent block or its neighbours is empty: a ray that reaches
a transparent block goes on from its last sample, and skipping changes
nothing in the image. Front to back, a ray stops when its
transmittance falls below ``tmin``.

Non-finite values: a sample whose interpolated value is NaN or infinite (a
NaN or infinite voxel among its cell's corners) makes the two segments that
touch it transparent.

Coordinates: kernel axes ``x, y, z`` are array axes ``2, 1, 0`` of
``data[z, y, x]``; index position = ``(world[axis_world[c]] - org[c]) *
inv_sp[c]``; the camera array is as in :func:`mrviz.kernels.volume_integrate`.
The values of ``data`` are mapped by ``a * v + b`` (a NIfTI scaling) after
interpolation (exact, as both are linear).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from mrviz.kernels.volume_integrate import _segment


@njit(cache=True, nogil=True, inline="always")
def _ray(cam, x, y, width, height, o, d):
    """World origin ``o`` and unit direction ``d`` of sample ``(x, y)``; returns
    the ray parameter of the near plane."""
    ny_ = 1.0 - 2.0 * (y + 0.5) / height
    nx_ = 2.0 * (x + 0.5) / width - 1.0
    tan_v = cam[13]
    aspect = cam[14]
    oh = cam[15]
    if cam[12] != 0.0:
        for c in range(3):
            o[c] = (cam[c] + nx_ * oh * aspect * 0.5 * cam[3 + c]
                    + ny_ * oh * 0.5 * cam[6 + c])
            d[c] = cam[9 + c]
    else:
        for c in range(3):
            o[c] = cam[c]
            d[c] = cam[9 + c] + nx_ * tan_v * aspect * cam[3 + c] + ny_ * tan_v * cam[6 + c]
        dn = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        for c in range(3):
            d[c] /= dn
    return cam[16] / (d[0] * cam[9] + d[1] * cam[10] + d[2] * cam[11])


@njit(cache=True, nogil=True, inline="always")
def _clip_box(o, d, axis_world, inv_sp, org, box_lo, box_hi, oi, di, t0):
    """Index-space ray ``oi + t di`` and its parameter range ``(t0, t1)`` in the box."""
    t1 = np.inf
    for c in range(3):
        w = axis_world[c]
        oi[c] = (o[w] - org[c]) * inv_sp[c]
        di[c] = d[w] * inv_sp[c]
        if di[c] == 0.0:
            if oi[c] < box_lo[c] or oi[c] > box_hi[c]:
                t1 = -1.0
            continue
        ta = (box_lo[c] - oi[c]) / di[c]
        tb = (box_hi[c] - oi[c]) / di[c]
        if ta > tb:
            ta, tb = tb, ta
        t0 = max(t0, ta)
        t1 = min(t1, tb)
    return t0, t1


#: numba's fast-math flags for the march: fused multiply-adds, reciprocal and
#: approximate functions; not ``nnan``/``ninf``, which would drop the tests for
#: non-finite samples.
_FASTMATH = {"contract", "arcp", "afn"}


@njit(cache=True, nogil=True, _nrt=False, fastmath=_FASTMATH)
def _sample(flat, nx, nxy, ix, iy, iz, px, py, pz):
    """Trilinear value at local index position ``(px, py, pz)`` (a call: for
    the few samples off the march's cached cell)."""
    ci = min(max(int(px), 0), ix)
    cj = min(max(int(py), 0), iy)
    ck = min(max(int(pz), 0), iz)
    uo = np.uint64(ck * nxy + cj * nx + ci)
    u1 = np.uint64(1)
    unx = np.uint64(nx)
    unx1 = np.uint64(nx + 1)
    fx = px - ci
    fy = py - cj
    fz = pz - ck
    c00 = float(flat[uo]) + (float(flat[uo + u1]) - float(flat[uo])) * fx
    c01 = float(flat[uo + unx]) + (float(flat[uo + unx1]) - float(flat[uo + unx])) * fx
    uo += np.uint64(nxy)
    c10 = float(flat[uo]) + (float(flat[uo + u1]) - float(flat[uo])) * fx
    c11 = float(flat[uo + unx]) + (float(flat[uo + unx1]) - float(flat[uo + unx])) * fx
    c0 = c00 + (c01 - c00) * fy
    c1 = c10 + (c11 - c10) * fy
    return c0 + (c1 - c0) * fz


@njit(cache=True, nogil=True, _nrt=False, fastmath=_FASTMATH)
def _march(flat, nx, ny, nz, lox, loy, loz, a, b, ox, oy, oz, dx, dy, dz, t0, t1, dt, ftab, nodes,
           tlo, tinv, nearest, exact, xs, rgb, sig, tmin, oflat, nbx, nby, nbz, cell, topx, topy,
           topz, acc):
    """Integrate ``t0 .. t1`` of one ray front to back into ``acc`` (r, g, b, T).

    The ray is ``o + t d`` in global index coordinates; ``flat`` holds samples
    ``[z, y, x]`` at ``z * nx * ny + y * nx + x`` of a box whose sample 0 is
    global index ``lo`` (at least 2 samples per axis); ``ftab`` the flattened
    pre-integration table of ``nodes`` x ``nodes`` entries; ``oflat`` the
    flattened ``(nbz, nby, nbx)`` block flags; ``top`` the whole grid's last
    sample index per axis. Compiled without reference counting (called once
    a ray, no arrays made): no atomic count per array argument. Returns the
    samples taken.

    The march goes block by block: where the ray leaves the block and
    whether it may emit, then the block's samples in a loop of their own (no
    block test a sample). Table lookups and compositing are in float32, the
    table's own type (no conversion per table read); positions and the
    trilinear interpolation stay in float64.
    """
    nxy = nx * ny
    ix = nx - 2
    iy = ny - 2
    iz = nz - 2
    u1 = np.uint64(1)
    unx = np.uint64(nx)
    unx1 = np.uint64(nx + 1)
    unxy = np.uint64(nxy)
    last_node = nodes - 1  # tables have at least 2 nodes
    top_node = float(last_node)
    row = np.uint64(4 * nodes)
    e1 = np.uint64(1)
    e2 = np.uint64(2)
    e3 = np.uint64(3)
    e4 = np.uint64(4)
    e5 = np.uint64(5)
    e6 = np.uint64(6)
    e7 = np.uint64(7)
    invc = 1.0 / cell
    sx = dx * dt
    sy = dy * dt
    sz = dz * dt
    # local origin of the ray (sample positions relative to flat's sample 0)
    qx = ox - lox
    qy = oy - loy
    qz = oz - loz
    f1 = np.float32(1.0)
    r = np.float32(acc[0])
    g = np.float32(acc[1])
    bl = np.float32(acc[2])
    tr = np.float32(acc[3])
    ftmin = np.float32(tmin)
    taken = 0
    cell_o = np.uint64(0xFFFFFFFFFFFFFFFF)  # none yet
    a0 = a1 = a2 = a3 = b0 = b1 = b2 = b3 = 0.0
    # the front sample, at t0
    tp = t0
    sp = a * _sample(flat, nx, nxy, ix, iy, iz, qx + t0 * dx, qy + t0 * dy, qz + t0 * dz) + b
    taken += 1
    fp = math.isfinite(sp)
    chained = False  # ii, fu hold sp's table coordinate
    ii = 0
    fu = np.float32(0.0)
    k = math.floor(t0 / dt) + 1.0
    klast = math.floor(t1 / dt)
    ended = False
    while k <= klast:
        px = qx + k * sx
        py = qy + k * sy
        pz = qz + k * sz
        # a new block: where the ray leaves it, and may it emit?
        gx = px + lox
        gy = py + loy
        gz = pz + loz
        bx = min(max(int(gx * invc), 0), nbx - 1)
        by = min(max(int(gy * invc), 0), nby - 1)
        bz = min(max(int(gz * invc), 0), nbz - 1)
        te = np.inf
        if dx > 0.0:
            te = min(te, (min((bx + 1) * cell, topx) - ox) / dx)
        elif dx < 0.0:
            te = min(te, (bx * cell - ox) / dx)
        if dy > 0.0:
            te = min(te, (min((by + 1) * cell, topy) - oy) / dy)
        elif dy < 0.0:
            te = min(te, (by * cell - oy) / dy)
        if dz > 0.0:
            te = min(te, (min((bz + 1) * cell, topz) - oz) / dz)
        elif dz < 0.0:
            te = min(te, (bz * cell - oz) / dz)
        kexit = max(k, math.floor(te / dt))
        if oflat[(bz * nby + by) * nbx + bx] == 0:
            # a transparent block: every segment from a sample in it or
            # in a neighbour to another is empty (the flags are dilated
            # by one block), so go on from the block's last sample
            k = min(kexit, klast)
            tp = k * dt
            sp = a * _sample(flat, nx, nxy, ix, iy, iz, qx + k * sx, qy + k * sy,
                             qz + k * sz) + b
            taken += 1
            fp = math.isfinite(sp)
            u = min(max((sp - tlo) * tinv, 0.0), top_node)
            ii = min(int(u), last_node - 1)
            fu = np.float32(u - ii)
            chained = not exact
            k += 1.0
            continue
        kend = min(kexit, klast)
        while k <= kend:  # the samples in this block
            tn = k * dt
            px = qx + k * sx
            py = qy + k * sy
            pz = qz + k * sz
            ci = min(max(int(px), 0), ix)
            cj = min(max(int(py), 0), iy)
            ck = min(max(int(pz), 0), iz)
            uo = np.uint64(ck * nxy + cj * nx + ci)
            if uo != cell_o:  # a new cell: its 8 corners (half-voxel steps reuse them)
                cell_o = uo
                a0 = float(flat[uo])
                a1 = float(flat[uo + u1])
                a2 = float(flat[uo + unx])
                a3 = float(flat[uo + unx1])
                uo += unxy
                b0 = float(flat[uo])
                b1 = float(flat[uo + u1])
                b2 = float(flat[uo + unx])
                b3 = float(flat[uo + unx1])
            fx = px - ci
            fy = py - cj
            fz = pz - ck
            c00 = a0 + (a1 - a0) * fx
            c01 = a2 + (a3 - a2) * fx
            c10 = b0 + (b1 - b0) * fx
            c11 = b2 + (b3 - b2) * fx
            c0 = c00 + (c01 - c00) * fy
            c1 = c10 + (c11 - c10) * fy
            sn = a * (c0 + (c1 - c0) * fz) + b
            taken += 1
            fn = math.isfinite(sn)
            if not (fn and fp):  # a non-finite end: the segment is transparent
                chained = False
            elif chained and not exact:  # a full step: the table
                v = min(max((sn - tlo) * tinv, 0.0), top_node)
                if nearest:  # nearest nodes: one 16-byte read
                    q = (np.uint64(int(ii + fu + 0.5)) * row + np.uint64(4 * int(v + 0.5)))
                    r += tr * ftab[q]
                    g += tr * ftab[q + e1]
                    bl += tr * ftab[q + e2]
                    tr *= f1 - ftab[q + e3]
                    jj = min(int(v), last_node - 1)
                    fv = np.float32(v - jj)
                else:  # bilinear; the back node is the next segment's front node
                    jj = min(int(v), last_node - 1)
                    fv = np.float32(v - jj)
                    q = np.uint64(ii) * row + np.uint64(4 * jj)
                    gu = f1 - fu
                    gv = f1 - fv
                    w00 = gu * gv
                    w01 = gu * fv
                    w10 = fu * gv
                    w11 = fu * fv
                    q1 = q + row
                    r += tr * (w00 * ftab[q] + w01 * ftab[q + e4] + w10 * ftab[q1]
                               + w11 * ftab[q1 + e4])
                    g += tr * (w00 * ftab[q + e1] + w01 * ftab[q + e5] + w10 * ftab[q1 + e1]
                               + w11 * ftab[q1 + e5])
                    bl += tr * (w00 * ftab[q + e2] + w01 * ftab[q + e6] + w10 * ftab[q1 + e2]
                                + w11 * ftab[q1 + e6])
                    tr *= f1 - (w00 * ftab[q + e3] + w01 * ftab[q + e7] + w10 * ftab[q1 + e3]
                                + w11 * ftab[q1 + e7])
                ii = jj
                fu = fv
            else:  # the first (shorter) piece, or every piece when exact: the oracle
                acc[0] = r
                acc[1] = g
                acc[2] = bl
                acc[3] = tr
                _segment(sp, sn, tn - tp, xs, rgb, sig, acc)
                r = np.float32(acc[0])
                g = np.float32(acc[1])
                bl = np.float32(acc[2])
                tr = np.float32(acc[3])
                if not exact:
                    u = min(max((sn - tlo) * tinv, 0.0), top_node)
                    ii = min(int(u), last_node - 1)
                    fu = np.float32(u - ii)
                    chained = True
            if tr < ftmin:
                ended = True
                break
            sp = sn
            fp = fn
            tp = tn
            k += 1.0
        if ended:
            break
    if not ended and t1 > tp:  # the last (shorter) piece
        sn = a * _sample(flat, nx, nxy, ix, iy, iz, qx + t1 * dx, qy + t1 * dy, qz + t1 * dz) + b
        taken += 1
        acc[0] = r
        acc[1] = g
        acc[2] = bl
        acc[3] = tr
        if fp and math.isfinite(sn):
            _segment(sp, sn, t1 - tp, xs, rgb, sig, acc)
        return taken
    acc[0] = r
    acc[1] = g
    acc[2] = bl
    acc[3] = tr
    return taken


@njit(cache=True, nogil=True, _nrt=False)
def _camera_ray(cam, x, y, width, height, o, d):
    """:func:`_ray` as a call (once a ray: one copy of its code in each caster)."""
    return _ray(cam, x, y, width, height, o, d)


@njit(cache=True, nogil=True, _nrt=False)
def _index_ray(o, d, axis_world, inv_sp, org, lo, hi, t0):
    """The index-space ray ``oi + t di`` of world ray ``o + t d`` and its
    parameter range ``(t0, t1)`` in the index box ``[lo, hi]`` (``t1 <= t0``:
    no hit); returns ``(ox, oy, oz, dx, dy, dz, t0, t1)``."""
    ox = (o[axis_world[0]] - org[0]) * inv_sp[0]
    oy = (o[axis_world[1]] - org[1]) * inv_sp[1]
    oz = (o[axis_world[2]] - org[2]) * inv_sp[2]
    dx = d[axis_world[0]] * inv_sp[0]
    dy = d[axis_world[1]] * inv_sp[1]
    dz = d[axis_world[2]] * inv_sp[2]
    t1 = np.inf
    for c in range(3):
        oc = ox if c == 0 else (oy if c == 1 else oz)
        dc = dx if c == 0 else (dy if c == 1 else dz)
        if dc == 0.0:
            if oc < lo[c] or oc > hi[c]:
                t1 = -np.inf
            continue
        ta = (lo[c] - oc) / dc
        tb = (hi[c] - oc) / dc
        if ta > tb:
            ta, tb = tb, ta
        t0 = max(t0, ta)
        t1 = min(t1, tb)
    return ox, oy, oz, dx, dy, dz, t0, t1


@njit(cache=True, nogil=True)
def cast_rays(flat, nx, ny, nz, a, b, cam, axis_world, inv_sp, org, rects, tile, ntx, width,
              height, dt, ftab, nodes, tlo, tinv, nearest, exact, xs, rgb, sig, tmin, oflat, nbx,
              nby, nbz, cell):
    """Ray-cast sample rectangles through a whole grid (image-space split).

    Parameters
    ----------
    flat : numpy.ndarray, shape (nz * ny * nx,), any real dtype
        The grid's samples ``[z, y, x]`` at ``(z * ny + y) * nx + x``, in
        their own type (uint8, int16, uint16, float32, float64; a memory map
        is fine: only the pages the rays reach are read). Flat arrays are
        passed in (a reshape in a kernel compiles numba's large shape-error
        formatting). Values are ``a * data + b``, applied after
        interpolation (exact: both are linear). A sample whose interpolated
        value is not finite (a NaN or infinite voxel among its cell's
        corners) makes the segments that touch it transparent.
    a, b : float
    cam : numpy.ndarray, shape (17,)
    axis_world, inv_sp, org : numpy.ndarray, shape (3,)
    rects : numpy.ndarray, shape (m, 4), int64
        Sample rectangles ``x0, x1, y0, y1`` (half-open) to cast; keys are
        tile-major (tile side ``tile`` samples, ``ntx`` tiles per row, as
        :mod:`mrviz.kernels.raster`).
    width, height : int
        Image size in samples.
    dt : float
        Sampling step (world units).
    ftab, nodes, tlo, tinv, nearest : pre-integration table
        (:class:`~mrviz.kernels.preintegrate.PreTable`: its ``(nodes, nodes,
        4)`` float32 table flattened) and its lookup: nearest nodes, else
        bilinear
    exact : bool
        Integrate every piece exactly instead of looking it up.
    xs, rgb, sig : the resolved transfer function
    oflat, nbx, nby, nbz : numpy.ndarray, shape (nbz * nby * nbx,), uint8
        Blocks of ``cell`` voxels that may emit or absorb, flattened.

    Returns
    -------
    keys : numpy.ndarray, shape (n,), uint64
        Samples with non-zero alpha.
    rgba : numpy.ndarray, shape (n, 4), float32
        Premultiplied colour and alpha.
    samples : int
        Ray samples taken.
    """
    lo = np.zeros(3)
    top = np.array([nx - 1.0, ny - 1.0, nz - 1.0])
    cap = 0
    for q in range(rects.shape[0]):
        cap += max(0, rects[q, 1] - rects[q, 0]) * max(0, rects[q, 3] - rects[q, 2])
    keys = np.empty(cap, np.uint64)
    out = np.empty((cap, 4), np.float32)
    acc = np.empty(4)
    o = np.empty(3)
    d = np.empty(3)
    m = 0
    taken = 0
    for q in range(rects.shape[0]):
        for y in range(rects[q, 2], rects[q, 3]):
            ty = y // tile
            for x in range(rects[q, 0], rects[q, 1]):
                tx = x // tile
                tn = _camera_ray(cam, x, y, width, height, o, d)
                ox, oy, oz, dx, dy, dz, t0, t1 = _index_ray(o, d, axis_world, inv_sp, org, lo,
                                                            top, tn)
                if not (t1 > t0):
                    continue
                acc[0] = 0.0
                acc[1] = 0.0
                acc[2] = 0.0
                acc[3] = 1.0
                taken += _march(flat, nx, ny, nz, 0.0, 0.0, 0.0, a, b, ox, oy, oz, dx, dy, dz,
                                t0, t1, dt, ftab, nodes, tlo, tinv, nearest, exact, xs, rgb,
                                sig, tmin, oflat, nbx, nby, nbz, cell, top[0], top[1], top[2],
                                acc)
                if acc[3] >= 1.0:
                    continue
                keys[m] = np.uint64(((ty * ntx + tx) * tile + (y - ty * tile)) * tile
                                    + (x - tx * tile))
                out[m, 0] = acc[0]
                out[m, 1] = acc[1]
                out[m, 2] = acc[2]
                out[m, 3] = 1.0 - acc[3]
                m += 1
    return keys[:m], out[:m], taken


@njit(cache=True, nogil=True)
def cast_brick(flat, nx, ny, nz, lo, a, b, box_lo, box_hi, top, cam, axis_world, inv_sp, org,
               rect, width, height, tile, ntx, dt, ftab, nodes, tlo, tinv, nearest, exact, xs, rgb,
               sig, tmin, oflat, nbx, nby, nbz, cell):
    """Ray-cast one brick of a grid into a partial image (front to back).

    Parameters
    ----------
    flat, nx, ny, nz : numpy.ndarray, shape (nz * ny * nx,)
        The brick's samples ``[z, y, x]``, boundary samples included.
    lo : numpy.ndarray, shape (3,), float64
        Global index ``(x, y, z)`` of ``data[0, 0, 0]``.
    box_lo, box_hi : numpy.ndarray, shape (3,), float64
        The brick's box in global index coordinates (neighbouring bricks share
        faces, so a ray's pieces tile its path).
    top : numpy.ndarray, shape (3,), float64
        The whole grid's last sample index per axis.
    rect : numpy.ndarray, shape (4,), int64
        Samples ``[x0, x1) x [y0, y1)`` that may see the brick.
    (others as :func:`cast_rays`)

    Returns
    -------
    keys (m,) uint64, depth (m,) float32 (entry distance), rgba (m, 4)
    float32 premultiplied (records with alpha 0 are not emitted), samples int.
    """
    cap = max(0, rect[1] - rect[0]) * max(0, rect[3] - rect[2])
    keys = np.empty(cap, np.uint64)
    dep = np.empty(cap, np.float32)
    out = np.empty((cap, 4), np.float32)
    acc = np.empty(4)
    o = np.empty(3)
    d = np.empty(3)
    m = 0
    taken = 0
    for y in range(rect[2], rect[3]):
        for x in range(rect[0], rect[1]):
            tn = _camera_ray(cam, x, y, width, height, o, d)
            ox, oy, oz, dx, dy, dz, t0, t1 = _index_ray(o, d, axis_world, inv_sp, org, box_lo,
                                                        box_hi, tn)
            if not (t1 > t0):
                continue
            acc[0] = 0.0
            acc[1] = 0.0
            acc[2] = 0.0
            acc[3] = 1.0
            taken += _march(flat, nx, ny, nz, lo[0], lo[1], lo[2], a, b, ox, oy, oz, dx, dy, dz,
                            t0, t1, dt, ftab, nodes, tlo, tinv, nearest, exact, xs, rgb, sig,
                            tmin, oflat, nbx, nby, nbz, cell, top[0], top[1], top[2], acc)
            if acc[3] >= 1.0:
                continue
            if tile > 0:
                tx = x // tile
                ty = y // tile
                key = ((ty * ntx + tx) * tile + (y - ty * tile)) * tile + (x - tx * tile)
            else:
                key = y * width + x
            keys[m] = np.uint64(key)
            dep[m] = np.float32(t0)
            out[m, 0] = acc[0]
            out[m, 1] = acc[1]
            out[m, 2] = acc[2]
            out[m, 3] = 1.0 - acc[3]
            m += 1
    return keys[:m], dep[:m], out[:m], taken
