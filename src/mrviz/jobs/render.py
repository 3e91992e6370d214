"""Surface rendering as one MapReduce step (paper section 4.1).

The unit through the shuffle is chosen per render (``shuffle``; the report
says which):

* ``tiles`` (sort-last): the **map** rasterises the triangles of a split into
  a dense z-buffer of an image *window* (the whole image when it fits a share
  of the task memory, else blocks of tiles the triangles are binned into), or
  into fragment lists for glass, and emits each touched tile as one sparse
  **tile block** (:mod:`mrviz.kernels.tileblock`: coverage mask + packed
  layers) carried as blob pieces keyed by tile id; the **combine** merges a
  task's repeated blocks of a tile; the **reduce** z-buffers a tile's blocks
  (nearest depth, ties to the smaller colour) or sorts and blends their layers
  (:mod:`mrviz.kernels.composite`), with no per-sample sort;
* ``triangles`` (sort-first): the map bins each chunk's triangles into one
  triangle block per tile they may touch, and the reduce rasterises its own
  tiles;
* ``fragments`` (the paper's): one record per covered sample keyed by its
  tile-major index, z-buffered or blended per tile in the reduce; the oracle
  of the other two in the tests;
* ``auto`` (default): triangles where the planning sample says they are far
  fewer bytes than the samples, else tiles.

Reducers own whole blocks of tiles (DZI) or tile rows (PNG), average the
supersamples and write DZI tiles or PNG strips (:mod:`mrviz.jobs.image_tiles`);
publish completes the pyramid above the blocks or joins the strips.

:func:`render` is the public entry point; :class:`FragmentMapper` is the map
over in-memory triangle arrays that other jobs (an isosurface map) can feed.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from mrviz.blobs import blob_dtype, pack_blobs, unpack_blobs
from mrviz.camera import Camera, infer_up, view_summary
from mrviz.errors import InputError
from mrviz.io.image import TILE_FORMATS
from mrviz.job import Batch, ByteRangeSplit, Job, ListSource, PlanInfo, Step, TaskContext
from mrviz.jobs.image_tiles import (
    TilePartitionerFactory,
    TilePublish,
    TileWriter,
    choose_tile_and_reducers,
    tile_blocks,
    tile_pixel_shape,
    tile_segments,
)
from mrviz.kernels import composite, footprint, raster, tileblock
from mrviz.kernels.sort import argsort_keys, gather

EFFECTS = ("opaque", "glass", "colormap-glass")
#: Largest image written as one PNG (w * h pixels); beyond it use .dzi.
PNG_MAX_PIXELS = 16384 * 16384
#: Largest image at all (pixels).
MAX_PIXELS = 1 << 36
MAX_SUPERSAMPLE = 8
DEFAULT_COLOR = (222, 214, 196)
FRAG_BYTES = 8 + raster.FRAG_DTYPE.itemsize
#: Shuffle units: sparse tile blocks (sort-last), the triangles of each tile
#: (sort-first: the reducers rasterise), the paper's per-sample fragments, or
#: auto (the smaller of tiles and triangles by the planning estimate).
SHUFFLE_UNITS = ("auto", "tiles", "triangles", "fragments")
#: Below this estimated shuffle (bytes) ``shuffle="auto"`` keeps tile blocks.
AUTO_MIN_SHUFFLE = 64 << 20
#: ``auto`` takes triangles when their estimated bytes are below this share of
#: the samples' estimate (measured sort-last shuffles were 1/4 of the estimate).
AUTO_MARGIN = 0.25
#: Face culling: none (default), or skip triangles wound clockwise ("back") or
#: counter-clockwise ("front") on screen.
CULL = ("none", "back", "front")
#: Record dtype of tile-block pieces.
TILE_BLOB = blob_dtype()
#: The map's dense window (8 bytes a sample) holds at most ``memory /
#: WINDOW_SHARE`` samples (a quarter of the task budget).
WINDOW_SHARE = 32
#: Map tasks per worker slot when the split size is not given. Each task keeps
#: one window accumulator over all its triangles, so the shuffle carries one
#: partial image per task: one per slot (measured on the 12.47 M bunny lattice,
#: 4096^2 and 8192^2: 1 worker 10-18 % faster than with two tasks, 2 workers
#: within the noise at 4096^2 and 16 % faster at 8192^2).
TASKS_PER_WORKER = 1
#: Triangles per unit of the window-major map's footprint index: the windows a
#: unit's triangles may touch are found once, and only those units are read
#: again for a window.
FOOTPRINT_UNIT = 1 << 13


# --------------------------------------------------------------------------- plan


@dataclass
class RenderPlan:
    """Everything map, reduce and publish need (picklable).

    Attributes
    ----------
    width, height : int
        Image size in pixels.
    ss : int
        Supersampling factor (``ss x ss`` samples per pixel).
    tile_px : int
        Tile size in pixels (DZI tile size for ``.dzi`` output).
    mvp : numpy.ndarray, shape (4, 4)
        World to clip space.
    shading : mrviz.kernels.raster.Shading
    effect : str
    opacity : float
    kbuffer : int
        Glass: blend only the k nearest layers (0 = all).
    kind : str
        ``"png"`` or ``"dzi"``.
    block : int
        Tiles per side of a reducer's block (a power of two).
    reducers : int
        Reducer count used when the engine is not told one.
    background : tuple of 3 ints, or None
        Opaque background colour; None = transparent.
    window_samples : int or None
        Samples of the map's dense window buffer (default: from task memory).
    fragment_alpha : bool
        Glass: every fragment's opacity is the alpha byte of its colour (set by
        the map, e.g. per surface) instead of ``opacity``.
    shuffle : {"tiles", "triangles", "fragments"}
        The unit through the shuffle: one sparse tile block per (tile, map
        task) (sort-last), the triangles that overlap each tile (sort-first:
        reducers rasterise their own tiles), or one record per covered sample
        (the paper's).
    tile_format : {"png", "jpg"}
        File format of DZI tiles.
    """

    width: int
    height: int
    ss: int
    tile_px: int
    mvp: np.ndarray
    shading: raster.Shading
    effect: str = "opaque"
    opacity: float = 0.3
    kbuffer: int = 0
    kind: str = "png"
    block: int = 1
    reducers: int = 1
    background: tuple | None = None
    window_samples: int | None = None
    camera: dict = field(default_factory=dict)
    fragment_alpha: bool = False
    shuffle: str = "tiles"
    tile_format: str = "png"

    @property
    def W(self) -> int:  # noqa: N802 - samples
        return self.width * self.ss

    @property
    def H(self) -> int:  # noqa: N802
        return self.height * self.ss

    @property
    def T(self) -> int:  # noqa: N802 - tile side in samples
        return self.tile_px * self.ss

    @property
    def ntx(self) -> int:
        return -(-self.width // self.tile_px)

    @property
    def nty(self) -> int:
        return -(-self.height // self.tile_px)

    @property
    def nblocks(self) -> int:
        return -(-self.ntx // self.block) * -(-self.nty // self.block)

    @property
    def opaque(self) -> bool:
        return self.effect == "opaque"


# --------------------------------------------------------------------------- map


@dataclass
class ArraySplit:
    """A split of in-memory triangles (for meshes read whole, and other sources).

    Attributes
    ----------
    tris : numpy.ndarray, shape (n, 3, 3), float32
    normals : numpy.ndarray, shape (n, 3, 3), float32, or None
    scalars : numpy.ndarray, shape (n, 3), float32, or None
    """

    index: int
    tris: np.ndarray
    normals: np.ndarray | None = None
    scalars: np.ndarray | None = None

    @property
    def nbytes(self) -> int:
        return int(self.tris.nbytes)

    @property
    def count(self) -> int:
        return len(self.tris)

    def triangles(self, ctx: TaskContext | None = None, chunk: int = 1 << 20):
        for s in range(0, len(self.tris), chunk):
            t = self.tris[s:s + chunk]
            if ctx is not None:
                ctx.advance(t.nbytes)
            yield (t, None if self.normals is None else self.normals[s:s + chunk],
                   None if self.scalars is None else self.scalars[s:s + chunk])


def split_triangles(split: Any, ctx: TaskContext | None, chunk: int
                    ) -> Iterator[tuple[np.ndarray, np.ndarray | None, np.ndarray | None]]:
    """``(tris, normals, scalars)`` chunks of a soup byte-range split, or of any
    split with a ``triangles(ctx, chunk)`` method."""
    if isinstance(split, ByteRangeSplit):
        from mrviz.io.soup import split_records

        for rec in split.chunks(ctx, chunk_bytes=chunk * split.dtype.itemsize):
            t, s = split_records(rec)
            yield t, None, s
        return
    yield from split.triangles(ctx, chunk)


class TriangleReader:
    """Triangles ``start .. start + count`` of a split, read again on demand
    (a soup byte range, or in-memory arrays), for the window-major map.

    Attributes
    ----------
    count : int
        Triangles in the split.
    nbytes : int
        The split's input bytes (for progress).
    """

    def __init__(self, split: Any):
        self.split = split
        self.count = int(split.count)
        self.nbytes = int(split.nbytes)

    def read(self, start: int, count: int
             ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """``(tris (n, 3, 3), normals (n, 3, 3) or None, scalars (n, 3) or None)``."""
        sp = self.split
        if isinstance(sp, ByteRangeSplit):
            from mrviz.io.soup import split_records

            t, s = split_records(sp.read(start, count))
            return t, None, s
        sl = slice(start, start + count)
        return (sp.tris[sl], None if sp.normals is None else sp.normals[sl],
                None if sp.scalars is None else sp.scalars[sl])


def triangle_reader(split: Any) -> TriangleReader | None:
    """A :class:`TriangleReader` for splits that can be read again cheaply
    (soup byte ranges, :class:`ArraySplit`); None for others (triangles made
    by the map, as an isosurface's)."""
    if isinstance(split, (ByteRangeSplit, ArraySplit)):
        return TriangleReader(split)
    return None


def _frag_batch(keys: np.ndarray, depth: np.ndarray, color: np.ndarray) -> Batch:
    v = np.empty(len(keys), raster.FRAG_DTYPE)
    v["depth"] = depth
    v["color"] = color
    return Batch(keys, v)


def _block_batch(tile_ids: np.ndarray, words: np.ndarray, offsets: np.ndarray) -> Batch:
    return pack_blobs(tile_ids.astype(np.uint64), words.view(np.uint8), offsets * 4, TILE_BLOB)


def window_tiles(ntx: int, nty: int, tiles: int) -> tuple[int, int]:
    """Tiles per side ``(wtx, wty)`` of the map's dense window: the whole image
    when it holds at most ``tiles`` tiles, else a block of about that many as
    square as the image allows (a chunk of a spatially coherent soup then
    meets fewer windows than a band of whole tile rows would)."""
    tiles = max(1, int(tiles))
    if ntx * nty <= tiles:
        return ntx, nty
    wtx = min(ntx, max(1, math.isqrt(tiles)))
    wty = min(nty, max(1, tiles // wtx))
    if wty == nty:  # the window holds whole columns: widen it instead
        wtx = min(ntx, max(1, tiles // nty))
    return wtx, wty


class FragmentMapper:
    """The render map over in-memory triangles: feed chunks with :meth:`add`,
    then :meth:`finish`; both yield batches of the plan's shuffle unit (tile
    block pieces, or fragments).

    Parameters
    ----------
    plan : RenderPlan
    memory : int
        Task memory budget; the dense window buffer (8 bytes a sample) takes a quarter.
    """

    GLASS_CHUNK = 1 << 15

    def __init__(self, plan: RenderPlan, memory: int = 512 << 20):
        self.plan = plan
        self.generated = 0
        self.skipped = 0
        self.triangles = 0
        #: triangles skipped as hidden (:meth:`add` with ``groups``)
        self.culled = 0
        self.tiles = plan.shuffle == "tiles"
        self.sort_first = plan.shuffle == "triangles"
        p = plan
        budget = p.window_samples or max(p.T * p.T, memory // WINDOW_SHARE)
        # emit at most ~memory/32 bytes of fragments (24 bytes each while built) at a time
        self.emit_samples = max(p.T * p.T, memory // 32 // 24)
        self.wtx, self.wty = window_tiles(p.ntx, p.nty, budget // (p.T * p.T))
        self.nwx = -(-p.ntx // self.wtx)
        self.nwy = -(-p.nty // self.wty)
        self._zb: np.ndarray | None = None
        self._cb: np.ndarray | None = None
        self._dirty: np.ndarray | None = None
        self._single = self.nwx * self.nwy == 1
        self._pending: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._pending_n = 0
        #: seconds spent reading input again, rasterising and encoding blocks
        self.times = {"read": 0.0, "raster": 0.0, "emit": 0.0}

    # windows ----------------------------------------------------------------
    def _window(self, w: int) -> tuple[np.ndarray, np.ndarray]:
        p = self.plan
        wx, wy = w % self.nwx, w // self.nwx
        wt = np.array([wx * self.wtx, wy * self.wty, min(p.ntx, (wx + 1) * self.wtx),
                       min(p.nty, (wy + 1) * self.wty)], np.int64)
        win = np.array([wt[0] * p.T, wt[1] * p.T, min(p.W, wt[2] * p.T),
                        min(p.H, wt[3] * p.T)], np.int64)
        return wt, win

    def _buffers(self, win: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p = self.plan
        if self._zb is None:
            n = self.wtx * self.wty * p.T * p.T
            self._zb = np.full(n, np.inf, np.float32)
            self._cb = np.zeros(n, np.uint32)
            self._dirty = np.zeros(self.wtx * self.wty, np.uint8)
        n = int((win[2] - win[0]) * (win[3] - win[1]))
        return self._zb[:n], self._cb[:n], self._dirty

    # feeding ----------------------------------------------------------------
    def add(self, tris: np.ndarray, normals: np.ndarray | None = None,
            scalars: np.ndarray | None = None, alpha: int | None = None,
            groups: raster.SpatialGroups | None = None) -> Iterator[Batch]:
        """Rasterise triangles ``(n, 3, 3)`` (optional per-vertex ``normals``
        ``(n, 3, 3)`` and ``scalars`` ``(n, 3)``); yields batches.
        ``alpha`` (0..255, glass modes) is written into the fragments' colour
        (see ``RenderPlan.fragment_alpha``). ``groups``: the same triangles
        and normals as :class:`~mrviz.kernels.raster.SpatialGroups`, drawn
        with occlusion culling when :attr:`occludes` (the same image)."""
        p = self.plan
        tris = np.ascontiguousarray(tris, np.float32).reshape(-1, 3, 3)
        self.triangles += len(tris)
        if len(tris) == 0:
            return
        if self.sort_first:
            yield self._bin_triangles(tris, normals, scalars, alpha)
            return
        if not p.opaque:
            yield from self._add_glass(tris, normals, scalars, alpha)
            return
        if self._single:
            # one window: no binning; every tile is emitted (once) by finish()
            wt, win = self._window(0)
            zb, cb, dirty = self._buffers(win)
            dirty[:] = 1
            t = time.perf_counter()
            if groups is not None and self.occludes and scalars is None:
                _, _, nf, sk, culled = raster.zbuffer_groups(groups, p.mvp, p.W, p.H, p.shading,
                                                             window=win, zb=zb, cb=cb)
                self.culled += culled
            else:
                _, _, nf, sk = raster.zbuffer_window(tris, p.mvp, p.W, p.H, p.shading, normals,
                                                     scalars, window=win, zb=zb, cb=cb)
            self.times["raster"] += time.perf_counter() - t
            self.generated += nf
            self.skipped += sk
            return
        ranges = raster.triangle_tile_ranges(tris, p.mvp, p.W, p.H, p.T)
        starts, index = raster.bin_by_window(ranges, self.wtx, self.wty, self.nwx, self.nwy)
        self.skipped += int((~np.isfinite(tris).all(axis=(1, 2))).sum())
        for w in range(self.nwx * self.nwy):
            idx = index[starts[w]:starts[w + 1]]
            if len(idx) == 0:
                continue
            wt, win = self._window(w)
            zb, cb, dirty = self._buffers(win)
            raster.mark_dirty(ranges, idx, wt, dirty)
            _, _, nf, _ = raster.zbuffer_window(tris, p.mvp, p.W, p.H, p.shading, normals, scalars,
                                           window=win, order=idx, zb=zb, cb=cb)
            self.generated += nf
            yield from self._emit(w)

    @property
    def occludes(self) -> bool:
        """Opaque samples of the base colour in one window: :meth:`add` can
        take :class:`~mrviz.kernels.raster.SpatialGroups` (per-vertex scalars
        aside)."""
        return (self.plan.opaque and not self.sort_first and self._single
                and self.plan.shading.color_mode == raster.COLOR_BASE)

    @property
    def window_major(self) -> bool:
        """Opaque samples in more than one window: :meth:`draw_window_major`
        gives each tile one block per task (where the split can be read again)."""
        return self.plan.opaque and not self.sort_first and not self._single

    def draw_window_major(self, reader: TriangleReader, ctx: TaskContext | None = None,
                          chunk: int = 1 << 20) -> Iterator[Batch]:
        """Rasterise all of a split window by window; each window's tiles are
        emitted once, when the window is whole.

        The window buffer is the only image memory. A first pass finds which
        windows each unit of :data:`FOOTPRINT_UNIT` triangles may touch (the
        screen box of the unit's world bounding box); then, per window, the
        units that touch it are read again (runs of at most ``chunk``
        triangles) and drawn into it, the kernel clipping to the window. The
        input is read about once per window a unit spans: near once for a
        spatially coherent soup (a tiled or scanned mesh, or one sorted by
        ``mrviz convert --order morton``), up to once per window for a soup
        shuffled at random.
        """
        n = reader.count
        self.triangles += n
        unit = FOOTPRINT_UNIT
        per = max(unit, chunk // unit * unit)
        nw = self.nwx * self.nwy
        touch = np.zeros((-(-n // unit), nw), bool)
        for s in range(0, n, per):
            t = time.perf_counter()
            tris, _, _ = reader.read(s, per)
            self.times["read"] += time.perf_counter() - t
            touch[s // unit:s // unit + -(-len(tris) // unit)] = self._unit_windows(tris, unit)
        nbytes = reader.nbytes
        for w in range(nw):
            units = np.flatnonzero(touch[:, w])
            if len(units) == 0:
                continue
            _, win = self._window(w)
            zb, cb, dirty = self._buffers(win)
            # runs of consecutive units, each within one aligned read of ``per`` triangles
            cuts = np.flatnonzero((np.diff(units) != 1) | (np.diff(units % (per // unit)) < 0))
            for run in np.split(units, cuts + 1):
                s, e = int(run[0]) * unit, min(n, (int(run[-1]) + 1) * unit)
                t0 = time.perf_counter()
                tris, normals, scalars = reader.read(s, e - s)
                t1 = time.perf_counter()
                _, _, nf, _ = raster.zbuffer_window(tris, self.plan.mvp, self.plan.W,
                                                    self.plan.H, self.plan.shading, normals,
                                                    scalars, window=win, zb=zb, cb=cb)
                self.times["read"] += t1 - t0
                self.times["raster"] += time.perf_counter() - t1
                self.generated += nf
                if ctx is not None:  # a unit's bytes count when it is read for its last window
                    done = run[~touch[run, w + 1:].any(axis=1)]
                    tri = int((np.minimum((done + 1) * unit, n) - done * unit).sum())
                    ctx.advance(tri * nbytes // max(1, n))
            dirty[:] = 1
            yield from self._emit(w)

    def _unit_windows(self, tris: np.ndarray, unit: int) -> np.ndarray:
        """Windows each unit of ``unit`` consecutive triangles may touch.

        Parameters
        ----------
        tris : numpy.ndarray, shape (n, 3, 3), float32

        Returns
        -------
        numpy.ndarray, shape (ceil(n / unit), nwy * nwx), bool
            A superset of the windows the kernel draws a unit's triangles into:
            the screen box of the projected corners of the unit's world
            bounding box (a box in front of the eye projects inside the hull of
            its corners), padded by two samples; every window for a box that
            reaches behind the near plane; none for a unit without a finite
            triangle (the kernel skips those; they are counted here).
        """
        p = self.plan
        lo, hi, bad = footprint.unit_boxes(tris, unit)
        self.skipped += int(bad)
        corners = np.stack([np.where(np.array([i & 1, i & 2, i & 4], bool), hi, lo)
                            for i in range(8)], axis=1)  # (k, 8, 3)
        with np.errstate(all="ignore"):  # the infinite boxes of units with no finite triangle
            c = corners @ p.mvp[:, :3].T + p.mvp[:, 3]  # clip coordinates (k, 8, 4)
            sx = (c[..., 0] / c[..., 3] + 1.0) * 0.5 * p.W
            sy = (1.0 - c[..., 1] / c[..., 3]) * 0.5 * p.H
            front = ((c[..., 2] + c[..., 3] >= 0).all(axis=1) & np.isfinite(sx).all(axis=1)
                     & np.isfinite(sy).all(axis=1))
            tw, th = self.wtx * p.T, self.wty * p.T  # window side in samples
            wx0 = np.where(front, np.clip((np.floor(sx.min(1)) - 2) // tw, 0, self.nwx), 0)
            wx1 = np.where(front, np.clip((np.floor(sx.max(1)) + 2) // tw, -1, self.nwx - 1),
                           self.nwx - 1)
            wy0 = np.where(front, np.clip((np.floor(sy.min(1)) - 2) // th, 0, self.nwy), 0)
            wy1 = np.where(front, np.clip((np.floor(sy.max(1)) + 2) // th, -1, self.nwy - 1),
                           self.nwy - 1)
        wx = np.arange(self.nwx)[None, None, :]
        wy = np.arange(self.nwy)[None, :, None]
        hit = ((wx >= wx0[:, None, None]) & (wx <= wx1[:, None, None])
               & (wy >= wy0[:, None, None]) & (wy <= wy1[:, None, None]))
        hit[(lo > hi).any(axis=1)] = False  # no finite triangle: drawn nowhere
        return hit.reshape(len(lo), -1)

    def _bin_triangles(self, tris, normals, scalars, alpha) -> Batch:
        """Sort-first: the chunk's triangles as one triangle block per tile
        they may touch (the reducers rasterise them)."""
        p = self.plan
        ranges = raster.triangle_tile_ranges(tris, p.mvp, p.W, p.H, p.T)
        starts, index = raster.bin_by_window(ranges, 1, 1, p.ntx, p.nty)
        self.skipped += int((~np.isfinite(tris).all(axis=(1, 2))).sum())
        none3 = np.empty((0, 3, 3), np.float32)
        tiles, words, offsets = tileblock.pack_triangles(
            starts, index, tris,
            none3 if normals is None else np.ascontiguousarray(normals, np.float32),
            np.empty((0, 3), np.float32) if scalars is None else
            np.ascontiguousarray(scalars, np.float32), 256 if alpha is None else int(alpha))
        return _block_batch(tiles, words, offsets)

    def _add_glass(self, tris, normals, scalars, alpha) -> Iterator[Batch]:
        p = self.plan
        for s in range(0, len(tris), self.GLASS_CHUNK):
            sl = slice(s, s + self.GLASS_CHUNK)
            k, d, c, sk = raster.rasterize(
                tris[sl], p.mvp, p.W, p.H, p.shading,
                None if normals is None else normals[sl],
                None if scalars is None else scalars[sl], tile=p.T)
            self.generated += len(k)
            self.skipped += sk
            if alpha is not None:
                c = (c & np.uint32(0x00FFFFFF)) | np.uint32((int(alpha) & 255) << 24)
            if not len(k):
                continue
            if not self.tiles:
                yield _frag_batch(k, d, c)
                continue
            self._pending.append((k, d, c))
            self._pending_n += len(k)
            if self._pending_n >= self.emit_samples:
                yield from self._flush_glass()

    def _flush_glass(self) -> Iterator[Batch]:
        """The pending glass fragments as layered tile blocks (the k nearest
        per sample with a k-buffer)."""
        if not self._pending:
            return
        p = self.plan
        keys = np.concatenate([k for k, _, _ in self._pending])
        depth = np.concatenate([d for _, d, _ in self._pending])
        color = np.concatenate([c for _, _, c in self._pending])
        self._pending, self._pending_n = [], 0
        keys, order = argsort_keys(keys)
        depth, color = depth[order], color[order]
        if p.kbuffer:
            keep = raster.knearest_per_key(keys, depth, color, p.kbuffer)
            keys, depth, color = keys[keep], depth[keep], color[keep]
        S = np.uint64(p.T * p.T)
        layers = np.empty((len(keys), 2), np.uint32)
        layers[:, 0] = depth.view(np.uint32)
        layers[:, 1] = color
        tiles, words, offsets = tileblock.encode_layers((keys // S).astype(np.int64),
                                                 (keys % S).astype(np.int64), layers, int(S))
        yield _block_batch(tiles, words, offsets)

    def _emit(self, w: int) -> Iterator[Batch]:
        wt, win = self._window(w)
        zb, cb, dirty = self._buffers(win)
        p = self.plan
        rows = max(1, self.emit_samples // (p.T * p.T * int(wt[2] - wt[0])))
        for ty in range(int(wt[1]), int(wt[3]), rows):
            t = time.perf_counter()
            if self.tiles:
                tiles, words, offsets = tileblock.encode_window(zb, cb, win, wt, p.T, p.ntx, dirty,
                                                         ty, ty + rows)
                out = _block_batch(tiles, words, offsets) if len(tiles) else None
            else:
                k, d, c = raster.emit_dirty_tiles(zb, cb, win, wt, p.T, p.ntx, dirty, ty,
                                                  ty + rows)
                out = _frag_batch(k, d, c) if len(k) else None
            self.times["emit"] += time.perf_counter() - t
            if out is not None:
                yield out

    def finish(self) -> Iterator[Batch]:
        """Yield what is still buffered (the single-window z-buffer, pending
        glass fragments)."""
        if self._single and self._zb is not None:
            yield from self._emit(0)
        yield from self._flush_glass()

    def count(self, ctx: TaskContext) -> None:
        ctx.count("fragments_generated", self.generated)
        ctx.count("triangles", self.triangles)
        ctx.count("triangles_skipped", self.skipped)
        for k, v in self.times.items():
            ctx.count(f"map_{k}_s", v)


class RenderMap:
    """``map(split, ctx)`` of the render step (picklable)."""

    def __init__(self, plan: RenderPlan):
        self.plan = plan

    def __call__(self, split: Any, ctx: TaskContext) -> Iterator[Batch]:
        mapper = FragmentMapper(self.plan, ctx.memory)
        chunk = max(4096, ctx.memory // 16 // 48)
        reader = triangle_reader(split)
        if reader is not None and mapper.window_major:
            yield from mapper.draw_window_major(reader, ctx, chunk)
        else:
            for tris, normals, scalars, *alpha in split_triangles(split, ctx, chunk):
                # a split may add a fourth item: the chunk's fragment alpha
                yield from mapper.add(tris, normals, scalars, *alpha)
            yield from mapper.finish()
        mapper.count(ctx)


# --------------------------------------------------------------------------- combine


def combine_nearest(batch: Batch) -> Batch:
    """Per-task z-buffer of fragment records: the nearest fragment per key
    (input in emission order)."""
    if raster.strictly_increasing(batch.keys):
        return batch
    keys, order = argsort_keys(batch.keys)
    values = gather(batch.values, order)
    win = raster.nearest_per_key(keys, values["depth"], values["color"])
    return Batch(keys[win], values[win])


class CombineKNearest:
    """Glass k-buffer combine of fragment records: the ``k`` nearest per key
    (sorted input)."""

    def __init__(self, k: int):
        self.k = int(k)

    def __call__(self, batch: Batch) -> Batch:
        idx = raster.knearest_per_key(batch.keys, batch.values["depth"], batch.values["color"],
                                 self.k)
        return batch.take(idx)


class CombineTileBlocks:
    """Merge the blocks of one tile that a map task emitted more than once
    (one z-buffer, or one layer list cut to the k nearest), key-sorted input."""

    def __init__(self, plan: RenderPlan):
        self.plan = plan

    def __call__(self, batch: Batch) -> Batch:
        keys, data, offsets = unpack_blobs(batch)
        if len(keys) < 2 or raster.strictly_increasing(keys):
            return batch
        words = data.view(np.uint32)
        woff = offsets // 4
        cuts = np.concatenate([[0], np.flatnonzero(np.diff(keys)) + 1, [len(keys)]])
        out_tiles, out_words = [], []
        for a, b in zip(cuts[:-1], cuts[1:], strict=True):
            part = words[woff[a]:woff[b]]
            if b - a > 1:
                part = self._merge(int(keys[a]), part, woff[a:b + 1] - woff[a])
            out_tiles.append(int(keys[a]))
            out_words.append(part)
        lens = np.array([len(w) for w in out_words], np.int64)
        offs = np.concatenate([[0], np.cumsum(lens)])
        return _block_batch(np.array(out_tiles, np.int64), np.concatenate(out_words), offs)

    def _merge(self, tid: int, words: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        p = self.plan
        S = p.T * p.T
        if p.opaque:
            return tileblock.encode_zbuffer(*_zbuffer_blocks(S, words, offsets), p.T)
        local, layers = _layers_by_sample(S, words, offsets)
        if p.kbuffer:
            keep = raster.knearest_per_key(local.astype(np.uint64),
                                      np.ascontiguousarray(layers[:, 0]).view(np.float32),
                                      np.ascontiguousarray(layers[:, 1]), p.kbuffer)
            local, layers = local[keep], layers[keep]
        _, w, _ = tileblock.encode_layers(np.full(len(local), tid, np.int64), local,
                                   np.ascontiguousarray(layers), S)
        return w


def _zbuffer_blocks(S: int, words: np.ndarray, offsets: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The nearest depth ``(S,)`` float32 and colour ``(S,)`` uint32 of a
    tile's single-layer blocks."""
    zb = np.full(S, np.inf, np.float32)
    cb = np.zeros(S, np.uint32)
    tileblock.merge_nearest(words, offsets, zb, cb)
    return zb, cb


def _layers_by_sample(S: int, words: np.ndarray, offsets: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Every layer of a tile's blocks grouped by sample (arrival order kept
    within a sample): ``local (L,)`` int64 and ``layers (L, 2)`` uint32."""
    local, layers = tileblock.decode_layers(words, offsets)
    order = composite.group_by_sample(local, S)
    return local[order], layers[order]


# --------------------------------------------------------------------------- reduce


def _finish_tile(plan: RenderPlan, tid: int, rgba: np.ndarray) -> np.ndarray:
    """Premultiplied samples ``(T * T, 4)`` of tile ``tid`` to its uint8 RGBA
    pixels ``(th, tw, 4)`` (straight alpha, over the background if any)."""
    _, _, th, tw = tile_pixel_shape(plan, tid)
    p = plan
    bg = np.asarray(p.background if p.background is not None else (0, 0, 0), np.float64)
    return raster.resolve_uint8(rgba, p.T, p.ss, th, tw, bg, p.background is not None)


def _finish_opaque(plan: RenderPlan, tid: int, zb: np.ndarray, cb: np.ndarray,
                   stride: int) -> np.ndarray:
    """A tile's z-buffer (rows of ``stride`` samples) straight to its uint8 RGBA
    pixels: the bytes of :func:`_finish_tile` of its premultiplied samples."""
    _, _, th, tw = tile_pixel_shape(plan, tid)
    p = plan
    bg = np.asarray(p.background if p.background is not None else (0, 0, 0), np.float64)
    return raster.opaque_pixels(zb, cb, stride, p.ss, th, tw, bg, p.background is not None)


def _blend(plan: RenderPlan, local: np.ndarray, depth: np.ndarray, color: np.ndarray
           ) -> np.ndarray:
    """Glass: blend a tile's layers (``local`` non-decreasing) front to back."""
    opacity = -1.0 if plan.fragment_alpha else plan.opacity
    return composite.blend_colors(local, depth, color, plan.T * plan.T, opacity, plan.kbuffer)


def resolve_tile(plan: RenderPlan, tid: int, parts: list[Batch]) -> np.ndarray:
    """The output pixels of tile ``tid`` from its fragment records.

    Returns
    -------
    numpy.ndarray, shape (th, tw, 4), uint8 RGBA (straight alpha, over the
    background when the plan has one); ``th, tw`` the tile's size in pixels
    (smaller at the image edges).
    """
    p = plan
    T = p.T
    b = Batch.concat(parts, raster.FRAG_DTYPE)
    local = (b.keys - np.uint64(tid * T * T)).astype(np.int64)
    d, c = b.values["depth"], b.values["color"]
    if p.opaque:
        zb = np.full(T * T, np.inf, np.float32)
        cb = np.zeros(T * T, np.uint32)
        raster.zbuffer_scatter(local, d, c, zb, cb)
        return _finish_opaque(p, tid, zb, cb, T)
    rgba = _blend(p, local, np.ascontiguousarray(d), np.ascontiguousarray(c))
    return _finish_tile(p, tid, rgba)


def resolve_blocks(plan: RenderPlan, tid: int, words: np.ndarray, offsets: np.ndarray
                   ) -> np.ndarray:
    """The output pixels of tile ``tid`` from its tile blocks (see
    :func:`resolve_tile`); the same bytes as from the same fragments."""
    p = plan
    S = p.T * p.T
    if p.opaque:
        return _finish_opaque(p, tid, *_zbuffer_blocks(S, words, offsets), p.T)
    local, layers = _layers_by_sample(S, words, offsets)
    rgba = _blend(p, local, np.ascontiguousarray(layers[:, 0]).view(np.float32),
                  np.ascontiguousarray(layers[:, 1]))
    return _finish_tile(p, tid, rgba)


def _merge_triangle_blocks(blocks: list) -> list:
    """Join consecutive triangle blocks with the same attributes and alpha, so a
    tile's triangles are rasterised in one call (a call per map chunk costs
    more than its triangles at large images)."""
    out: list = []
    for b in blocks:
        if out and all((x is None) == (y is None) for x, y in zip(out[-1][1:3], b[1:3],
                                                                 strict=True)) \
                and out[-1][3] == b[3]:
            t, n, s, a = out[-1]
            out[-1] = (np.concatenate([t, b[0]]),
                       None if n is None else np.concatenate([n, b[1]]),
                       None if s is None else np.concatenate([s, b[2]]), a)
        else:
            out.append(b)
    return out


def resolve_triangles(plan: RenderPlan, tid: int, words: np.ndarray, offsets: np.ndarray
                      ) -> tuple[np.ndarray, int]:
    """Sort-first: rasterise the triangle blocks of tile ``tid`` into the tile.

    Returns
    -------
    tile : numpy.ndarray, shape (th, tw, 4), uint8
        As :func:`resolve_tile` (the same bytes as the other units).
    fragments : int
        Samples the triangles covered.
    """
    p = plan
    T, S = p.T, p.T * p.T
    tx, ty = tid % p.ntx, tid // p.ntx
    win = np.array([tx * T, ty * T, min(p.W, (tx + 1) * T), min(p.H, (ty + 1) * T)], np.int64)
    h, w = int(win[3] - win[1]), int(win[2] - win[0])
    blocks = _merge_triangle_blocks([tileblock.unpack_triangles(words[offsets[i]:offsets[i + 1]])
                                     for i in range(len(offsets) - 1)])
    nfrag = 0
    if p.opaque:
        zb = np.full(h * w, np.inf, np.float32)
        cb = np.zeros(h * w, np.uint32)
        for tris, normals, scalars, _ in blocks:
            nfrag += raster.zbuffer_window(tris, p.mvp, p.W, p.H, p.shading, normals, scalars,
                                      window=win, zb=zb, cb=cb)[2]
        return _finish_opaque(p, tid, zb, cb, w), nfrag
    local, depth, color = [], [], []
    for tris, normals, scalars, alpha in blocks:
        k, d, c, _ = raster.rasterize(tris, p.mvp, p.W, p.H, p.shading, normals, scalars,
                                 window=win, tile=T)
        if alpha is not None:
            c = (c & np.uint32(0x00FFFFFF)) | np.uint32((alpha & 255) << 24)
        local.append((k - np.uint64(tid * S)).astype(np.int64))
        depth.append(d)
        color.append(c)
    loc = np.concatenate(local) if local else np.empty(0, np.int64)
    nfrag = len(loc)
    order = composite.group_by_sample(loc, S)
    rgba = _blend(p, loc[order], np.concatenate(depth)[order] if depth else
                  np.empty(0, np.float32), np.concatenate(color)[order] if color else
                  np.empty(0, np.uint32))
    return _finish_tile(p, tid, rgba), nfrag


def finish_pixels(plan: RenderPlan, premult: np.ndarray) -> np.ndarray:
    """Premultiplied float RGBA ``(h, w, 4)`` to the output's uint8 RGBA (over
    the background). (Used by other jobs that resolve their own tiles.)"""
    return raster.to_uint8_rgba(premult, plan.background)


class RenderReduce:
    """``reduce(chunks, ctx)`` of the render step: resolve and write whole tiles."""

    def __init__(self, plan: RenderPlan):
        self.plan = plan

    def __call__(self, chunks: Iterator[Batch], ctx: TaskContext) -> Iterator[Batch]:
        p = self.plan
        writer = TileWriter(p, ctx.output_dir)
        if p.shuffle == "triangles":
            nfrag = 0
            for tid, words, offsets in tile_blocks(chunks, ctx, layers=False):
                tile, nf = resolve_triangles(p, tid, words, offsets)
                writer.add(tid, tile)
                nfrag += nf
            ctx.count("fragments_generated", nfrag)
        elif p.shuffle == "tiles":
            composite_s = encode_s = 0.0
            for tid, words, offsets in tile_blocks(chunks, ctx):
                t0 = time.perf_counter()
                tile = resolve_blocks(p, tid, words, offsets)
                t1 = time.perf_counter()
                writer.add(tid, tile)
                composite_s += t1 - t0
                encode_s += time.perf_counter() - t1
            ctx.count("reduce_composite_s", composite_s)
            ctx.count("reduce_encode_s", encode_s)
        else:
            for tid, parts in tile_segments(chunks, p.T * p.T, ctx):
                writer.add(tid, resolve_tile(p, tid, parts))
        t = time.perf_counter()
        writer.close(ctx)  # the last strip or block's levels
        ctx.count("reduce_encode_s", time.perf_counter() - t)
        return iter(())


# --------------------------------------------------------------------------- planning helpers


def _sample_triangles(source: Any, n: int = 4096) -> np.ndarray:
    """Up to ``n`` triangles spread over the source, for estimates (cheap reads)."""
    from mrviz.job import RecordFileSource

    if isinstance(source, TaskSource):
        source = source.source
    if isinstance(source, RecordFileSource):
        count = source.nbytes // source.dtype.itemsize
        if count == 0:
            return np.empty((0, 3, 3), np.float32)
        picks = 16
        per = max(1, n // picks)
        out = []
        with open(source.path, "rb") as f:
            for i in range(picks):
                start = (count * i) // picks
                f.seek(source.header + start * source.dtype.itemsize)
                rec = np.fromfile(f, source.dtype, min(per, count - start))
                out.append(np.ascontiguousarray(rec["v"], np.float32))
        return np.concatenate(out)
    items = getattr(source, "items", None)
    if items and all(isinstance(s, ArraySplit) for s in items):
        tris = np.concatenate([s.tris for s in items]) if len(items) > 1 else items[0].tris
        if len(tris) > n:
            tris = tris[np.linspace(0, len(tris) - 1, n).astype(np.int64)]
        return tris
    return np.empty((0, 3, 3), np.float32)


def estimate_fragments(cam: Camera, ss: int, sample: np.ndarray, total: int) -> float:
    """Expected fragments: mean projected area (in samples) of a sample of
    triangles, clipped to the image, times the triangle count."""
    if len(sample) == 0 or total == 0:
        return 0.0
    s = sample[np.isfinite(sample).all(axis=(1, 2))]
    if len(s) == 0:
        return 0.0
    pr = cam.project(s.reshape(-1, 3), samples=ss).reshape(-1, 3, 3)
    x, y = pr[..., 0], pr[..., 1]
    area = 0.5 * np.abs((x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0])
                        - (y[:, 1] - y[:, 0]) * (x[:, 2] - x[:, 0]))
    W, H = cam.width * ss, cam.height * ss
    inside = (x.max(1) >= 0) & (x.min(1) <= W) & (y.max(1) >= 0) & (y.min(1) <= H)
    area = np.where(inside & np.isfinite(area), np.minimum(area, W * H), 0.0)
    return float(area.mean() * total)


def estimate_sort_first_bytes(plan: RenderPlan, sample: np.ndarray, total: int) -> float:
    """Shuffle bytes of the sort-first unit (a 44-byte record per triangle
    and tile its bounding box overlaps), from a sample of triangles."""
    if len(sample) == 0 or total == 0:
        return 0.0
    return float(tiles_overlapped(plan, sample).mean() * total * 44)


def tiles_overlapped(plan: RenderPlan, tris: np.ndarray) -> np.ndarray:
    """How many tiles each triangle's screen box overlaps (as
    :func:`mrviz.kernels.raster.triangle_tile_ranges`, in numpy: the driver
    plans without compiling or loading a kernel). A triangle crossing the near
    plane counts every tile; one behind it, off-screen or not finite, none.

    Parameters
    ----------
    tris : numpy.ndarray, shape (n, 3, 3)

    Returns
    -------
    numpy.ndarray, shape (n,), int64
    """
    v = np.asarray(tris, np.float64).reshape(-1, 3)
    clip = (v @ plan.mvp[:, :3].T + plan.mvp[:, 3]).reshape(-1, 3, 4)
    cx, cy, cz, cw = (clip[..., i] for i in range(4))
    behind = cz + cw < 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        sx = np.where(behind, np.nan, (cx / cw + 1.0) * 0.5 * plan.W)
        sy = np.where(behind, np.nan, (1.0 - cy / cw) * 0.5 * plan.H)
    T = plan.T
    x0 = np.maximum(0.0, np.floor(np.nanmin(np.where(behind, np.inf, sx), axis=1) - 1.0))
    x1 = np.minimum(plan.W - 1.0, np.ceil(np.nanmax(np.where(behind, -np.inf, sx), axis=1) + 1))
    y0 = np.maximum(0.0, np.floor(np.nanmin(np.where(behind, np.inf, sy), axis=1) - 1.0))
    y1 = np.minimum(plan.H - 1.0, np.ceil(np.nanmax(np.where(behind, -np.inf, sy), axis=1) + 1))
    ok = np.isfinite(tris).all(axis=(1, 2)) & (x0 <= x1) & (y0 <= y1)
    with np.errstate(invalid="ignore"):
        nx = np.where(ok, np.floor_divide(x1, T) - np.floor_divide(x0, T) + 1, 0)
        ny = np.where(ok, np.floor_divide(y1, T) - np.floor_divide(y0, T) + 1, 0)
    n = (nx * ny).astype(np.int64)
    nb = behind.sum(axis=1)
    n[(nb > 0) & (nb < 3) & np.isfinite(tris).all(axis=(1, 2))] = plan.ntx * plan.nty
    n[nb == 3] = 0
    return n


# --------------------------------------------------------------------------- inputs


@dataclass
class RenderInput:
    """A resolved render input: the source of splits and what framing needs."""

    source: Any
    count: int
    bounds: np.ndarray | None
    scalar_range: tuple[float, float] | None
    has_scalars: bool
    #: The shading the normals give, for the report.
    shading: str = "flat"
    #: The up axis of the format's convention (STL: z), for :func:`mrviz.camera.infer_up`.
    convention: str = "y"


@dataclass
class TaskSource:
    """A soup's record source whose default splits are whole map tasks:
    :data:`TASKS_PER_WORKER` per worker slot of the engine's plan (each task
    keeps one window accumulator over its whole range, so fewer, larger tasks
    ship fewer partial images). An explicit ``split_bytes`` is used as it is.

    Parameters
    ----------
    source : mrviz.job.RecordFileSource
    """

    source: Any

    @property
    def nbytes(self) -> int:
        return self.source.nbytes

    def splits(self, plan: PlanInfo) -> list:
        if self.source.split_bytes:
            return self.source.splits(plan)
        rec = self.source.dtype.itemsize
        want = -(-self.source.nbytes // max(1, TASKS_PER_WORKER * plan.workers))
        want = -(-want // rec) * rec  # whole records, rounded up: no short last task
        return self.source.splits(replace(plan, split_bytes=max(MIN_TASK_BYTES, want)))


#: A default map task reads at least this much soup (tiny inputs: fewer tasks).
MIN_TASK_BYTES = 1 << 20


def open_input(input: Any, split_bytes: int | None = None, faces_per_split: int | None = None,
               workers: int = 1, shading: str = "auto") -> RenderInput:
    """A soup or mesh path, an :class:`mrviz.io.meshes.Mesh`, or a triangle
    array ``(n, 3, 3)`` as a render input, with the normals ``shading`` asks
    for (:data:`mrviz.io.meshes.SHADINGS`; a soup is always flat). Without
    ``split_bytes`` / ``faces_per_split`` the input is cut into
    :data:`TASKS_PER_WORKER` map tasks per worker."""
    from mrviz.io.meshes import MESH_EXTENSIONS, SHADINGS, Mesh, read_mesh, shading_normals

    if shading not in SHADINGS:
        raise InputError(f"--shading: choose {', '.join(SHADINGS)}, got {shading!r}")
    convention = "y"

    def per_split(n: int) -> int:
        if faces_per_split:
            return int(faces_per_split)
        return max(4096, -(-n // max(1, TASKS_PER_WORKER * workers)))

    if isinstance(input, np.ndarray):
        tris = np.ascontiguousarray(input, np.float32).reshape(-1, 3, 3)
        input = Mesh(tris.reshape(-1, 3), np.arange(3 * len(tris), dtype=np.int64).reshape(-1, 3))
    if isinstance(input, (str, os.PathLike)):
        path = os.fspath(input)
        if not os.path.exists(path):
            raise InputError(f"{path}: no such file")
        ext = os.path.splitext(path)[1].lower()
        if ext in MESH_EXTENSIONS:
            input = read_mesh(path)
            convention = "z" if ext == ".stl" else "y"  # STL: CAD and 3-D printing are z-up
            if len(input.faces) == 0:  # an empty or garbled file: refused, as simplify does
                raise InputError(f"{path}: the mesh has no triangles")
        else:
            from mrviz.io.soup import soup_info, soup_source

            if shading == "smooth":
                raise InputError(f"--shading smooth: {path} is a triangle soup, whose "
                                 "triangles share no vertices to smooth across (render the "
                                 "mesh file it came from)")
            info = soup_info(path)
            if info.count == 0:
                raise InputError(f"{path}: the soup has no triangles")
            src = TaskSource(soup_source(path, split_bytes=split_bytes))
            return RenderInput(src, info.count, info.bounds, info.scalar_range, info.scalar)
    if isinstance(input, Mesh):
        m = input
        nf = len(m.faces)
        faces_per_split = per_split(nf)
        corners = shading_normals(m, shading)
        used_shading = "flat" if corners is None else (
            "the file's normals" if m.normals is not None else
            ("smooth" if shading == "smooth" else "auto"))
        splits = []
        for i, s in enumerate(range(0, max(1, nf), faces_per_split)):
            f = m.faces[s:s + faces_per_split]
            splits.append(ArraySplit(
                i, m.vertices[f], None if corners is None else corners[s:s + faces_per_split],
                None if m.scalars is None else m.scalars[f]))
        sr = None
        if m.scalars is not None and np.isfinite(m.scalars).any():
            sr = (float(np.nanmin(m.scalars)), float(np.nanmax(m.scalars)))
        used = m.vertices[np.unique(m.faces)] if nf else m.vertices[:0]
        return RenderInput(ListSource(splits), nf, _bounds(used), sr, m.scalars is not None,
                           used_shading, convention)
    if hasattr(input, "splits") and hasattr(input, "nbytes"):
        return RenderInput(input, 0, None, None, False, "as the source gives", "y")
    raise InputError(f"render: cannot render a {type(input).__name__}")


def _replayable(source: Any) -> bool:
    """Every split of ``source`` has a :func:`triangle_reader`."""
    if isinstance(source, TaskSource):
        return True
    items = getattr(source, "items", None)
    return isinstance(source, ListSource) and all(isinstance(s, ArraySplit) for s in items)


def _bounds(pts: np.ndarray) -> np.ndarray | None:
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) == 0:
        return None
    return np.array([pts.min(0), pts.max(0)], np.float64)


# --------------------------------------------------------------------------- API


def parse_background(bg: Any) -> tuple | None:
    """``None``/``"transparent"``, ``"R,G,B"``, ``"#rrggbb"``, ``"white"``,
    ``"black"`` or an RGB sequence to an ``(r, g, b)`` tuple of 0..255 (or None)."""
    if bg is None or (isinstance(bg, str) and bg.lower() in ("none", "transparent")):
        return None
    if isinstance(bg, str):
        s = bg.strip().lstrip("#")
        try:
            if "," in s:
                vals = tuple(int(v) for v in s.split(","))
            elif len(s) == 6:
                vals = tuple(int(s[i:i + 2], 16) for i in (0, 2, 4))
            else:
                vals = {"white": (255, 255, 255), "black": (0, 0, 0)}[s.lower()]
        except (ValueError, KeyError):
            raise InputError(f"--background: not a colour: {bg!r} (use R,G,B or #rrggbb)") \
                from None
        bg = vals
    vals = tuple(int(v) for v in bg)
    if len(vals) != 3 or not all(0 <= v <= 255 for v in vals):
        raise InputError(f"--background: need three values 0..255, got {bg!r}")
    return vals


@dataclass
class RenderSetup:
    """What every view of one render shares: the validated options, the opened
    input and its samples (built once by :func:`render_setup`; each view's
    plan by :func:`plan_view`)."""

    inp: RenderInput
    #: The framed box (given, or the input's), shape (2, 3).
    bounds: np.ndarray
    #: ``bounds=`` was given (framed as it is, not fitted to the triangles).
    bounds_given: bool
    #: Triangles for the up axis and the tight frame ``(m, 3, 3)``, and a
    #: smaller sample for the estimates ``(k, 3, 3)``.
    picked: np.ndarray
    sample: np.ndarray
    count: int
    up: str | None
    why: str
    width: int
    height: int
    ss: int
    kind: str
    effect: str
    opacity: float
    colormap: str | None
    ortho: bool
    fov: float
    front: str | None
    color: tuple
    ambient: float
    cull: str
    kbuffer: int | None
    tile: int | None
    reducers: int | None
    workers: int
    memory: int
    split_bytes: int | None
    window_samples: int | None
    shuffle: str
    tile_format: str
    background: tuple | None


def render_setup(
    input: Any,
    kind: str,
    size: tuple[int, int] = (1024, 768),
    supersample: int = 1,
    effect: str = "opaque",
    opacity: float = 0.3,
    colormap: str | None = None,
    zoom: float = 1.0,
    ortho: bool = False,
    *,
    outputs: Any,
    output: str,
    inputs: Any = None,
    overwrite: bool = False,
    camera: Camera | None = None,
    fov: float = 30.0,
    up: str | None = None,
    front: str | None = None,
    shading: str = "auto",
    bounds: Any = None,
    color: tuple = DEFAULT_COLOR,
    ambient: float = 0.25,
    background: Any = None,
    kbuffer: int | None = None,
    tile: int | None = None,
    workers: int | None = None,
    reducers: int | None = None,
    memory: int | None = None,
    split_bytes: int | None = None,
    window_samples: int | None = None,
    shuffle: str = "auto",
    tile_format: str = "png",
    cull: str = "none",
) -> RenderSetup:
    """Validate the options, check ``outputs`` (``(path, kind)`` pairs, see
    :func:`mrviz.io.atomic.check_outputs`), open the input and sample it: what
    :func:`plan_view` needs for any view. ``kind`` is the image kind of each
    view (``"png"`` or ``"dzi"``); ``output`` names the output in messages."""
    from mrviz.io.atomic import check_outputs, input_files
    from mrviz.kernels.colormap import NAMES

    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        raise InputError(f"--size: need width and height, got {size!r}") from None
    if w < 1 or h < 1:
        raise InputError(f"--size: width and height must be positive, got {w}x{h}")
    ss = int(supersample)
    if not 1 <= ss <= MAX_SUPERSAMPLE:
        raise InputError(f"--supersample: must be 1..{MAX_SUPERSAMPLE}, got {supersample}")
    if w * h > MAX_PIXELS or max(w, h) * ss > raster.MAX_SIDE:
        raise InputError(
            f"--size: {w}x{h} (supersample {ss}) is too large: at most {raster.MAX_SIDE} samples "
            f"per side and {MAX_PIXELS} pixels")
    if effect not in EFFECTS:
        raise InputError(f"--effect: unknown effect {effect!r} (choose from {', '.join(EFFECTS)})")
    if not (0.0 < float(opacity) <= 1.0):
        raise InputError(f"--opacity: must be in (0, 1], got {opacity}")
    if colormap is not None and colormap not in NAMES and colormap != "grey":
        raise InputError(f"--colormap: unknown colormap {colormap!r} (choose from "
                         f"{', '.join(NAMES)})")
    if not (math.isfinite(zoom) and zoom > 0):
        raise InputError(f"--zoom: must be positive, got {zoom}")
    if kbuffer is not None and int(kbuffer) < 1:
        raise InputError(f"--kbuffer: must be at least 1, got {kbuffer}")
    if cull not in CULL:
        raise InputError(f"--cull: unknown mode {cull!r} (choose from {', '.join(CULL)})")
    if shuffle not in SHUFFLE_UNITS:
        raise InputError(f"--shuffle: unknown unit {shuffle!r} (choose from "
                         f"{', '.join(SHUFFLE_UNITS)})")
    tile_format = {"jpeg": "jpg"}.get(str(tile_format).lower(), str(tile_format).lower())
    if tile_format not in TILE_FORMATS:
        raise InputError(f"--tile-format: unknown format {tile_format!r} (choose png or jpeg)")
    if tile is not None and not (8 <= int(tile) <= 4096):
        raise InputError(f"--tile: must be 8..4096 pixels, got {tile}")
    if kind == "png" and w * h > PNG_MAX_PIXELS:
        raise InputError(f"{output}: {w}x{h} is too large for one PNG "
                         f"(at most {PNG_MAX_PIXELS} pixels); write a .dzi pyramid instead")
    check_outputs(outputs, input_files(input) if inputs is None else inputs, overwrite)
    bg = parse_background(background)
    if tile_format == "jpg" and bg is None:
        bg = (0, 0, 0)  # JPEG has no alpha: tiles over an opaque background, black by default

    if workers is None:
        workers = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
            os.cpu_count() or 1)
    inp = open_input(input, split_bytes=split_bytes, workers=workers, shading=shading)
    if inp.count == 0 and inp.bounds is None and bounds is None and camera is None \
            and not isinstance(input, (str, os.PathLike, np.ndarray)) \
            and hasattr(input, "splits"):
        raise InputError("render: a Source input needs bounds= or camera= to frame the view")
    b = np.asarray(bounds, np.float64) if bounds is not None else inp.bounds
    if b is None or not np.isfinite(b).all():
        b = np.array([[-1.0, -1, -1], [1, 1, 1]])  # empty mesh: a background image
    why = "given"
    picked = np.empty((0, 3, 3), np.float32)
    if camera is None:
        # a sample of the triangles: for the up axis and a frame fitted to the object
        # itself (given bounds are framed as they are)
        picked = _sample_triangles(inp.source, 1 << 16)
        if up is None:
            up, why = infer_up(picked, b, inp.convention)
    count = inp.count or int(getattr(inp.source, "nbytes", 0) // 36)
    return RenderSetup(
        inp, b, bounds is not None, picked, _sample_triangles(inp.source), count, up, why, w, h,
        ss, kind, effect, float(opacity), colormap, bool(ortho), float(fov), front,
        tuple(color), float(ambient), cull, kbuffer, tile, reducers, int(workers),
        int(memory or (512 << 20)), split_bytes, window_samples, shuffle, tile_format, bg)


@dataclass
class ViewPlan:
    """One view's plan and what its planning estimated (:func:`plan_view`)."""

    plan: RenderPlan
    #: Estimated covered samples (capped by the image times the map tasks when opaque).
    fragments: float
    #: Estimated sort-first shuffle bytes.
    sort_first_bytes: float
    #: The view and why, for the report (None for a given camera).
    view: dict | None


def plan_view(setup: RenderSetup, azimuth: float | None = None,
              elevation: float | None = None, zoom: float = 1.0,
              camera: Camera | None = None) -> ViewPlan:
    """The plan of one view of ``setup``'s input: its camera (``camera``, or
    :meth:`mrviz.camera.Camera.around` the input at ``azimuth``, ``elevation``
    and ``zoom``), shading, tile size, reducers and shuffle unit. The same view
    planned twice gives the same plan, so a view of a many-view job writes the
    bytes of the single render of that view."""
    from mrviz.kernels.colormap import lut

    st = setup
    inp, b, w, h, ss = st.inp, st.bounds, st.width, st.height, st.ss
    effect, kbuffer, mem, workers = st.effect, st.kbuffer, st.memory, st.workers
    if not (math.isfinite(zoom) and zoom > 0):
        raise InputError(f"--zoom: must be positive, got {zoom}")
    view = None
    if camera is None:
        picked = st.picked
        camera = Camera.around(b, w, h, azimuth=azimuth, elevation=elevation, zoom=zoom,
                               ortho=st.ortho, fov=st.fov, up=st.up, front=st.front,
                               points=picked.reshape(-1, 3) if not st.bounds_given
                               and len(picked) else None)
        view = view_summary(st.up, st.why, azimuth, elevation)
    else:
        camera = camera.resized(w, h)
    mode, vmin, vmax, table = raster.COLOR_BASE, 0.0, 1.0, None
    cmap = st.colormap or ("viridis" if effect == "colormap-glass" else None)
    if cmap is not None:
        table = lut(cmap)
        if inp.has_scalars and inp.scalar_range is not None:
            mode = raster.COLOR_SCALAR
            vmin, vmax = inp.scalar_range
        else:
            mode = raster.COLOR_DEPTH
            vmin, vmax = camera.depth_range(b)
    shading = raster.Shading(camera.eye, camera.forward, ortho=camera.ortho, ambient=st.ambient,
                             base=st.color, lut=table, color_mode=mode, vmin=vmin, vmax=vmax,
                             cull=st.cull)

    count, sample, split_bytes = st.count, st.sample, st.split_bytes
    est = estimate_fragments(camera, ss, sample, count)
    nmaps = max(1, -(-int(getattr(inp.source, "nbytes", 0)) // int(split_bytes or (64 << 20)))
                if split_bytes or not isinstance(inp.source, (TaskSource, ListSource))
                else TASKS_PER_WORKER * workers)
    if effect == "opaque":
        est = min(est, float(w * h * ss * ss) * nmaps)
    elif kbuffer:
        est = min(est, float(w * h * ss * ss) * nmaps * int(kbuffer))
    tile_px, block, nred = choose_tile_and_reducers(w, h, ss, st.kind, est * FRAG_BYTES,
                                                    workers, mem, st.tile, st.reducers)
    probe = RenderPlan(w, h, ss, tile_px, camera.matrix(), shading)
    sort_first = estimate_sort_first_bytes(probe, sample, count)
    shuffle = chosen = st.shuffle
    if shuffle == "auto":
        # the smaller shuffle, where the shuffle is large enough to matter, while
        # one tile's triangles stay a small share of a task's memory
        per_tile = sort_first / max(1, probe.ntx * probe.nty)
        # (the sample estimate of sort-last ignores occlusion and overstates
        # it several times over: triangles must win by a wide margin). The
        # estimate is the one the rule was tuned on, samples capped per 64 MiB
        # of input, although a task now ships one image: sort-first's reducers
        # rasterise in tiles that stay in cache, faster per fragment than a
        # map's large window (1 GP, 133 M triangles, 2 workers: the tile-block
        # unit took 113 s, sort-first 84 s)
        old_maps = max(1, -(-int(getattr(inp.source, "nbytes", 0)) // (64 << 20)))
        auto_est = estimate_fragments(camera, ss, sample, count)
        if effect == "opaque" or kbuffer:
            auto_est = min(auto_est, float(w * h * ss * ss) * old_maps * int(kbuffer or 1))
        chosen = "triangles" if (len(sample) and sort_first < AUTO_MARGIN * auto_est * 8.0
                                 and auto_est * 8.0 > AUTO_MIN_SHUFFLE
                                 and per_tile < mem / 16) else "tiles"
    plan = RenderPlan(w, h, ss, tile_px, camera.matrix(), shading, effect, st.opacity,
                      int(kbuffer or 0), st.kind, block, nred, st.background, st.window_samples,
                      camera.to_dict(), shuffle=chosen, tile_format=st.tile_format)
    return ViewPlan(plan, est, sort_first, view)


def build_render_job(
    input: Any,
    output: str,
    size: tuple[int, int] = (1024, 768),
    supersample: int = 1,
    effect: str = "opaque",
    opacity: float = 0.3,
    colormap: str | None = None,
    azimuth: float | None = None,
    elevation: float | None = None,
    zoom: float = 1.0,
    ortho: bool = False,
    *,
    fov: float = 30.0,
    up: str | None = None,
    front: str | None = None,
    shading: str = "auto",
    camera: Camera | None = None,
    bounds: Any = None,
    color: tuple = DEFAULT_COLOR,
    ambient: float = 0.25,
    background: Any = None,
    kbuffer: int | None = None,
    tile: int | None = None,
    workers: int | None = None,
    reducers: int | None = None,
    memory: int | None = None,
    split_bytes: int | None = None,
    window_samples: int | None = None,
    shuffle: str = "auto",
    tile_format: str = "png",
    cull: str = "none",
    overwrite: bool = False,
    inputs: Any = None,
) -> tuple[Job, RenderPlan]:
    """Validate the options and build the render :class:`~mrviz.job.Job`
    (see :func:`render` for the parameters)."""
    from mrviz.io.atomic import image_outputs

    ext = os.path.splitext(str(output))[1].lower()
    if ext not in (".png", ".dzi"):
        raise InputError(f"{output}: output must end in .png or .dzi")
    kind = ext[1:]
    setup = render_setup(
        input, kind, size, supersample, effect, opacity, colormap, zoom, ortho,
        outputs=image_outputs(output), output=output, inputs=inputs, overwrite=overwrite,
        camera=camera, fov=fov, up=up, front=front, shading=shading, bounds=bounds,
        color=color, ambient=ambient, background=background, kbuffer=kbuffer, tile=tile,
        workers=workers, reducers=reducers, memory=memory, split_bytes=split_bytes,
        window_samples=window_samples, shuffle=shuffle, tile_format=tile_format, cull=cull)
    vp = plan_view(setup, azimuth, elevation, zoom, camera)
    plan, inp, count = vp.plan, setup.inp, setup.count
    est, sort_first, chosen, view = vp.fragments, vp.sort_first_bytes, plan.shuffle, vp.view
    if chosen == "triangles":
        step = Step("render", RenderMap(plan), TILE_BLOB,
                    TilePartitionerFactory(plan, tile_keys=True), RenderReduce(plan))
    elif chosen == "tiles":
        # a task emits a tile more than once only when it cannot draw window by
        # window (triangles made by the map over several windows) or for glass
        # (layers flushed as they come): then the combine merges the repeats
        repeats = not (effect == "opaque" and _replayable(inp.source))
        step = Step("render", RenderMap(plan), TILE_BLOB,
                    TilePartitionerFactory(plan, tile_keys=True), RenderReduce(plan),
                    combine=CombineTileBlocks(plan) if repeats else None, combine_sorted=True)
    else:
        if effect == "opaque":
            combine, combine_sorted = combine_nearest, False
        elif kbuffer:
            combine, combine_sorted = CombineKNearest(int(kbuffer)), True
        else:
            combine, combine_sorted = None, True
        step = Step("render", RenderMap(plan), raster.FRAG_DTYPE, TilePartitionerFactory(plan),
                    RenderReduce(plan), combine=combine, combine_sorted=combine_sorted)
    job = Job("render", inp.source, [step], output=str(output), publish=TilePublish(plan),
              output_kind=kind, overwrite=overwrite,
              kernels=f"render-{effect}-{chosen}-{kind}")
    job.view = dict(view or {}, shading=inp.shading)  # type: ignore[attr-defined]
    job.estimate = {  # type: ignore[attr-defined]
        "fragments": est, "triangles": count,
        # sort-last (samples in tile blocks, ~8 bytes a covered sample, before
        # occlusion) against sort-first (each triangle to every tile it may touch)
        "sort_last_bytes": est * 8.0,
        "sort_first_bytes": sort_first, "shuffle_asked": shuffle,
        # for the engine's free-space check (an upper bound: occlusion is ignored)
        "map_output_bytes": {"triangles": sort_first, "tiles": est * 8.0}.get(
            chosen, est * FRAG_BYTES)}
    return job, plan




def render_summary(job: Job, plan: RenderPlan) -> dict[str, Any]:
    """The ``render`` section of the job report: the plan and the shuffle choice."""
    return {
        "size": [plan.width, plan.height], "supersample": plan.ss, "tile": plan.tile_px,
        "block": plan.block, "effect": plan.effect, "kind": plan.kind,
        "shuffle": plan.shuffle, "tile_format": plan.tile_format,
        "estimated_fragments": job.estimate["fragments"],  # type: ignore[attr-defined]
        "estimated_shuffle_bytes": {  # type: ignore[attr-defined]
            "sort_last": job.estimate["sort_last_bytes"],
            "sort_first": job.estimate["sort_first_bytes"]},
        "camera": plan.camera,
        "view": getattr(job, "view", None),
    }
