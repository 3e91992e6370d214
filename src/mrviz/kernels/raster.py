"""Triangle rasterisation into fragments or a z-buffer: the Python front.

Conventions
-----------
* Image coordinates: ``x`` to the right, ``y`` down, pixel ``(x, y)`` has its
  sample at the centre ``(x + 0.5, y + 0.5)``. Sizes here are in samples (the
  sub-pixels when supersampling).
* Clip space is OpenGL's: a point is in front of the near plane when
  ``z + w >= 0``; NDC ``x, y`` in ``[-1, 1]`` map to the image with ``y`` up.
* Vertices are snapped to 1/256 of a sample and edge functions are exact
  integers with the top-left fill rule (:mod:`mrviz.kernels.edges`), so a
  sample on an edge shared by two triangles is drawn by exactly one of them.
* Triangles are clipped (in clip space) against the near plane and a guard band
  around the image, then restricted to a window ``[wx0, wx1) x [wy0, wy1)``.
* Depth is the eye-space distance along the view axis, interpolated
  perspective-correctly. A fragment is ``(depth float32, color uint32)`` with
  the colour packed ``r | g << 8 | b << 16 | a << 24``. The nearest fragment
  wins; equal depths are broken by the smaller packed colour, so the result
  does not depend on the order of the triangles or of the map tasks.
* Shading: a headlight (light at the eye) with two-sided Lambert plus ambient,
  on the face normal or, when given, interpolated per-vertex normals.
  Colour: a base colour, or a per-vertex scalar or the depth through a lookup
  table.

Keys of emitted fragments are tile-major: with tile size ``T`` samples and
``ntx`` tiles per row, ``key = ((ty * ntx + tx) * T + ly) * T + lx``; with
``T = 0`` they are row-major ``y * width + x``.

The work is done by :mod:`~mrviz.kernels.raster_setup` (vertex stage and
triangle setup, many triangles at once), :mod:`~mrviz.kernels.raster_draw`
(set-up triangles to samples) and :mod:`~mrviz.kernels.raster_resolve`
(z-buffers to fragments and pixels, per-key combines);
:mod:`~mrviz.kernels.raster_bins` says which tiles a triangle may touch;
:mod:`~mrviz.kernels.raster_occlusion` skips groups of triangles hidden in a
z-buffer (:class:`SpatialGroups`, :func:`zbuffer_groups`: one sort of a chunk
for many views). This
module holds the calls (:func:`rasterize`, :func:`zbuffer_window`) and names
the kernels the jobs use.
"""

from __future__ import annotations

import numpy as np

from mrviz.kernels import edges as E
from mrviz.kernels import raster_draw as D
from mrviz.kernels import raster_occlusion as O
from mrviz.kernels import raster_setup as S
from mrviz.kernels.edges import MAX_SIDE  # noqa: F401
from mrviz.kernels.footprint import unit_boxes
from mrviz.kernels.morton import triangle_codes
from mrviz.kernels.raster_bins import bin_by_window, mark_dirty, triangle_tile_ranges  # noqa: F401
from mrviz.kernels.raster_draw import COLOR_BASE, COLOR_DEPTH, COLOR_SCALAR  # noqa: F401
from mrviz.kernels.raster_resolve import (  # noqa: F401
    emit_dirty_tiles,
    emit_window,
    knearest_per_key,
    nearest_per_key,
    opaque_pixels,
    opaque_rgba,
    resolve_uint8,
    strictly_increasing,
    supersample_average,
    to_uint8_rgba,
    zbuffer_scatter,
)
from mrviz.kernels.sort import argsort_keys, gather

#: Value of one fragment.
FRAG_DTYPE = np.dtype([("depth", "<f4"), ("color", "<u4")])

CULL_MODES = {"none": S.CULL_NONE, "back": S.CULL_BACK, "front": S.CULL_FRONT}


def pack_rgba(r, g, b, a=255):
    """Pack 8-bit channels into the uint32 fragment colour."""
    return (np.uint32(r) | (np.uint32(g) << 8) | (np.uint32(b) << 16)
            | (np.uint32(a) << 24)).astype(np.uint32)


def unpack_rgba(c: np.ndarray) -> np.ndarray:
    """Unpack uint32 colours, shape (...) -> (..., 4) uint8."""
    c = np.asarray(c, np.uint32)
    return c.view(np.uint8).reshape(c.shape + (4,))


_EMPTY_N = np.empty((0, 3, 3), np.float32)
_EMPTY_S = np.empty((0, 3), np.float32)
_GRAY = np.zeros((1, 3), np.uint8)
_NO_ORDER = np.empty(0, np.int64)


class Shading:
    """Shading and colour parameters of a rasterisation (a plain picklable object).

    Parameters
    ----------
    eye : array (3,)
        Camera position (headlight position).
    forward : array (3,)
        Unit view direction (depth is measured along it).
    ortho : bool
        Orthographic camera: the light comes along ``forward``.
    ambient : float
        Ambient share of the intensity (``ambient + (1 - ambient) * |n.l|``).
    base : array (3,)
        Base colour, 0..255.
    lut : numpy.ndarray, shape (L, 3), uint8, optional
        Colormap table for ``color_mode`` :data:`COLOR_SCALAR` / :data:`COLOR_DEPTH`.
    color_mode : int
    vmin, vmax : float
        Range mapped onto the table.
    cull : {"none", "back", "front"}
        Skip triangles that face away from the eye ("back": clockwise on
        screen; front faces are counter-clockwise, as in OpenGL) or towards it.
    """

    def __init__(self, eye, forward, ortho=False, ambient=0.25, base=(200, 200, 200),
                 lut=None, color_mode=COLOR_BASE, vmin=0.0, vmax=1.0, cull="none"):
        self.eye = np.asarray(eye, np.float64).reshape(3)
        self.forward = np.asarray(forward, np.float64).reshape(3)
        self.ortho = bool(ortho)
        self.ambient = float(ambient)
        self.base = np.asarray(base, np.float64).reshape(3)
        self.lut = _GRAY if lut is None else np.ascontiguousarray(lut, np.uint8)
        self.color_mode = int(color_mode)
        self.vmin = float(vmin)
        self.vmax = float(vmax)
        if cull not in CULL_MODES:
            raise ValueError(f"cull: one of {sorted(CULL_MODES)}, got {cull!r}")
        self.cull = cull


class _Call:
    """The arrays one rasterisation passes to the kernels."""

    def __init__(self, tris, mvp, width, height, shading: Shading, normals, scalars, window,
                 order):
        self.tris = np.ascontiguousarray(tris, np.float32).reshape(-1, 3, 3)
        self.vn = _EMPTY_N if normals is None else np.ascontiguousarray(normals, np.float32)
        self.sc = _EMPTY_S if scalars is None else np.ascontiguousarray(scalars, np.float32)
        self.win = np.array(window if window is not None else (0, 0, width, height), np.int64)
        self.use_order = order is not None
        self.order = _NO_ORDER if order is None else np.ascontiguousarray(order, np.int64)
        self.n = len(self.order) if self.use_order else len(self.tris)
        self.width, self.height = int(width), int(height)
        self.sh = shading
        self.cull = CULL_MODES[shading.cull]
        P = np.zeros(S.NP)
        P[S.P_MVP:S.P_MVP + 16] = np.asarray(mvp, np.float64).reshape(16)
        P[S.P_EYE:S.P_EYE + 3] = shading.eye
        P[S.P_FWD:S.P_FWD + 3] = shading.forward
        P[S.P_HW] = 0.5 * width * E.SUB
        P[S.P_HH] = 0.5 * height * E.SUB
        P[S.P_G] = E.guard_band.py_func(self.width, self.height)  # no compile for a scalar
        P[S.P_AMB] = shading.ambient
        P[S.P_BASE:S.P_BASE + 3] = shading.base
        P[S.P_ORTHO] = 1.0 if shading.ortho else 0.0
        self.P = P
        self.F = np.empty(S.NROWS * S.ST)
        self.sinv = 1.0 / (shading.vmax - shading.vmin) if shading.vmax > shading.vmin else 0.0

    def general(self, order, use_order, o0, o1, mode, zb, cb, keys, dep, col, n, tile=0,
                ntx=0):
        """:func:`mrviz.kernels.raster_draw.general` over ``order[o0:o1]``."""
        sh = self.sh
        return D.general(
            self.tris, self.vn, self.sc, order, use_order, o0, o1, self.P, self.win, self.cull,
            mode, zb, cb, keys, dep, col, n, tile, ntx, self.width, sh.color_mode, sh.lut,
            sh.vmin, self.sinv, self.F, np.empty((9, D.NATTR)), np.empty((9, D.NATTR)),
            np.empty(9, np.int64), np.empty(9, np.int64))


_Z0 = np.empty(0, np.float32)
_C0 = np.empty(0, np.uint32)
_K0 = np.empty(0, np.uint64)


def rasterize(tris, mvp, width, height, shading: Shading, normals=None, scalars=None,
              window=None, tile=0, order=None):
    """Rasterise triangles into fragments.

    Parameters
    ----------
    tris : numpy.ndarray, shape (n, 3, 3), float32
        World coordinates.
    mvp : numpy.ndarray, shape (4, 4)
        World to clip space.
    width, height : int
        Image size in samples.
    shading : Shading
    normals : numpy.ndarray, shape (n, 3, 3), optional
        Per-vertex normals.
    scalars : numpy.ndarray, shape (n, 3), optional
        Per-vertex scalar.
    window : (x0, y0, x1, y1), optional
        Only samples in this half-open window (default: the image).
    tile : int
        Key layout (see module doc); 0 = row-major.
    order : numpy.ndarray of int64, optional
        Indices of the triangles to draw (default: all).

    Returns
    -------
    keys : numpy.ndarray, shape (m,), uint64
    depth : numpy.ndarray, shape (m,), float32
    color : numpy.ndarray, shape (m,), uint32
    skipped : int
        Triangles with non-finite coordinates.
    """
    c = _Call(tris, mvp, width, height, shading, normals, scalars, window, order)
    ntx = -(-int(width) // tile) if tile > 0 else 0
    cap = max(1024, 4 * c.n)
    keys = np.empty(cap, np.uint64)
    dep = np.empty(cap, np.float32)
    col = np.empty(cap, np.uint32)
    o, n, skipped = 0, 0, 0
    while True:
        o, n, sk, need = c.general(c.order, c.use_order, o, c.n, D.MODE_EMIT, _Z0, _C0, keys,
                                   dep, col, n, int(tile), ntx)
        skipped += sk
        if o >= c.n:
            break
        cap = max(2 * len(keys), n + need)  # the kernel stopped before a triangle: grow
        keys, dep, col = (np.concatenate([a[:n], np.empty(cap - n, a.dtype)])
                          for a in (keys, dep, col))
    return keys[:n], dep[:n], col[:n], int(skipped)


def zbuffer_window(tris, mvp, width, height, shading: Shading, normals=None, scalars=None,
                   window=None, order=None, zb=None, cb=None):
    """Rasterise triangles straight into a dense z-buffer of a window.

    Parameters
    ----------
    (as :func:`rasterize`)
    zb, cb : numpy.ndarray, shape (wh * ww,), float32 / uint32, optional
        Buffers to update in place (default: new, empty ones).

    Returns
    -------
    zb : numpy.ndarray, shape (wh * ww,), float32
        Nearest depth per sample, ``inf`` where empty.
    cb : numpy.ndarray, shape (wh * ww,), uint32
        Its colour.
    fragments : int
        Fragments generated (before z-buffering).
    skipped : int
        Triangles with non-finite coordinates.
    """
    c = _Call(tris, mvp, width, height, shading, normals, scalars, window, order)
    npx = int((c.win[2] - c.win[0]) * (c.win[3] - c.win[1]))
    if zb is None:
        zb = np.full(npx, np.inf, np.float32)
        cb = np.zeros(npx, np.uint32)
    if c.sh.color_mode != COLOR_BASE:  # a colour table: every triangle along spans
        _, nfrag, skipped, _ = c.general(c.order, c.use_order, 0, c.n, D.MODE_ZBUF, zb, cb, _K0,
                                         _Z0, _C0, 0)
        return zb, cb, int(nfrag), int(skipped)
    lists = np.empty(2 * S.VCH, np.int64)
    gen = np.empty(8 * S.VCH, np.int64)
    o, nfrag, skipped = 0, 0, 0
    while o < c.n:
        o, ng, nf, sk = D.zbuffer(c.tris, c.vn, c.order, c.use_order, o, c.n, c.P, c.win, c.cull,
                                  zb, cb, c.F, lists, gen)
        nfrag += nf
        skipped += sk
        if ng:  # near-plane, guard-band and large triangles
            nfrag += c.general(gen, True, 0, ng, D.MODE_ZBUF, zb, cb, _K0, _Z0, _C0, 0)[1]
    return zb, cb, int(nfrag), int(skipped)


class SpatialGroups:
    """Triangles in Morton order of their centroids, cut into groups with their
    world boxes: the one preparation of a chunk that every view's
    :func:`zbuffer_groups` uses.

    Parameters
    ----------
    tris : numpy.ndarray, shape (n, 3, 3)
    normals : numpy.ndarray, shape (n, 3, 3), optional

    Attributes
    ----------
    tris, normals : numpy.ndarray
        The triangles (and normals) in the groups' order.
    starts : numpy.ndarray, shape (ng + 1,), int64
    lo, hi : numpy.ndarray, shape (ng, 3), float64
        Each group's box of finite triangles
        (:func:`mrviz.kernels.footprint.unit_boxes`).
    bad : int
        Triangles with a non-finite coordinate (never drawn).
    """

    def __init__(self, tris: np.ndarray, normals: np.ndarray | None = None):
        tris = np.ascontiguousarray(tris, np.float32).reshape(-1, 3, 3)
        n = len(tris)
        lo, hi, _ = unit_boxes(tris, max(1, n))
        box = (lo[0], hi[0]) if lo[0, 0] <= hi[0, 0] else (np.zeros(3), np.zeros(3))
        order = argsort_keys(triangle_codes(tris, *box))[1]
        self.tris = _gather_triangles(tris, order)
        self.normals = None if normals is None else _gather_triangles(normals, order)
        ng = -(-n // O.GROUP)
        self.starts = np.minimum(np.arange(ng + 1, dtype=np.int64) * O.GROUP, n)
        self.lo, self.hi, self.bad = unit_boxes(self.tris, O.GROUP)


def zbuffer_groups(groups: SpatialGroups, mvp, width, height, shading: Shading, window=None,
                   zb=None, cb=None) -> tuple[np.ndarray, np.ndarray, int, int, int]:
    """:func:`zbuffer_window` of the base colour over :class:`SpatialGroups`,
    nearest group first, skipping the groups hidden in the z-buffer: the same
    bytes.

    Returns
    -------
    zb, cb, fragments, skipped :
        As :func:`zbuffer_window` (fragments of the groups drawn; skipped: every
        non-finite triangle, drawn or not).
    culled : int
        Triangles in the groups skipped.
    """
    c = _Call(groups.tris, mvp, width, height, shading, groups.normals, None, window, None)
    if c.sh.color_mode != COLOR_BASE:
        raise ValueError("zbuffer_groups draws the base colour only")
    ww, wh = int(c.win[2] - c.win[0]), int(c.win[3] - c.win[1])
    if zb is None:
        zb = np.full(ww * wh, np.inf, np.float32)
        cb = np.zeros(ww * wh, np.uint32)
    ng = len(groups.lo)
    rect = np.empty((ng, 4), np.int64)
    gz = np.empty(ng, np.float32)
    O.group_rects(groups.lo, groups.hi, c.P, c.win, O.OCC_TILE, rect, gz)
    gorder = np.argsort(gz, kind="stable")  # nearest bound first
    t = O.OCC_TILE
    tz = np.empty(-(-ww // t) * -(-wh // t), np.float32)
    O.tile_zmax(zb, ww, wh, t, tz)
    lists = np.empty(2 * S.VCH, np.int64)
    gen = np.empty(8 * S.VCH, np.int64)
    i, nfrag, culled = 0, 0, 0
    while i < ng:
        i, ngen, nf, cu = O.draw_groups(c.tris, c.vn, groups.starts, gorder, i, rect, gz, c.P,
                                            c.win, c.cull, zb, cb, c.F, lists, gen, tz, t)
        nfrag += nf
        culled += cu
        if ngen:  # near-plane, guard-band and large triangles of group gorder[i - 1]
            nf = c.general(gen, True, 0, ngen, D.MODE_ZBUF, zb, cb, _K0, _Z0, _C0, 0)[1]
            nfrag += nf
            g = gorder[i - 1]
            O.update_tiles(zb, ww, wh, t, tz, *rect[g], groups.starts[g + 1] - groups.starts[g],
                           nf)
    return zb, cb, int(nfrag), int(groups.bad), int(culled)


def _gather_triangles(a: np.ndarray, order: np.ndarray) -> np.ndarray:
    """``a[order]`` of an (n, 3, 3) float32 array, as 36-byte records."""
    a = np.ascontiguousarray(a, np.float32).reshape(-1, 9)
    return gather(a.view(np.dtype((np.void, 36))).reshape(-1), order).view(np.float32).reshape(
        -1, 3, 3)

