"""Marching cubes on a slab of z-slices, many isovalues in one pass.

Array convention: a slab is ``(m, ny, nx)`` (C order, ``x`` fastest); cell
coordinates are ``x = axis 2``, ``y = axis 1``, ``z = axis 0``. Positions are
``origin + spacing * index`` per axis, in that ``(x, y, z)`` order.

How the pass is shared between isovalues
----------------------------------------
The levels are sorted. Each voxel is classified once into ``k`` = the number of
levels ``<= value`` (255 for NaN). A cell is crossed by level ``l`` iff
``min(k) <= l < max(k)`` over its eight corners; the per-face minimum and
maximum of ``k`` are computed once per slice and shared by the two cell layers
that slice bounds. Empty cells thus cost a few byte compares whatever the number
of levels; only crossed (cell, level) pairs do per-level work, reading the
cell's eight values once.

Vertices lie on grid edges and carry the **global id** of their edge,
``3 * ((z * ny + y) * nx + x) + axis`` for the edge's lower end ``(x, y, z)``
in the whole volume. A vertex is computed from the two values at the ends of
its edge, always in the same order, so every cell and every slab that sees an
edge produces the same id and bit-identical coordinates: welding by id merges
slab seams exactly (:func:`weld`).

Triangles are emitted in cell order (z, y, x) within each level, so
concatenating the output of consecutive slabs gives the same triangles in the
same order as one slab over the whole volume.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit, types
from numba.typed import List

from mrviz.kernels.mc_tables import (
    AMBIGUOUS_FACES,
    CENTRE_MASK,
    EDGE_AXIS,
    EDGE_CORNERS,
    EDGE_LOWER,
    EDGE_MASK,
    FACES,
    NTRI,
    TRI_TABLE,
)

#: Most levels one pass handles (a voxel's level count is a byte; 255 marks NaN).
MAX_LEVELS = 254
_K_NAN = 255
_CHUNK_T = types.uint32[:, ::1]

_EDGE_INFO = np.ascontiguousarray(
    np.column_stack([EDGE_LOWER, EDGE_AXIS, EDGE_CORNERS]).astype(np.int64)
)  # (12, 6): dx dy dz axis corner_a corner_b
_FACES = np.ascontiguousarray(FACES.astype(np.int64))
_TRI = np.ascontiguousarray(TRI_TABLE)
_NTRI = np.ascontiguousarray(NTRI)
_EMASK = np.ascontiguousarray(EDGE_MASK.astype(np.int64))
_AMB = np.ascontiguousarray(AMBIGUOUS_FACES)
_CMASK = np.ascontiguousarray(CENTRE_MASK.astype(np.int64))


def _edge_lists() -> np.ndarray:
    """``[case, bits, :n]`` the crossed grid edges (0..11) used, ``[case, bits, 12] = n``."""
    used = (EDGE_MASK[:, :, None].astype(np.int64) >> np.arange(12)) & 1  # (256, 64, 12)
    order = np.argsort(1 - used, axis=2, kind="stable")  # used edges first, ascending
    out = np.zeros((256, 64, 13), np.int8)
    out[:, :, :12] = order
    out[:, :, 12] = used.sum(axis=2)
    return out


_ELIST = _edge_lists()
#: Ids of cell-centre vertices (see :mod:`mrviz.kernels.mc_tables`) have this bit set,
#: then the cell's linear index ``(z * ny + y) * nx + x``; edge ids never do.
CENTRE_ID_BIT = np.uint64(1 << 63)


class Triangles(NamedTuple):
    """Triangles of several isovalues, grouped by level.

    Attributes
    ----------
    offsets : numpy.ndarray, shape (L + 1,), int64
        Triangles of level ``l`` are rows ``offsets[l]:offsets[l+1]``.
    edges : numpy.ndarray, shape (n, 3), uint64
        Global grid-edge id of each corner.
    points : numpy.ndarray, shape (n, 3, 3), float32
        Corner coordinates ``(x, y, z)``.
    normals : numpy.ndarray, shape (n, 3, 3), float32, or None
        Unit normals from the volume gradient, pointing towards lower values.
    """

    offsets: np.ndarray
    edges: np.ndarray
    points: np.ndarray
    normals: np.ndarray | None

    def level(self, l: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """``(edges, points, normals)`` of level ``l``."""
        a, b = int(self.offsets[l]), int(self.offsets[l + 1])
        nrm = self.normals[a:b] if self.normals is not None else None
        return self.edges[a:b], self.points[a:b], nrm


# --------------------------------------------------------------------------- kernel


@njit(cache=True, nogil=True)
def _classify(sl, levels, out):
    """``out[y, x]`` = number of levels <= ``sl[y, x]`` (255 for NaN).

    Loops run along contiguous rows without branches so that LLVM vectorises
    them; more than 16 levels use a binary search per voxel instead.
    """
    ny, nx = sl.shape
    nl = levels.shape[0]
    if nl <= 16:
        for y in range(ny):
            row = sl[y]
            o = out[y]
            for x in range(nx):
                o[x] = 0
            for l in range(nl):
                lv = levels[l]
                for x in range(nx):
                    o[x] += row[x] >= lv
            for x in range(nx):
                v = row[x]
                o[x] = _K_NAN if v != v else o[x]
    else:
        for y in range(ny):
            for x in range(nx):
                v = sl[y, x]
                if v != v:
                    out[y, x] = _K_NAN
                    continue
                lo, hi = 0, nl
                while lo < hi:
                    mid = (lo + hi) >> 1
                    if levels[mid] <= v:
                        lo = mid + 1
                    else:
                        hi = mid
                out[y, x] = lo


@njit(cache=True, nogil=True)
def _face_minmax(k, fmin, fmax):
    """Per 2x2 face of a slice: min and max of the level counts of its corners."""
    ny, nx = k.shape
    for y in range(ny - 1):
        for x in range(nx - 1):
            a = k[y, x]
            b = k[y, x + 1]
            c = k[y + 1, x]
            d = k[y + 1, x + 1]
            fmin[y, x] = min(min(a, b), min(c, d))
            fmax[y, x] = max(max(a, b), max(c, d))


@njit(cache=True, nogil=True)
def _grad(slab, x, y, z, zg, nz_total, spacing, out):
    """Central-difference gradient at a grid point (one-sided at the volume's edges)."""
    m, ny, nx = slab.shape
    if x == 0:
        gx = (float(slab[z, y, 1]) - float(slab[z, y, 0])) / spacing[0] if nx > 1 else 0.0
    elif x == nx - 1:
        gx = (float(slab[z, y, x]) - float(slab[z, y, x - 1])) / spacing[0]
    else:
        gx = (float(slab[z, y, x + 1]) - float(slab[z, y, x - 1])) / (2.0 * spacing[0])
    if y == 0:
        gy = (float(slab[z, 1, x]) - float(slab[z, 0, x])) / spacing[1] if ny > 1 else 0.0
    elif y == ny - 1:
        gy = (float(slab[z, y, x]) - float(slab[z, y - 1, x])) / spacing[1]
    else:
        gy = (float(slab[z, y + 1, x]) - float(slab[z, y - 1, x])) / (2.0 * spacing[1])
    lo = z > 0 and zg > 0
    hi = z < m - 1 and zg < nz_total - 1
    if lo and hi:
        gz = (float(slab[z + 1, y, x]) - float(slab[z - 1, y, x])) / (2.0 * spacing[2])
    elif hi:
        gz = (float(slab[z + 1, y, x]) - float(slab[z, y, x])) / spacing[2]
    elif lo:
        gz = (float(slab[z, y, x]) - float(slab[z - 1, y, x])) / spacing[2]
    else:
        gz = 0.0
    out[0] = gx
    out[1] = gy
    out[2] = gz


@njit(cache=True, nogil=True)
def _mc_slab(slab, c0, c1, zoff, nz_total, levels, spacing, origin, with_normals, with_ids, chunk,
             einfo, faces, tri, ntri, emask, cmask, amb, elist):
    m, ny, nx = slab.shape
    nl = levels.shape[0]
    ka = np.empty((ny, nx), np.uint8)
    kb = np.empty((ny, nx), np.uint8)
    fmina = np.empty((max(ny - 1, 1), max(nx - 1, 1)), np.uint8)
    fmaxa = np.empty_like(fmina)
    fminb = np.empty_like(fmina)
    fmaxb = np.empty_like(fmina)
    po = 6 if with_ids else 0  # first word of the coordinates
    pn = po + 9  # first word of the normals
    width = pn + 9 if with_normals else pn
    chunks = List.empty_list(_CHUNK_T)
    chunk_level = List.empty_list(types.int64)
    chunk_count = List.empty_list(types.int64)
    cur = np.full(nl, -1, np.int64)  # each level's open chunk
    fill = np.full(nl, chunk, np.int64)
    rec = np.empty((0, width), np.uint32)
    recf = rec.view(np.float32)
    cur_l = -1
    cv = np.empty(8, np.float64)
    kc = np.empty(8, np.int64)
    vid = np.empty(13, np.uint64)
    vp = np.empty((13, 3), np.float32)
    vn = np.empty((13, 3), np.float32)
    ga = np.empty(3, np.float64)
    gb = np.empty(3, np.float64)
    if c1 <= c0 or ny < 2 or nx < 2:
        return chunks, _to_array(chunk_level), _to_array(chunk_count)
    _classify(slab[c0], levels, ka)
    _face_minmax(ka, fmina, fmaxa)
    for zl in range(c0, c1):
        _classify(slab[zl + 1], levels, kb)
        _face_minmax(kb, fminb, fmaxb)
        zg = zoff + zl
        for y in range(ny - 1):
            # a branch-free (vectorised) pass finds the rows with no crossed cell,
            # which in most volumes are most rows
            ra = fmina[y]
            rb = fminb[y]
            qa = fmaxa[y]
            qb = fmaxb[y]
            any_active = 0
            for x in range(nx - 1):
                any_active |= min(ra[x], rb[x]) != max(qa[x], qb[x])
            if any_active == 0:
                continue
            for x in range(nx - 1):
                kmax = max(qa[x], qb[x])
                kmin = min(ra[x], rb[x])
                if kmin >= kmax or kmax == _K_NAN:
                    continue
                kc[0] = ka[y, x]
                kc[1] = ka[y, x + 1]
                kc[2] = ka[y + 1, x + 1]
                kc[3] = ka[y + 1, x]
                kc[4] = kb[y, x]
                kc[5] = kb[y, x + 1]
                kc[6] = kb[y + 1, x + 1]
                kc[7] = kb[y + 1, x]
                cv[0] = slab[zl, y, x]
                cv[1] = slab[zl, y, x + 1]
                cv[2] = slab[zl, y + 1, x + 1]
                cv[3] = slab[zl, y + 1, x]
                cv[4] = slab[zl + 1, y, x]
                cv[5] = slab[zl + 1, y, x + 1]
                cv[6] = slab[zl + 1, y + 1, x + 1]
                cv[7] = slab[zl + 1, y + 1, x]
                for l in range(np.int64(kmin), np.int64(kmax)):
                    case = 0
                    for c in range(8):
                        if kc[c] > l:
                            case |= 1 << c
                    iso = levels[l]
                    fb = 0
                    am = amb[case]
                    if am:
                        for f in range(6):
                            if (am >> f) & 1:
                                a0 = cv[faces[f, 0]] - iso
                                a1 = cv[faces[f, 1]] - iso
                                a2 = cv[faces[f, 2]] - iso
                                a3 = cv[faces[f, 3]] - iso
                                if (case >> faces[f, 0]) & 1:
                                    conn = a0 * a2 > a1 * a3
                                else:
                                    conn = a1 * a3 > a0 * a2
                                if conn:
                                    fb |= 1 << f
                    nt = ntri[case, fb]
                    if nt == 0:
                        continue
                    em = emask[case, fb]
                    for q in range(elist[case, fb, 12]):
                        e = elist[case, fb, q]
                        ax = einfo[e, 3]
                        xa = x + einfo[e, 0]
                        ya = y + einfo[e, 1]
                        za = zl + einfo[e, 2]
                        va = cv[einfo[e, 4]]
                        vb = cv[einfo[e, 5]]
                        t = (iso - va) / (vb - va)
                        zga = zoff + za
                        vid[e] = np.uint64((((zga * ny) + ya) * nx + xa) * 3 + ax)
                        # branch-free (edges come in no predictable order); adding
                        # t * 0.0 leaves the other coordinates exact
                        px = float(xa) + t * (ax == 0)
                        py = float(ya) + t * (ax == 1)
                        pz = float(zga) + t * (ax == 2)
                        vp[e, 0] = origin[0] + spacing[0] * px
                        vp[e, 1] = origin[1] + spacing[1] * py
                        vp[e, 2] = origin[2] + spacing[2] * pz
                        if with_normals:
                            _grad(slab, xa, ya, za, zga, nz_total, spacing, ga)
                            xb = xa + (ax == 0)
                            yb = ya + (ax == 1)
                            zb = za + (ax == 2)
                            _grad(slab, xb, yb, zb, zga + (ax == 2), nz_total, spacing, gb)
                            gx = -(ga[0] + t * (gb[0] - ga[0]))
                            gy = -(ga[1] + t * (gb[1] - ga[1]))
                            gz = -(ga[2] + t * (gb[2] - ga[2]))
                            g = np.sqrt(gx * gx + gy * gy + gz * gz)
                            if g > 0:
                                gx /= g
                                gy /= g
                                gz /= g
                            vn[e, 0] = gx
                            vn[e, 1] = gy
                            vn[e, 2] = gz
                    if (em >> 12) & 1:
                        cm = cmask[case, fb]
                        cnt = 0
                        sx = 0.0
                        sy = 0.0
                        sz = 0.0
                        qx = 0.0
                        qy = 0.0
                        qz = 0.0
                        for e in range(12):
                            if (cm >> e) & 1:
                                cnt += 1
                                sx += vp[e, 0]
                                sy += vp[e, 1]
                                sz += vp[e, 2]
                                if with_normals:
                                    qx += vn[e, 0]
                                    qy += vn[e, 1]
                                    qz += vn[e, 2]
                        vp[12, 0] = sx / cnt
                        vp[12, 1] = sy / cnt
                        vp[12, 2] = sz / cnt
                        vid[12] = CENTRE_ID_BIT | np.uint64((zg * ny + y) * nx + x)
                        if with_normals:
                            g = np.sqrt(qx * qx + qy * qy + qz * qz)
                            if g > 0:
                                qx /= g
                                qy /= g
                                qz /= g
                            vn[12, 0] = qx
                            vn[12, 1] = qy
                            vn[12, 2] = qz
                    if l != cur_l or fill[l] + nt > chunk:
                        if fill[l] + nt > chunk:
                            if cur[l] >= 0:
                                chunk_count[cur[l]] = fill[l]
                            chunks.append(np.empty((max(chunk, nt), width), np.uint32))
                            chunk_level.append(l)
                            chunk_count.append(0)
                            cur[l] = len(chunks) - 1
                            fill[l] = 0
                        rec = chunks[cur[l]]
                        recf = rec.view(np.float32)
                        cur_l = l
                    r = fill[l]
                    for i in range(nt):
                        for j in range(3):
                            e = tri[case, fb, 3 * i + j]
                            if with_ids:
                                w = vid[e]
                                rec[r, 2 * j] = np.uint32(w & np.uint64(0xFFFFFFFF))
                                rec[r, 2 * j + 1] = np.uint32(w >> np.uint64(32))
                            recf[r, po + 3 * j] = vp[e, 0]
                            recf[r, po + 1 + 3 * j] = vp[e, 1]
                            recf[r, po + 2 + 3 * j] = vp[e, 2]
                            if with_normals:
                                recf[r, pn + 3 * j] = vn[e, 0]
                                recf[r, pn + 1 + 3 * j] = vn[e, 1]
                                recf[r, pn + 2 + 3 * j] = vn[e, 2]
                        r += 1
                    fill[l] = r
        ka, kb = kb, ka
        fmina, fminb = fminb, fmina
        fmaxa, fmaxb = fmaxb, fmaxa
    for l in range(nl):
        if cur[l] >= 0:
            chunk_count[cur[l]] = fill[l]
    return chunks, _to_array(chunk_level), _to_array(chunk_count)


@njit(cache=True, nogil=True)
def _to_array(lst):
    out = np.empty(len(lst), np.int64)
    for i in range(len(lst)):
        out[i] = lst[i]
    return out


@njit(cache=True, nogil=True)
def _chunk(chunks, i, n):
    """``chunks[i][:n]``: typed-list access from Python would compile a fresh
    (uncached) accessor in every process, which costs a few tenths of a second."""
    return chunks[i][:n]


_SUPPORTED = (np.uint8, np.int16, np.uint16, np.float32, np.float64)


def record_dtype(normals: bool = False, ids: bool = True) -> np.dtype:
    """The packed record of one triangle as the kernel writes it.

    Fields ``e`` (6,) uint32, the little-endian halves of the three uint64
    grid-edge ids (:func:`record_edges` joins them), ``p`` (9,) float32 corner
    coordinates ``x0 y0 z0 x1 ...`` and, with ``normals``, ``n`` (9,) float32
    unit normals: 60 or 96 bytes; without ``ids`` 24 bytes less (36 bytes: exactly
    a triangle-soup record). (Flat 4-byte subarrays: numpy copies,
    concatenates and indexes these records several times faster than records
    with unaligned uint64 or 2-D subarray fields.)
    """
    fields = [("e", "<u4", (6,)), ("p", "<f4", (9,))] if ids else [("p", "<f4", (9,))]
    if normals:
        fields.append(("n", "<f4", (9,)))
    return np.dtype(fields)


def record_edges(rec: np.ndarray) -> np.ndarray:
    """The grid-edge ids of records of :func:`record_dtype`, shape (n, 3) uint64."""
    return np.ascontiguousarray(rec["e"]).view("<u8").reshape(len(rec), 3)


def _check(slab, levels, cells):
    slab = np.asarray(slab)
    if slab.ndim != 3:
        raise ValueError(f"slab must be 3-D (m, ny, nx), got shape {slab.shape}")
    if slab.dtype.type not in _SUPPORTED or not slab.dtype.isnative:
        raise ValueError(f"unsupported volume dtype {slab.dtype}")
    levels = np.ascontiguousarray(levels, dtype=np.float64)
    if levels.ndim != 1 or len(levels) > MAX_LEVELS:
        raise ValueError(f"levels must be 1-D with at most {MAX_LEVELS} values")
    if len(levels) > 1 and not np.all(np.diff(levels) > 0):
        raise ValueError("levels must be strictly increasing")
    if not np.all(np.isfinite(levels)):
        raise ValueError("levels must be finite")
    m = slab.shape[0]
    c0, c1 = cells if cells is not None else (0, max(m - 1, 0))
    if not 0 <= c0 <= c1 <= max(m - 1, 0):
        raise ValueError(f"cell range {(c0, c1)} outside a slab of {m} slices")
    if not slab.flags.c_contiguous:
        slab = np.ascontiguousarray(slab)
    return slab, levels, int(c0), int(c1)


def marching_cubes_chunks(
    slab: np.ndarray,
    levels: np.ndarray,
    *,
    cells: tuple[int, int] | None = None,
    z_offset: int = 0,
    volume_nz: int | None = None,
    spacing: tuple[float, float, float] = (1.0, 1.0, 1.0),
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0),
    normals: bool = False,
    ids: bool = True,
    chunk: int = 1 << 17,
) -> list[tuple[int, np.ndarray]]:
    """Marching cubes of every level on one slab, as record chunks.

    Parameters
    ----------
    slab : numpy.ndarray, shape (m, ny, nx)
        Slices ``z_offset .. z_offset + m - 1`` of the volume; uint8, int16,
        uint16, float32 or float64 (native byte order).
    levels : numpy.ndarray, shape (L,), float64
        Strictly increasing, finite isovalues, at most :data:`MAX_LEVELS`.
    cells : (int, int), optional
        Local slice range ``[c0, c1)`` of the cell layers to extract (layer
        ``c`` lies between slices ``c`` and ``c + 1``); default all, ``(0, m-1)``.
        Slices outside it only feed the gradient.
    z_offset : int
        Global index of ``slab[0]``.
    volume_nz : int, optional
        Slices of the whole volume (for one-sided gradients at its ends);
        default ``z_offset + m``.
    spacing, origin : (float, float, float)
        Grid spacing and position of voxel (0, 0, 0), in ``(x, y, z)`` order.
    normals : bool
        Also compute unit normals from the gradient (for slab-independent
        results, give one slice of context beyond ``cells`` wherever the volume
        continues).
    ids : bool
        Write the grid-edge ids (needed for welding; without them the records
        are plain soup records).
    chunk : int
        Triangles per output chunk.

    Returns
    -------
    list of (int, numpy.ndarray)
        ``(level index, records)`` with records of :func:`record_dtype`; the
        chunks of one level, in list order, hold its triangles in cell order.
        NaN cells produce no triangles.
    """
    slab, levels, c0, c1 = _check(slab, levels, cells)
    if len(levels) == 0:
        return []
    m = slab.shape[0]
    nz = volume_nz if volume_nz is not None else z_offset + m
    sp = np.asarray(spacing, np.float64)
    org = np.asarray(origin, np.float64)
    chunks, lev, cnt = _mc_slab(slab, c0, c1, int(z_offset), int(nz), levels, sp, org,
                                bool(normals), bool(ids), int(chunk), _EDGE_INFO, _FACES, _TRI,
                                _NTRI, _EMASK, _CMASK, _AMB, _ELIST)
    dt = record_dtype(normals, ids)
    return [(int(lev[i]), _chunk(chunks, i, cnt[i]).view(dt).reshape(-1)) for i in range(len(lev))]


def marching_cubes_slab(slab: np.ndarray, levels: np.ndarray, **kw) -> Triangles:
    """:func:`marching_cubes_chunks` gathered into :class:`Triangles` (same arguments)."""
    normals = bool(kw.get("normals", False))
    kw["ids"] = True
    nl = len(np.atleast_1d(levels))
    parts = marching_cubes_chunks(slab, levels, **kw)
    per: list[list[np.ndarray]] = [[] for _ in range(nl)]
    for l, rec in parts:
        per[l].append(rec)
    dt = record_dtype(normals)
    recs = [np.concatenate(p) if p else np.empty(0, dt) for p in per]
    off = np.zeros(nl + 1, np.int64)
    off[1:] = np.cumsum([len(r) for r in recs])
    allr = np.concatenate(recs) if recs else np.empty(0, dt)
    nrm = np.ascontiguousarray(allr["n"]).reshape(-1, 3, 3) if normals else None
    pts = np.ascontiguousarray(allr["p"]).reshape(-1, 3, 3)
    return Triangles(off, record_edges(allr), pts, nrm)


def marching_cubes(
    volume: np.ndarray,
    levels,
    spacing: tuple[float, float, float] = (1.0, 1.0, 1.0),
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0),
    normals: bool = False,
) -> Triangles:
    """Marching cubes of a whole in-memory volume ``(nz, ny, nx)`` (see
    :func:`marching_cubes_slab`); ``levels`` is a number or increasing sequence."""
    lv = np.atleast_1d(np.asarray(levels, np.float64))
    return marching_cubes_slab(volume, lv, spacing=spacing, origin=origin, normals=normals)


# --------------------------------------------------------------------------- welding


@njit(cache=True, nogil=True)
def _weld(edges):
    n = edges.shape[0]
    cap = 1024
    while cap < 2 * n:  # ~n/2 distinct vertices on a closed surface: load <= 1/4
        cap *= 2
    keys = np.empty(cap, np.uint64)
    vals = np.full(cap, -1, np.int64)
    faces = np.empty((n, 3), np.int64)
    first = np.empty(3 * n, np.int64)  # corner index of each vertex's first use
    nv = 0
    mask = np.uint64(cap - 1)
    for i in range(n):
        for j in range(3):
            k = edges[i, j]
            h = (k * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(16)
            s = np.int64(h & mask)
            while vals[s] >= 0 and keys[s] != k:
                s = (s + 1) & (cap - 1)
            if vals[s] < 0:
                if 2 * (nv + 1) > cap:  # keep load <= 1/2: rehash into a bigger table
                    cap2 = cap * 2
                    keys2 = np.empty(cap2, np.uint64)
                    vals2 = np.full(cap2, -1, np.int64)
                    m2 = np.uint64(cap2 - 1)
                    for q in range(cap):
                        if vals[q] >= 0:
                            h2 = (keys[q] * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(16)
                            s2 = np.int64(h2 & m2)
                            while vals2[s2] >= 0:
                                s2 = (s2 + 1) & (cap2 - 1)
                            keys2[s2] = keys[q]
                            vals2[s2] = vals[q]
                    keys, vals, cap, mask = keys2, vals2, cap2, m2
                    h = (k * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(16)
                    s = np.int64(h & mask)
                    while vals[s] >= 0:
                        s = (s + 1) & (cap - 1)
                keys[s] = k
                vals[s] = nv
                first[nv] = 3 * i + j
                nv += 1
            faces[i, j] = vals[s]
    return faces, first[:nv]


def weld(
    edges: np.ndarray, points: np.ndarray, normals: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Turn triangles with a grid-edge id per corner into an indexed mesh.

    Corners with the same edge id become one vertex (their coordinates are
    identical by construction); vertices are numbered in order of first use, so
    the same triangle sequence always gives the same mesh.

    Parameters
    ----------
    edges : numpy.ndarray, shape (n, 3), uint64
    points : numpy.ndarray, shape (n, 3, 3), float32
    normals : numpy.ndarray, shape (n, 3, 3), optional

    Returns
    -------
    vertices : numpy.ndarray, shape (v, 3), float32
    faces : numpy.ndarray, shape (n, 3), int64
    vertex_normals : numpy.ndarray, shape (v, 3), float32, or None
    """
    edges = np.ascontiguousarray(edges, dtype=np.uint64).reshape(-1, 3)
    faces, first = _weld(edges)
    verts = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)[first]
    vn = None
    if normals is not None:
        vn = np.ascontiguousarray(normals, dtype=np.float32).reshape(-1, 3)[first]
    return verts, faces, vn


def weld_indices(edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertex numbering of :func:`weld` without gathering coordinates.

    Parameters
    ----------
    edges : numpy.ndarray, shape (n, 3), uint64

    Returns
    -------
    faces : numpy.ndarray, shape (n, 3), int64
        Vertex index of each corner, vertices numbered in order of first use.
    first : numpy.ndarray, shape (v,), int64
        Flat corner index (``3 * triangle + corner``) of each vertex's first use.
    """
    return _weld(np.ascontiguousarray(edges, dtype=np.uint64).reshape(-1, 3))


# --------------------------------------------------------------------------- streamed welding


def weld_table_entries(ny: int, nx: int) -> int:
    """Entries of the table :func:`weld_stream` keeps for a volume of slices
    ``(ny, nx)``: the edges of two slices (3 per grid point each) and the cell
    centres of one layer."""
    return 7 * int(ny) * int(nx)


@njit(cache=True, nogil=True)
def _weld_stream(e32, pts, nrm, with_normals, tags, index, nv, ny, nx, faces, verts, vids):
    area = ny * nx
    k = 0
    centre = np.uint64(1) << np.uint64(63)
    three = np.uint64(3)
    ua = np.uint64(area)
    for i in range(e32.shape[0]):
        o = 13 * i
        faces[o] = 3
        for j in range(3):
            e = np.uint64(e32[i, 2 * j]) | (np.uint64(e32[i, 2 * j + 1]) << np.uint64(32))
            if e & centre:
                lin = e & ~centre
                z = np.int64(lin // ua)
                slot = 6 * area + np.int64(lin % ua)
            else:
                lin = e // three
                z = np.int64(lin // ua)
                slot = (z & 1) * 3 * area + 3 * np.int64(lin % ua) + np.int64(e % three)
            if tags[slot] == z:
                g = index[slot]
            else:
                tags[slot] = z
                index[slot] = nv
                g = nv
                nv += 1
                for c in range(3):
                    verts[k, c] = pts[i, 3 * j + c]
                if with_normals:
                    for c in range(3):
                        verts[k, 3 + c] = nrm[i, 3 * j + c]
                vids[k] = e
                k += 1
            p = o + 1 + 4 * j
            faces[p] = g & 255
            faces[p + 1] = (g >> 8) & 255
            faces[p + 2] = (g >> 16) & 255
            faces[p + 3] = (g >> 24) & 255
    return nv, k


def weld_stream(rec: np.ndarray, normals: bool, tags: np.ndarray, index: np.ndarray, nv: int,
                ny: int, nx: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Weld the next records of a stream in cell-layer order into PLY blocks.

    A vertex can be used again only by triangles of the same or the next cell
    layer, so the vertex index of a grid edge is kept in a table of two
    slices (slot by slice parity, tagged with the slice) and of one layer's
    cell centres: no hashing, no table growth, memory fixed by the slice size.
    Vertices are numbered in order of first use, as :func:`weld` numbers them.

    Parameters
    ----------
    rec : numpy.ndarray, shape (n,)
        Records of :func:`record_dtype` with ids (and ``n`` with ``normals``),
        continuing the stream in cell-layer order.
    tags, index : numpy.ndarray, shape (weld_table_entries(ny, nx),), int32
        The stream's table (``tags`` filled with -1 at the start), updated.
    nv : int
        Vertices numbered so far.

    Returns
    -------
    vertices : numpy.ndarray, shape (k, 3 or 6), float32
        The new vertices (``x y z`` and normals): the bytes of PLY vertex records.
    faces : numpy.ndarray, shape (13 n,), uint8
        PLY face records (``uchar 3``, three little-endian int32).
    ids : numpy.ndarray, shape (k,), uint64
        Grid-edge ids of the new vertices.
    nv : int
        Vertices numbered after this call.
    """
    n = len(rec)
    ncomp = 6 if normals else 3
    verts = np.empty((3 * n, ncomp), np.float32)
    faces = np.empty(13 * n, np.uint8)
    vids = np.empty(3 * n, np.uint64)
    nrm = rec["n"] if normals else np.empty((1, 9), np.float32)
    nv2, k = _weld_stream(rec["e"], rec["p"], nrm, bool(normals), tags, index, np.int64(nv),
                          np.int64(ny), np.int64(nx), faces, verts, vids)
    return verts[:k], faces, vids[:k], int(nv2)
