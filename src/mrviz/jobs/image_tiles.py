"""Image tiles: the one place where rendering jobs split an image for the
shuffle, and write and publish it.

Every image job (surface rendering, volume rendering, the isosurface render
chain) divides the image into square tiles of ``tile_px`` pixels (``T =
tile_px * ss`` samples) numbered row-major (``tid = ty * ntx + tx``). The
shuffle carries either

* **tile blocks** (the default unit): one variable-length record per (tile,
  map task), the tile's covered samples in a sparse encoding
  (:mod:`mrviz.kernels.tileblock`), carried as blob pieces
  (:mod:`mrviz.blobs`) keyed by tile id, or
* **fragments** (the paper's unit): one record per sample, keyed by the
  sample's tile-major index ``tid * T * T + ly * T + lx``.

Reducers own blocks of ``block x block`` tiles (DZI) or whole rows of tiles
(PNG), dealt round-robin (:class:`TilePartitioner`); they composite each
tile, average its supersamples and write it (:class:`TileWriter`): a DZI tile
with the coarser levels inside the block, or, for a PNG, the tile row as an
independently compressed strip of the PNG's zlib stream. Publish completes
the pyramid above the blocks, or joins the strips (a byte copy).

The plan objects passed here need the attributes of
:class:`mrviz.jobs.render.RenderPlan`: ``width, height, ss, tile_px, T, ntx,
nty, block, nblocks, kind, background, reducers``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from mrviz.blobs import blob_groups
from mrviz.job import Batch, PlanInfo, TaskContext
from mrviz.kernels.tileblock import count_layers

#: Tile size of DZI pyramids (pixels).
DZI_TILE = 256

# --------------------------------------------------------------------------- partition


@dataclass(frozen=True)
class TilePartitioner:
    """Keys to reducers by block of tiles, blocks dealt round-robin.

    ``tile = key // key_per_tile`` (``T * T`` for fragment keys, 1 for tile
    block keys); ``block = (ty // B) * nbx + tx // B``, or ``ty`` when
    ``rows`` (a reducer owns whole tile rows); ``partition = block % P``.
    """

    num_partitions: int
    key_per_tile: int
    ntx: int
    block: int
    rows: bool = False

    def __call__(self, keys: np.ndarray) -> np.ndarray:
        tid = keys // np.uint64(self.key_per_tile) if self.key_per_tile != 1 else keys
        ty = tid // np.uint64(self.ntx)
        if self.rows:
            return (ty % np.uint64(self.num_partitions)).astype(np.int64)
        tx = tid % np.uint64(self.ntx)
        b = np.uint64(self.block)
        nbx = np.uint64(-(-self.ntx // self.block))
        blk = (ty // b) * nbx + tx // b
        return (blk % np.uint64(self.num_partitions)).astype(np.int64)


class TilePartitionerFactory:
    """Builds the :class:`TilePartitioner` once the engine knows ``--reducers``.

    Parameters
    ----------
    plan
        The image plan.
    tile_keys : bool
        Keys are tile ids (tile blocks) rather than sample indices (fragments).
    """

    def __init__(self, plan: Any, tile_keys: bool = False):
        self.plan = plan
        self.tile_keys = tile_keys

    def __call__(self, info: PlanInfo) -> TilePartitioner:
        p = self.plan
        rows = p.kind == "png"
        n = info.reducers or p.reducers
        n = max(1, min(int(n), p.nty if rows else p.nblocks))
        return TilePartitioner(n, 1 if self.tile_keys else p.T * p.T, p.ntx, p.block, rows)


def choose_tile_and_reducers(width: int, height: int, ss: int, kind: str, est_shuffle_bytes: float,
                             workers: int, memory: int, tile: int | None,
                             reducers: int | None) -> tuple[int, int, int]:
    """Tile size (pixels), block side (tiles) and reducer count.

    Reducers: enough that each one's share of the (estimated) shuffle sorts
    within its memory budget, at least one per worker. Tiles: 256 px for DZI;
    for PNG (reducers own tile rows) the largest power of two from 512 down to
    16 giving at least four tile rows per reducer.
    """
    by_bytes = math.ceil(est_shuffle_bytes * 2.3 / max(1, memory))
    r = reducers or max(workers, by_bytes, 1)
    if tile is None:
        if kind == "dzi":
            tile = DZI_TILE
        else:
            tile = 16
            for t in (512, 256, 128, 64, 32, 16):
                if -(-height // t) >= 4 * r:
                    tile = t
                    break
    ntiles_x, ntiles_y = -(-width // tile), -(-height // tile)
    block = 1
    if kind == "dzi":
        for b in (4, 2):
            if (-(-ntiles_x // b)) * (-(-ntiles_y // b)) >= 4 * r:
                block = b
                break
    nblocks = (-(-ntiles_x // block)) * (-(-ntiles_y // block)) if kind == "dzi" else ntiles_y
    return tile, block, max(1, min(r, nblocks))


# --------------------------------------------------------------------------- reduce input


def tile_segments(chunks: Iterable[Batch], tile_samples: int, ctx: TaskContext
                  ) -> Iterator[tuple[int, list[Batch]]]:
    """Group a key-sorted stream of fragment records into ``(tile id, batches)``."""
    cur = -1
    parts: list[Batch] = []
    ts = np.uint64(tile_samples)
    for b in chunks:
        if len(b) == 0:
            continue
        ctx.count("fragments_shuffled", len(b))
        tid = (b.keys // ts).astype(np.int64)
        cuts = np.flatnonzero(np.diff(tid)) + 1
        bounds = np.concatenate([[0], cuts, [len(b)]])
        for s, e in zip(bounds[:-1], bounds[1:], strict=True):
            t = int(tid[s])
            if t != cur:
                if parts:
                    yield cur, parts
                cur, parts = t, []
            parts.append(b.take(slice(s, e)))
    if parts:
        yield cur, parts


def tile_blocks(chunks: Iterable[Batch], ctx: TaskContext, layers: bool = True
                ) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """Group a key-sorted stream of tile-block pieces into ``(tile id, words,
    offsets)``: the tile's blocks (one per map task and emission) as uint32
    words, block ``i`` at ``words[offsets[i]:offsets[i + 1]]``."""
    for b in chunks:
        if len(b) == 0:
            continue
        for tid, data, offsets in blob_groups(b):
            words, woff = data.view(np.uint32), offsets // 4
            ctx.count("tile_blocks_shuffled", len(offsets) - 1)
            if layers:  # sample blocks (not sort-first triangle blocks)
                ctx.count("fragments_shuffled", int(count_layers(words, woff)))
            yield tid, words, woff


def tile_pixel_shape(plan: Any, tid: int) -> tuple[int, int, int, int]:
    """``(tx, ty, th, tw)``: tile position and its size in pixels (smaller at
    the image's right and bottom edges)."""
    tx, ty = tid % plan.ntx, tid // plan.ntx
    th = min(plan.tile_px, plan.height - ty * plan.tile_px)
    tw = min(plan.tile_px, plan.width - tx * plan.tile_px)
    return tx, ty, th, tw


# --------------------------------------------------------------------------- writing


class TileWriter:
    """Writes a reducer's finished tiles (uint8 RGBA, in tile order): DZI tiles
    (with the coarser levels inside each block), or PNG strips, one per tile
    row (a reducer owns whole rows: see :class:`TilePartitioner`)."""

    def __init__(self, plan: Any, output_dir: str):
        self.plan = plan
        self.count = 0
        self.dzi = DziBlockWriter(plan, output_dir) if plan.kind == "dzi" else None
        self.strips_dir = os.path.join(output_dir, "strips")
        self._ty = -1
        self._strip: np.ndarray | None = None
        if self.dzi is None:
            os.makedirs(self.strips_dir, exist_ok=True)

    def add(self, tid: int, tile: np.ndarray) -> None:
        """Write tile ``tid``, shape (th, tw, 4) uint8."""
        p = self.plan
        tx, ty = tid % p.ntx, tid // p.ntx
        if self.dzi is not None:
            self.dzi.add(tx, ty, tile)
        else:
            if ty != self._ty:
                self._flush_strip()
                self._ty = ty
                self._strip = empty_strip(p, ty)
            x0 = tx * p.tile_px
            self._strip[:, x0:x0 + tile.shape[1]] = tile[..., :self._strip.shape[2]]
        self.count += 1

    def _flush_strip(self) -> None:
        if self._strip is None:
            return
        write_strip(os.path.join(self.strips_dir, f"{self._ty}.strip"), self._strip)
        self._strip = None

    def close(self, ctx: TaskContext | None = None) -> None:
        if self.dzi is not None:
            self.dzi.close()
        self._flush_strip()
        if ctx is not None:
            ctx.count("tiles_written", self.count)


def empty_strip(plan: Any, ty: int) -> np.ndarray:
    """The pixels of tile row ``ty`` before any tile is drawn: shape
    (th, width, 3) uint8 of the background, or (th, width, 4) transparent."""
    th = min(plan.tile_px, plan.height - ty * plan.tile_px)
    if plan.background is None:
        return np.zeros((th, plan.width, 4), np.uint8)
    strip = np.empty((th, plan.width, 3), np.uint8)
    strip[...] = plan.background
    return strip


def write_strip(path: str, rows: np.ndarray) -> None:
    """Compress rows ``(h, w, c)`` as a PNG strip file (Adler-32, length, data)."""
    import struct

    from mrviz.io.image import encode_png_strip

    data, adler, length = encode_png_strip(rows)
    with open(path + ".tmp", "wb") as f:
        f.write(struct.pack("<IQ", adler, length))
        f.write(data)
    os.replace(path + ".tmp", path)


def read_strip(path: str) -> tuple[bytes, int, int]:
    """``(data, adler, length)`` of a strip file from :func:`write_strip`."""
    import struct

    with open(path, "rb") as f:
        adler, length = struct.unpack("<IQ", f.read(12))
        return f.read(), adler, length


class DziBlockWriter:
    """Writes full-resolution DZI tiles and, per finished block, the coarser
    levels inside the block (so publish only builds the levels above)."""

    def __init__(self, plan: Any, output_dir: str):
        from mrviz.io.image import TileStore

        self.plan = plan
        self.store = TileStore(os.path.join(output_dir, "files"), plan.width, plan.height,
                               plan.tile_px, fmt=tile_format(plan),
                               empty=empty_rgba(plan.background))
        self.levels = int(round(math.log2(plan.block)))
        self.cache: dict[tuple[int, int, int], np.ndarray] = {}
        self.block_row = -1
        self.blocks: set[tuple[int, int]] = set()

    def add(self, tx: int, ty: int, tile: np.ndarray) -> None:
        B = self.plan.block
        if ty // B != self.block_row:
            self._flush()
            self.block_row = ty // B
        self.store.write(self.store.top, tx, ty, tile)
        if self.levels:
            self.cache[(self.store.top, tx, ty)] = tile
            self.blocks.add((tx // B, ty // B))

    def _get(self, level: int, col: int, row: int) -> np.ndarray | None:
        t = self.cache.get((level, col, row))
        if t is None and self.plan.background is not None:
            return self.store.empty_tile(self.store.shape(level, col, row))
        return t

    def _flush(self) -> None:
        from mrviz.io.image import tile_grid

        B = self.plan.block
        st = self.store
        for bx, by in sorted(self.blocks):
            for j in range(1, self.levels + 1):
                level = st.top - j
                span = B >> j
                ncols, nrows = tile_grid(st.width, st.height, level, st.tile)
                for row in range(by * span, (by + 1) * span):
                    for col in range(bx * span, (bx + 1) * span):
                        if col >= ncols or row >= nrows:
                            continue
                        t = st.parent(level, col, row, get=self._get)
                        if t is not None:
                            st.write(level, col, row, t)
                            self.cache[(level, col, row)] = t
        self.cache.clear()
        self.blocks.clear()

    def close(self) -> None:
        self._flush()


def tile_format(plan: Any) -> str:
    """The DZI tile file format of a plan (``png`` unless it says ``jpg``)."""
    return getattr(plan, "tile_format", "png")


def empty_rgba(background: tuple | None) -> tuple[int, int, int, int]:
    """The colour of an empty tile: transparent, or the opaque background."""
    return (0, 0, 0, 0) if background is None else (*background, 255)


# --------------------------------------------------------------------------- publish


class TilePublish:
    """``publish(tmp_dir, final, result)``: assemble the PNG from the reducers'
    raw tiles, or complete the DZI pyramid above the reducers' blocks."""

    def __init__(self, plan: Any):
        self.plan = plan

    def __call__(self, tmp_dir: str, final: str, result: Any) -> None:
        p = self.plan
        if p.kind == "dzi":
            from mrviz.io.image import build_pyramid, max_level, publish_dzi

            files = os.path.join(tmp_dir, "files")
            os.makedirs(files, exist_ok=True)
            start = max_level(p.width, p.height) - int(round(math.log2(p.block)))
            build_pyramid(files, p.width, p.height, p.tile_px, from_level=max(0, start),
                          empty=empty_rgba(p.background), fmt=tile_format(p))
            publish_dzi(files, final, p.width, p.height, p.tile_px, tile_format(p))
            return
        from mrviz.io.image import encode_png_strip, write_png_strips

        strips = os.path.join(tmp_dir, "strips")
        empty: dict[int, tuple[bytes, int, int]] = {}

        def rows() -> Iterator[tuple[bytes, int, int]]:
            for ty in range(p.nty):
                path = os.path.join(strips, f"{ty}.strip")
                if os.path.exists(path):
                    yield read_strip(path)
                    continue
                blank = empty_strip(p, ty)  # a row of tiles no map task drew into
                if blank.shape[0] not in empty:
                    empty[blank.shape[0]] = encode_png_strip(blank)
                yield empty[blank.shape[0]]

        write_png_strips(final, p.width, p.height, 4 if p.background is None else 3, rows())
