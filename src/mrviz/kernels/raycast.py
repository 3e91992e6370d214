"""Ray casting of structured grids (numba, single-threaded).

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
flag each (``opaque``, from :func:`mrviz.kernels.preintegrate.opaque_cells`);
inside a transparent block a ray jumps to its last sample in the block
without sampling. Front to back, a ray stops when its transmittance falls
below ``tmin``.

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

from mrviz.kernels.volume_integrate import segment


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


@njit(cache=True, nogil=True)
def _block_exit(oi, di, tp, cell, top, opaque):
    """Whether the block at ``oi + tp di`` is opaque, and where the ray leaves it."""
    nbz, nby, nbx = opaque.shape
    bx = min(max(int((oi[0] + tp * di[0]) / cell), 0), nbx - 1)
    by = min(max(int((oi[1] + tp * di[1]) / cell), 0), nby - 1)
    bz = min(max(int((oi[2] + tp * di[2]) / cell), 0), nbz - 1)
    te = np.inf
    for c in range(3):
        b = bx if c == 0 else (by if c == 1 else bz)
        if di[c] > 0.0:
            te = min(te, (min((b + 1) * cell, top[c]) - oi[c]) / di[c])
        elif di[c] < 0.0:
            te = min(te, (b * cell - oi[c]) / di[c])
    return opaque[bz, by, bx] != 0, te


@njit(cache=True, nogil=True, inline="always")
def _trilinear_flat(flat, px, py, pz, nx, nxy, ix, iy, iz):
    """Trilinear value at an index position inside the grid (``ix, iy, iz``:
    the last cell index per axis); unsigned offsets skip numba's wraparound."""
    i = min(max(int(px), 0), ix)
    j = min(max(int(py), 0), iy)
    k = min(max(int(pz), 0), iz)
    fx = px - i
    fy = py - j
    fz = pz - k
    o = np.uint64(k * nxy + j * nx + i)
    one = np.uint64(1)
    ux = np.uint64(nx)
    a0 = float(flat[o])
    a1 = float(flat[o + one])
    a2 = float(flat[o + ux])
    a3 = float(flat[o + ux + one])
    o += np.uint64(nxy)
    b0 = float(flat[o])
    b1 = float(flat[o + one])
    b2 = float(flat[o + ux])
    b3 = float(flat[o + ux + one])
    c00 = a0 + (a1 - a0) * fx
    c01 = a2 + (a3 - a2) * fx
    c10 = b0 + (b1 - b0) * fx
    c11 = b2 + (b3 - b2) * fx
    c0 = c00 + (c01 - c00) * fy
    c1 = c10 + (c11 - c10) * fy
    return c0 + (c1 - c0) * fz


@njit(cache=True, nogil=True, inline="always")
def _march(flat, nx, ny, nz, nxy, lo, a, b, oi, di, t0, t1, dt, tab, tlo, tinv, nearest, exact,
           xs, rgb, sig, tmin, opaque, cell, top, acc):
    """Integrate ``t0 .. t1`` of one ray front to back into ``acc`` (r, g, b, T).

    ``flat``: samples ``[z, y, x]`` at ``z * nxy + y * nx + x`` (at least 2
    per axis; ``nxy >= nx * ny`` is the plane stride); ``lo``: global index
    of sample 0; ``top``: the grid's last sample index per axis (block
    bounds); returns the samples taken.
    """
    ix = nx - 2
    iy = ny - 2
    iz = nz - 2
    ox = oi[0] - lo[0]
    oy = oi[1] - lo[1]
    oz = oi[2] - lo[2]
    dx = di[0]
    dy = di[1]
    dz = di[2]
    last_node = tab.shape[0] - 1  # tables have at least 2 nodes
    top_node = float(last_node)
    e1 = np.uint64(1)
    e2 = np.uint64(2)
    e3 = np.uint64(3)
    e4 = np.uint64(4)
    e5 = np.uint64(5)
    e6 = np.uint64(6)
    e7 = np.uint64(7)
    i = 0
    fu = 0.0
    chained = False  # i, fu hold the node of sp (the last lookup's back scalar)
    flat_tab = tab.reshape(-1)
    row = np.uint64(4 * tab.shape[0])
    r = acc[0]
    g = acc[1]
    bl = acc[2]
    tr = acc[3]
    tp = t0
    sp = a * _trilinear_flat(flat, ox + tp * dx, oy + tp * dy, oz + tp * dz, nx, nxy, ix, iy,
                             iz) + b
    k = math.floor(t0 / dt) + 1.0
    regular = False  # tp is a sample point k * dt (so a full step follows)
    block_end = -np.inf
    taken = 0
    one = np.uint64(1)
    ux = np.uint64(nx)
    uxy = np.uint64(nxy)
    cell_o = np.uint64(0xFFFFFFFFFFFFFFFF)
    a0 = a1 = a2 = a3 = b0 = b1 = b2 = b3 = 0.0
    while True:
        if tp >= block_end:
            is_opaque, te = _block_exit(oi, di, tp, cell, top, opaque)
            block_end = te
            if not is_opaque:
                kk = math.floor(min(te, t1) / dt)
                if kk * dt > tp:
                    tp = kk * dt
                    k = kk + 1.0
                    regular = True
                    chained = False
                    sp = a * _trilinear_flat(flat, ox + tp * dx, oy + tp * dy, oz + tp * dz, nx,
                                             nxy, ix, iy, iz) + b
        tn = k * dt
        last = tn >= t1
        if last:
            tn = t1
        px = ox + tn * dx
        py = oy + tn * dy
        pz = oz + tn * dz
        ci = min(max(int(px), 0), ix)
        cj = min(max(int(py), 0), iy)
        ck = min(max(int(pz), 0), iz)
        o = np.uint64(ck * nxy + cj * nx + ci)
        if o != cell_o:  # a new cell: load its 8 corners (half-voxel steps reuse them)
            cell_o = o
            a0 = float(flat[o])
            a1 = float(flat[o + one])
            a2 = float(flat[o + ux])
            a3 = float(flat[o + ux + one])
            o += uxy
            b0 = float(flat[o])
            b1 = float(flat[o + one])
            b2 = float(flat[o + ux])
            b3 = float(flat[o + ux + one])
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
        if regular and not last and not exact:
            if nearest:  # nearest nodes: one 16-byte read
                q = (np.uint64(min(max(int((sp - tlo) * tinv + 0.5), 0), last_node)) * row
                     + np.uint64(4 * min(max(int((sn - tlo) * tinv + 0.5), 0), last_node)))
                r += tr * flat_tab[q]
                g += tr * flat_tab[q + e1]
                bl += tr * flat_tab[q + e2]
                tr *= 1.0 - flat_tab[q + e3]
            else:  # bilinear; the back node is the next segment's front node
                if not chained:
                    u = min(max((sp - tlo) * tinv, 0.0), top_node)
                    i = min(int(u), last_node - 1)
                    fu = u - i
                v = min(max((sn - tlo) * tinv, 0.0), top_node)
                j = min(int(v), last_node - 1)
                fv = v - j
                q = np.uint64(i) * row + np.uint64(4 * j)
                w00 = (1.0 - fu) * (1.0 - fv)
                w01 = (1.0 - fu) * fv
                w10 = fu * (1.0 - fv)
                w11 = fu * fv
                q1 = q + row
                r += tr * (w00 * flat_tab[q] + w01 * flat_tab[q + e4] + w10 * flat_tab[q1]
                           + w11 * flat_tab[q1 + e4])
                g += tr * (w00 * flat_tab[q + e1] + w01 * flat_tab[q + e5]
                           + w10 * flat_tab[q1 + e1] + w11 * flat_tab[q1 + e5])
                bl += tr * (w00 * flat_tab[q + e2] + w01 * flat_tab[q + e6]
                            + w10 * flat_tab[q1 + e2] + w11 * flat_tab[q1 + e6])
                tr *= 1.0 - (w00 * flat_tab[q + e3] + w01 * flat_tab[q + e7]
                             + w10 * flat_tab[q1 + e3] + w11 * flat_tab[q1 + e7])
                i = j
                fu = fv
                chained = True
        else:
            acc[0] = r
            acc[1] = g
            acc[2] = bl
            acc[3] = tr
            segment(sp, sn, tn - tp, xs, rgb, sig, acc)  # a call: keeps the loop small
            chained = False
            r = acc[0]
            g = acc[1]
            bl = acc[2]
            tr = acc[3]
        if last or tr < tmin:
            break
        tp = tn
        sp = sn
        k += 1.0
        regular = True
    acc[0] = r
    acc[1] = g
    acc[2] = bl
    acc[3] = tr
    return taken


@njit(cache=True, nogil=True)
def cast_rays(flat, nx, ny, nz, nxy, a, b, cam, axis_world, inv_sp, org, rects, tile, ntx, width,
              height, dt, tab, tlo, tinv, nearest, exact, xs, rgb, sig, tmin, opaque, cell):
    """Ray-cast whole image tiles through a whole grid (image-space split).

    Parameters
    ----------
    flat : numpy.ndarray, shape (nz * nxy,), any real dtype
        The grid's samples, ``[z, y, x]`` at ``z * nxy + y * nx + x``. A plane
        stride ``nxy`` that is an odd number of cache lines keeps the planes a
        ray crosses from falling into the same cache sets (a power-of-two
        grid otherwise thrashes them); a memory map is fine: only the pages
        the rays reach are read.
    nx, ny, nz, nxy : int
        Samples per axis and the plane stride.
    a, b : float
        Values are ``a * flat + b``.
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
    tab, tlo, tinv, nearest : pre-integration table
        (:class:`~mrviz.kernels.preintegrate.PreTable`) and its lookup: nearest
        nodes, else bilinear
    exact : bool
        Integrate every piece exactly instead of looking it up.
    xs, rgb, sig : the resolved transfer function
    opaque : numpy.ndarray, shape (nbz, nby, nbx), uint8
        Blocks of ``cell`` voxels that may emit or absorb.

    Returns
    -------
    keys : numpy.ndarray, shape (n,), uint64
        Samples with non-zero alpha.
    rgba : numpy.ndarray, shape (n, 4), float32
        Premultiplied colour and alpha.
    samples : int
        Ray samples taken.
    """
    top = np.array([nx - 1.0, ny - 1.0, nz - 1.0])
    zero = np.zeros(3)
    cap = 0
    for q in range(rects.shape[0]):
        cap += max(0, rects[q, 1] - rects[q, 0]) * max(0, rects[q, 3] - rects[q, 2])
    keys = np.empty(cap, np.uint64)
    out = np.empty((cap, 4), np.float32)
    acc = np.empty(4)
    o = np.empty(3)
    d = np.empty(3)
    oi = np.empty(3)
    di = np.empty(3)
    m = 0
    taken = 0
    for q in range(rects.shape[0]):
        for y in range(rects[q, 2], rects[q, 3]):
            ty = y // tile
            for x in range(rects[q, 0], rects[q, 1]):
                tx = x // tile
                base = (ty * ntx + tx) * tile * tile
                tn = _ray(cam, x, y, width, height, o, d)
                t0, t1 = _clip_box(o, d, axis_world, inv_sp, org, zero, top, oi, di, tn)
                if not (t1 > t0):
                    continue
                acc[0] = 0.0
                acc[1] = 0.0
                acc[2] = 0.0
                acc[3] = 1.0
                taken += _march(flat, nx, ny, nz, nxy, zero, a, b, oi, di, t0, t1, dt, tab, tlo,
                                tinv, nearest, exact, xs, rgb, sig, tmin, opaque, cell, top, acc)
                if acc[3] >= 1.0:
                    continue
                keys[m] = np.uint64(base + (y - ty * tile) * tile + (x - tx * tile))
                out[m, 0] = acc[0]
                out[m, 1] = acc[1]
                out[m, 2] = acc[2]
                out[m, 3] = 1.0 - acc[3]
                m += 1
    return keys[:m], out[:m], taken


@njit(cache=True, nogil=True)
def cast_brick(data, lo, a, b, box_lo, box_hi, top, cam, axis_world, inv_sp, org, rect, width,
               height, tile, ntx, dt, tab, tlo, tinv, nearest, exact, xs, rgb, sig, tmin, opaque,
               cell):
    """Ray-cast one brick of a grid into a partial image (front to back).

    Parameters
    ----------
    data : numpy.ndarray, shape (nz, ny, nx), C-contiguous
        The brick's samples, boundary samples included.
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
    nz, ny, nx = data.shape
    flat = data.reshape(-1)
    cap = max(0, rect[1] - rect[0]) * max(0, rect[3] - rect[2])
    keys = np.empty(cap, np.uint64)
    dep = np.empty(cap, np.float32)
    out = np.empty((cap, 4), np.float32)
    acc = np.empty(4)
    o = np.empty(3)
    d = np.empty(3)
    oi = np.empty(3)
    di = np.empty(3)
    m = 0
    taken = 0
    for y in range(rect[2], rect[3]):
        for x in range(rect[0], rect[1]):
            tn = _ray(cam, x, y, width, height, o, d)
            t0, t1 = _clip_box(o, d, axis_world, inv_sp, org, box_lo, box_hi, oi, di, tn)
            if not (t1 > t0):
                continue
            acc[0] = 0.0
            acc[1] = 0.0
            acc[2] = 0.0
            acc[3] = 1.0
            taken += _march(flat, nx, ny, nz, nx * ny, lo, a, b, oi, di, t0, t1, dt, tab, tlo,
                            tinv, nearest, exact, xs, rgb, sig, tmin, opaque, cell, top, acc)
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

