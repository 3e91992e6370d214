"""Many views in one pass: an orbit, a list of cameras, isovalues, time
steps, as one render job.

A view is a camera (``phi`` = azimuth, ``theta`` = elevation, ``zoom``); an
image is a view of one *layer* of the input: an isovalue of an isosurface
render (:func:`mrviz.jobs.isosurface_render.build_isosurface_views_job`), a
time step of several inputs (:class:`LayerSource`), or the whole input. A map
task reads its split once and routes each chunk of triangles to the images
of its layer (:func:`layered_chunks`). The job keeps the render step of
:mod:`mrviz.jobs.render` and carries the view in the shuffle key: view ``v``'s
tile ``t`` has the key ``offsets[v] + t``, so one sorted key space holds every
view's tiles, each view with its own plan (its camera, tile size and
reducers, planned by :func:`mrviz.jobs.render.plan_view` exactly as the single
render of that view: its image has the same bytes).

* **map** (:class:`ViewsMap`): each task reads its split once per *group* of
  views and feeds every chunk to one :class:`~mrviz.jobs.render.FragmentMapper`
  per view of the group. A group holds as many views as have their dense
  window in half the task memory (:data:`VIEWS_SHARE`): one group, so one read,
  for 36 views of 1024^2 at the default 512 MiB (8 MiB a view); more views
  make more groups, each a read of the split (the report gives
  ``input_reads``). A view too large for one window is its own group and is
  drawn window by window (:meth:`FragmentMapper.draw_window_major`).
* **partition** (:class:`ViewsPartitioner`): each view's tile rows (PNG) or
  blocks (DZI), numbered across the views, dealt round-robin to reducers.
* **reduce** (:class:`ViewsReduce`): composites and writes each view's tiles
  with that view's :class:`~mrviz.jobs.image_tiles.TileWriter` under
  ``views/V/``.
* **publish** (:class:`ViewsPublish`): each view's image as the single
  render publishes it, then the Cinema database (:mod:`mrviz.io.cinema`) or
  the movie (:mod:`mrviz.io.movie`).
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from mrviz.camera import DEFAULT_AZIMUTH, DEFAULT_ELEVATION
from mrviz.errors import InputError
from mrviz.job import Batch, Job, PlanInfo, Step, TaskContext
from mrviz.jobs.image_tiles import TilePublish, TileWriter, tile_blocks
from mrviz.jobs.render import (
    TILE_BLOB,
    WINDOW_SHARE,
    CombineTileBlocks,
    FragmentMapper,
    RenderPlan,
    _replayable,
    plan_view,
    render_setup,
    resolve_blocks,
    split_triangles,
    triangle_reader,
    window_tiles,
)
from mrviz.kernels import raster

#: Outputs of a many-view render: a Cinema database or a movie.
VIEW_OUTPUTS = (".cdb", ".mp4")
#: The dense windows of one group of views take at most ``memory /
#: VIEWS_SHARE`` bytes of a map task (8 bytes a sample).
VIEWS_SHARE = 2
#: At most this many views in one job.
MAX_VIEWS = 100_000
#: The layer of an image drawn from every layer of the input.
ALL_LAYERS = -1


# --------------------------------------------------------------------------- view lists


@dataclass(frozen=True)
class View:
    """One camera of a many-view render: degrees around the up axis (``phi``,
    0 <= phi < 360), above the horizon (``theta``, -90..90), and a zoom."""

    phi: float
    theta: float
    zoom: float = 1.0


def _angle(text: Any, what: str, where: str) -> float:
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise InputError(f"{where}: {what} is not a number: {text!r}") from None
    if not math.isfinite(v):
        raise InputError(f"{where}: {what} must be a finite number of degrees, got {text}")
    return v


def check_view(v: View, where: str) -> View:
    """``v`` if its angles and zoom are valid, else :class:`InputError` naming ``where``."""
    if not (0.0 <= v.phi < 360.0):
        raise InputError(f"{where}: phi (azimuth) must be in 0..360 degrees (0 included, 360 "
                         f"not), got {v.phi}")
    if not (-90.0 <= v.theta <= 90.0):
        raise InputError(f"{where}: theta (elevation) must be in -90..90 degrees, got {v.theta}")
    if not (math.isfinite(v.zoom) and v.zoom > 0):
        raise InputError(f"{where}: zoom must be positive, got {v.zoom}")
    return v


def parse_elevations(text: Any) -> list[float]:
    """``"0,30,60"`` (or a sequence of numbers) to a list of elevations."""
    items = [t.strip() for t in text.split(",")] if isinstance(text, str) else list(text)
    if not items or any(t == "" for t in items):
        raise InputError(f"--elevations: need comma-separated degrees, e.g. 0,30,60, got "
                         f"{text!r}")
    return [_angle(t, "an elevation", "--elevations") for t in items]


def read_views_file(path: str) -> list[View]:
    """A CSV of ``phi,theta`` and optionally ``zoom`` per row (degrees; an
    optional header naming those columns), one view a row."""
    if not os.path.isfile(path):
        raise InputError(f"{path}: no such file" if not os.path.exists(path)
                         else f"{path}: not a file")
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a UTF-8 text file of phi,theta[,zoom] rows") from None
    except csv.Error as e:
        raise InputError(f"{path}: not a CSV file ({e})") from None
    views = []
    for n, row in enumerate(rows, 1):
        cells = [c.strip() for c in row]
        if not cells or cells == [""] or cells[0].startswith("#"):
            continue
        if n == 1 and [c.lower() for c in cells] in (["phi", "theta"], ["phi", "theta", "zoom"]):
            continue
        where = f"{path}: line {n}"
        if len(cells) not in (2, 3):
            raise InputError(f"{where}: need phi,theta or phi,theta,zoom, got {len(cells)} "
                             f"values ({','.join(row)!r})")
        phi = _angle(cells[0], "phi", where)
        theta = _angle(cells[1], "theta", where)
        zoom = 1.0 if len(cells) == 2 else _angle(cells[2], "zoom", where)
        views.append(check_view(View(phi, theta, zoom), where))
    if not views:
        raise InputError(f"{path}: no views (need rows of phi,theta[,zoom])")
    return views


def view_list(orbit: int | None = None, elevations: Any = None, views: Any = None,
              azimuth: float | None = None, elevation: float | None = None,
              zoom: float = 1.0) -> list[View]:
    """The views asked for, in order.

    Parameters
    ----------
    orbit : int, optional
        This many azimuths evenly spaced over 360 degrees, from ``azimuth``
        (default 0), at each of ``elevations``.
    elevations : str or sequence of float, optional
        The elevations (default: ``elevation``, else the default view's).
    views : str or sequence, optional
        A CSV file of ``phi,theta[,zoom]`` rows, or a sequence of
        ``(phi, theta[, zoom])``; exclusive with ``orbit``.
    azimuth, elevation, zoom
        The single view's, when neither ``orbit`` nor ``views`` is given.

    Returns
    -------
    list of View
        Elevation-major for an orbit (every azimuth at the first elevation,
        then at the next).
    """
    if orbit is not None and views is not None:
        raise InputError("--orbit and --views: give one of them")
    if views is not None and elevations is not None:
        raise InputError("--views and --elevations: the views file gives each view's theta")
    if views is not None:
        if isinstance(views, (str, os.PathLike)):
            out = read_views_file(os.fspath(views))
        else:
            out = []
            for i, v in enumerate(views):
                where = f"views[{i}]"
                if len(v) not in (2, 3):
                    raise InputError(f"{where}: need (phi, theta) or (phi, theta, zoom)")
                out.append(check_view(View(_angle(v[0], "phi", where),
                                           _angle(v[1], "theta", where),
                                           _angle(v[2], "zoom", where) if len(v) == 3
                                           else float(zoom)), where))
    else:
        if orbit is not None:
            try:
                n = int(orbit)
            except (TypeError, ValueError):
                raise InputError(f"--orbit: need a number of views, got {orbit!r}") from None
            if n != orbit or n < 1:
                raise InputError(f"--orbit: need at least one view, got {orbit}")
        else:
            n = 1
        thetas = (parse_elevations(elevations) if elevations is not None else
                  [DEFAULT_ELEVATION if elevation is None else float(elevation)])
        start = (0.0 if orbit is not None else DEFAULT_AZIMUTH) if azimuth is None \
            else _angle(azimuth, "--azimuth", "--azimuth")
        if n * len(thetas) > MAX_VIEWS:
            raise InputError(f"--orbit: {n * len(thetas):,} views; at most {MAX_VIEWS:,}")
        out = []
        for th in thetas:
            for i in range(n):
                phi = (start + 360.0 * i / n) % 360.0
                out.append(check_view(View(phi, th, float(zoom)),
                                      "--elevations" if elevations is not None
                                      else "--azimuth/--elevation"))
    if len(out) > MAX_VIEWS:
        raise InputError(f"--views: {len(out):,} views; at most {MAX_VIEWS:,}")
    seen: dict[View, int] = {}
    for i, v in enumerate(out):
        if v in seen:
            raise InputError(f"views {seen[v] + 1} and {i + 1} are the same view "
                             f"(phi {v.phi}, theta {v.theta}, zoom {v.zoom})")
        seen[v] = i
    return out


# --------------------------------------------------------------------------- the plan


@dataclass
class ViewsPlan:
    """Every view's render plan and where its keys start (picklable).

    Attributes
    ----------
    plans : list of RenderPlan
    offsets : numpy.ndarray, shape (n + 1,), uint64
        View ``v``'s tile ``t`` has the shuffle key ``offsets[v] + t``.
    reducers : int
        Reducer count used when the engine is not told one.
    layers : numpy.ndarray, shape (n,), int64
        The layer of the input each image draws (:func:`layered_chunks`): an
        isovalue's index, a time step's; :data:`ALL_LAYERS` draws every layer.
    key_per_tile : numpy.ndarray, shape (n,), int64, optional
        Keys a tile of each view spans: 1 for tile blocks (the default),
        ``T * T`` for fragment keys (a sample's tile-major index, as the
        volume renderer's faces and cells methods send).
    """

    plans: list[RenderPlan]
    offsets: np.ndarray
    reducers: int
    layers: np.ndarray
    key_per_tile: np.ndarray | None = None

    @staticmethod
    def of(plans: list[RenderPlan], reducers: int, layers: Sequence[int] | None = None,
           fragment_keys: bool = False) -> ViewsPlan:
        per = np.array([p.T * p.T if fragment_keys else 1 for p in plans], np.uint64)
        tiles = np.array([p.ntx * p.nty for p in plans], np.uint64) * per
        offsets = np.concatenate([[0], np.cumsum(tiles)]).astype(np.uint64)
        lay = np.full(len(plans), ALL_LAYERS, np.int64) if layers is None else \
            np.asarray(layers, np.int64)
        return ViewsPlan(plans, offsets, reducers, lay, per.astype(np.int64))

    def view_of(self, keys: np.ndarray) -> np.ndarray:
        """The view ``(n,)`` int64 of each key ``(n,)`` uint64."""
        return np.searchsorted(self.offsets, keys, side="right").astype(np.int64) - 1


def window_samples(plan: RenderPlan, memory: int) -> tuple[int, bool]:
    """``(samples, single)``: the dense window a :class:`FragmentMapper` of
    ``plan`` allocates with ``memory``, and whether it holds the whole image."""
    budget = plan.window_samples or max(plan.T * plan.T, memory // WINDOW_SHARE)
    wtx, wty = window_tiles(plan.ntx, plan.nty, budget // (plan.T * plan.T))
    return wtx * wty * plan.T * plan.T, wtx >= plan.ntx and wty >= plan.nty


def view_groups(plans: Sequence[RenderPlan], memory: int) -> list[list[int]]:
    """Consecutive views whose buffers together take at most ``memory /
    VIEWS_SHARE`` bytes: an opaque view its window (8 bytes a sample), a glass
    view its pending fragments (``memory / 32``). An opaque view whose image
    needs more than one window is a group alone (drawn window by window). One
    read of a map task's split per group."""
    limit = memory // VIEWS_SHARE
    groups: list[list[int]] = []
    used = limit + 1  # the first view starts a group
    for v, p in enumerate(plans):
        n, single = window_samples(p, memory)
        if p.opaque and not single:
            groups.append([v])
            used = limit + 1  # nothing joins a window-major view
            continue
        cost = 8 * n if p.opaque else memory // 32
        if used + cost <= limit:
            groups[-1].append(v)
            used += cost
        else:
            groups.append([v])
            used = cost
    return groups


# --------------------------------------------------------------------------- map


class _Progress:
    """A task context whose progress counts ``1 / passes`` of what is read
    (a split read once per group of views) and whose counters count the
    first pass only (the split's own facts, as its isosurface triangles)."""

    def __init__(self, ctx: TaskContext, passes: int):
        self.ctx, self.passes = ctx, max(1, passes)
        self._carry = 0
        self.first = True

    def __getattr__(self, name: str) -> Any:  # memory, output_dir, ...
        return getattr(self.ctx, name)

    def count(self, name: str, value: float) -> None:
        if self.first:
            self.ctx.count(name, value)

    def advance(self, nbytes: int) -> None:
        self._carry += int(nbytes)
        step = self._carry // self.passes
        if step:
            self._carry -= step * self.passes
            self.ctx.advance(step)


class _CountingReader:
    """A :class:`~mrviz.jobs.render.TriangleReader` that counts the bytes it
    reads (the window-major map reads units again)."""

    def __init__(self, reader: Any):
        self.reader = reader
        self.count, self.nbytes = reader.count, reader.nbytes
        self.read_bytes = 0

    def read(self, start: int, count: int):
        out = self.reader.read(start, count)
        self.read_bytes += len(out[0]) * self.nbytes // max(1, self.count)
        return out


@dataclass(frozen=True)
class LayerSplit:
    """A split of one layer of a layered input (a time step of several
    inputs): every triangle it holds belongs to layer ``layer``."""

    split: Any
    layer: int
    index: int

    @property
    def nbytes(self) -> int:
        return int(self.split.nbytes)


@dataclass
class LayerSource:
    """Several sources as one, layer ``k`` being ``sources[k]`` (time steps:
    one input each); its splits are :class:`LayerSplit`, numbered across."""

    sources: list[Any]

    @property
    def nbytes(self) -> int:
        return int(sum(int(getattr(s, "nbytes", 0) or 0) for s in self.sources))

    def splits(self, plan: PlanInfo) -> list[LayerSplit]:
        out: list[LayerSplit] = []
        for k, src in enumerate(self.sources):
            out += [LayerSplit(sp, k, len(out) + i) for i, sp in enumerate(src.splits(plan))]
        return out


def layered_chunks(split: Any, ctx: Any, chunk: int) -> Iterator[tuple]:
    """``(layer, tris, normals, scalars[, alpha])`` chunks of a split: a
    :class:`LayerSplit`'s layer; an isovalue's index for splits with
    ``layered_triangles`` (:class:`~mrviz.jobs.isosurface_render.IsoTriangleSplit`);
    else layer 0."""
    if isinstance(split, LayerSplit):
        for c in split_triangles(split.split, ctx, chunk):
            yield (split.layer, *c)
    elif hasattr(split, "layered_triangles"):
        yield from split.layered_triangles(ctx, chunk)
    else:
        for c in split_triangles(split, ctx, chunk):
            yield (0, *c)


def _shifted(batch: Batch, offset: int) -> Batch:
    if offset:
        batch.keys += np.uint64(offset)
    return batch


class ViewsMap:
    """``map(split, ctx)``: every view's tile blocks of the split (picklable)."""

    def __init__(self, vplan: ViewsPlan):
        self.vplan = vplan

    def __call__(self, split: Any, ctx: TaskContext) -> Iterator[Batch]:
        plans, offsets, layers = self.vplan.plans, self.vplan.offsets, self.vplan.layers
        groups = view_groups(plans, ctx.memory)
        inner = split
        if isinstance(split, LayerSplit):  # only the images of its layer
            inner = split.split
            groups = [g for g in ([v for v in gr if layers[v] in (split.layer, ALL_LAYERS)]
                                  for gr in groups) if g]
        progress = _Progress(ctx, len(groups))
        chunk = max(4096, ctx.memory // 16 // 48)
        nbytes = int(getattr(split, "nbytes", 0))
        reader = triangle_reader(inner)
        generated = skipped = triangles = culled = 0
        times = {"read": 0.0, "raster": 0.0, "emit": 0.0}
        for gi, group in enumerate(groups):
            progress.first = gi == 0
            mappers = [FragmentMapper(plans[v], ctx.memory) for v in group]
            if len(group) == 1 and reader is not None and mappers[0].window_major:
                counting = _CountingReader(reader)
                for b in mappers[0].draw_window_major(counting, progress,  # type: ignore
                                                      chunk):
                    yield _shifted(b, int(offsets[group[0]]))
                ctx.count("bytes_read", counting.read_bytes)
                if gi == 0:
                    triangles, skipped = mappers[0].triangles, mappers[0].skipped
            else:
                lay = [int(layers[v]) for v in group]
                for layer, *c in layered_chunks(split, progress, chunk):
                    if gi == 0:
                        triangles += len(c[0])
                    todo = [lv == layer or lv == ALL_LAYERS for lv in lay]
                    sg = None  # one spatial sort of the chunk for the views that cull with it
                    if c[2] is None and sum(t and m.occludes
                                            for t, m in zip(todo, mappers, strict=True)) >= 2:
                        sg = raster.SpatialGroups(c[0], c[1])
                    for m, v, t in zip(mappers, group, todo, strict=True):
                        if t:
                            for b in m.add(*c, groups=sg):
                                yield _shifted(b, int(offsets[v]))
                for m, v in zip(mappers, group, strict=True):
                    for b in m.finish():
                        yield _shifted(b, int(offsets[v]))
                ctx.count("bytes_read", nbytes)
                if gi == 0:  # the triangles skipped, once a layer (of the first group's)
                    firsts: dict[int, FragmentMapper] = {}
                    for m, lv in zip(mappers, lay, strict=True):
                        firsts.setdefault(lv, m)
                    skipped = (firsts[ALL_LAYERS].skipped if ALL_LAYERS in firsts
                               else sum(m.skipped for m in firsts.values()))
            for m in mappers:
                generated += m.generated
                culled += m.culled
                for k, t in m.times.items():
                    times[k] += t
        ctx.count("fragments_generated", generated)
        ctx.count("triangles_culled", culled)
        ctx.count("triangles", triangles)
        ctx.count("triangles_skipped", skipped)
        for k, t in times.items():
            ctx.count(f"map_{k}_s", t)


class ViewsCombine:
    """Merge the blocks of a tile a map task emitted more than once, view by
    view (:class:`~mrviz.jobs.render.CombineTileBlocks` of each view's plan)."""

    def __init__(self, vplan: ViewsPlan):
        self.vplan = vplan
        self.combines = [CombineTileBlocks(p) for p in vplan.plans]

    def __call__(self, batch: Batch) -> Batch:
        if len(batch) == 0:
            return batch
        views = self.vplan.view_of(batch.keys)
        cuts = np.concatenate([[0], np.flatnonzero(np.diff(views)) + 1, [len(views)]])
        out = []
        for a, b in zip(cuts[:-1], cuts[1:], strict=True):
            v = int(views[a])
            off = self.vplan.offsets[v]
            part = batch.take(slice(int(a), int(b)))
            part = Batch(part.keys - off, part.values)
            merged = self.combines[v](part)
            out.append(Batch(merged.keys + off, merged.values))
        return Batch.concat(out, TILE_BLOB)


# --------------------------------------------------------------------------- partition


@dataclass(frozen=True)
class ViewsPartitioner:
    """Keys to reducers: a view's tile rows (PNG) or blocks of tiles (DZI),
    numbered across the views (``units[v]`` + the unit in the view), dealt
    round-robin; a key is a view's tile, or a sample of it
    (``key_per_tile[v]`` keys a tile)."""

    num_partitions: int
    offsets: np.ndarray
    ntx: np.ndarray
    block: np.ndarray
    units: np.ndarray
    rows: bool
    key_per_tile: np.ndarray | None = None

    def __call__(self, keys: np.ndarray) -> np.ndarray:
        v = np.searchsorted(self.offsets, keys, side="right").astype(np.int64) - 1
        tid = (keys - self.offsets[v]).astype(np.int64)
        if self.key_per_tile is not None:
            tid //= self.key_per_tile[v]
        ntx = self.ntx[v]
        ty, tx = tid // ntx, tid % ntx
        if self.rows:
            unit = ty
        else:
            b = self.block[v]
            unit = (ty // b) * (-(-ntx // b)) + tx // b
        return (self.units[v] + unit) % self.num_partitions


class ViewsPartitionerFactory:
    """Builds the :class:`ViewsPartitioner` once the engine knows ``--reducers``."""

    def __init__(self, vplan: ViewsPlan):
        self.vplan = vplan

    def __call__(self, info: PlanInfo) -> ViewsPartitioner:
        plans = self.vplan.plans
        rows = plans[0].kind == "png"
        per = np.array([p.nty if rows else p.nblocks for p in plans], np.int64)
        units = np.concatenate([[0], np.cumsum(per)[:-1]]).astype(np.int64)
        n = max(1, min(int(info.reducers or self.vplan.reducers), int(per.sum())))
        return ViewsPartitioner(n, self.vplan.offsets,
                                np.array([p.ntx for p in plans], np.int64),
                                np.array([p.block for p in plans], np.int64), units, rows,
                                self.vplan.key_per_tile)


# --------------------------------------------------------------------------- reduce


def view_dir(root: str, v: int) -> str:
    """Where view ``v``'s reducers write its tiles or strips under ``root``."""
    return os.path.join(root, "views", str(v))


class ViewsReduce:
    """``reduce(chunks, ctx)``: composite and write every view's tiles."""

    def __init__(self, vplan: ViewsPlan):
        self.vplan = vplan

    def __call__(self, chunks: Iterator[Batch], ctx: TaskContext) -> Iterator[Batch]:
        import time

        vp = self.vplan
        writer: TileWriter | None = None
        cur = -1
        composite_s = encode_s = 0.0
        for key, words, offsets in tile_blocks(chunks, ctx):
            v = int(vp.view_of(np.array([key], np.uint64))[0])
            if v != cur:
                if writer is not None:
                    writer.close(ctx)
                cur = v
                writer = TileWriter(vp.plans[v], view_dir(ctx.output_dir, v))
            t0 = time.perf_counter()
            tile = resolve_blocks(vp.plans[v], int(key - int(vp.offsets[v])), words, offsets)
            t1 = time.perf_counter()
            writer.add(int(key - int(vp.offsets[v])), tile)  # type: ignore[union-attr]
            composite_s += t1 - t0
            encode_s += time.perf_counter() - t1
        t = time.perf_counter()
        if writer is not None:
            writer.close(ctx)
        ctx.count("reduce_composite_s", composite_s)
        ctx.count("reduce_encode_s", encode_s + time.perf_counter() - t)
        return iter(())


# --------------------------------------------------------------------------- publish


def image_name(i: int, kind: str) -> str:
    """View ``i``'s image inside the database (``image/000012.png``)."""
    return f"image/{i:06d}.{kind}"


class ViewsPublish:
    """``publish(tmp_dir, final, result)``: every view's image, then the
    Cinema database or the movie."""

    def __init__(self, vplan: ViewsPlan, table: dict[str, list], output: str,
                 fps: float = 24.0, meta: dict | None = None):
        self.vplan = vplan
        self.table = table
        self.output = output
        self.fps = fps
        self.meta = meta or {}

    def __call__(self, tmp_dir: str, final: str, result: Any) -> None:
        from mrviz.io.atomic import publish, write_marker
        from mrviz.io.cinema import write_database

        stage = os.path.join(tmp_dir, "cdb")
        os.makedirs(os.path.join(stage, "image"), exist_ok=True)
        files = []
        for v, p in enumerate(self.vplan.plans):
            name = image_name(v, p.kind)
            TilePublish(p)(view_dir(tmp_dir, v), os.path.join(stage, name), result)
            files.append(name)
        if final.lower().endswith(".mp4"):
            from mrviz.io.movie import write_movie

            write_movie(final, [os.path.join(stage, f) for f in files], self.fps)
            return
        if self.vplan.plans[0].kind == "dzi":
            for extra in ("index.html",):  # the single DZI viewer page publish_dzi wrote
                path = os.path.join(stage, "image", extra)
                if os.path.exists(path):
                    os.remove(path)
        write_database(stage, self.table, files, self.meta)
        write_marker(stage, "cdb")
        publish(stage, final)


# --------------------------------------------------------------------------- the job


def check_views_output(output: str, size: tuple[int, int], fps: float, dzi: bool,
                       options: dict) -> list[tuple[str, str]]:
    """The outputs of a many-view job (``[(output, kind)]``) after refusing
    what cannot be written; a movie gets a black background (no alpha)."""
    ext = os.path.splitext(str(output))[1].lower()
    if ext not in VIEW_OUTPUTS:
        raise InputError(f"{output}: many views need an output ending in .cdb (a Cinema "
                         "database) or .mp4 (a movie)")
    if ext == ".mp4":
        from mrviz.io.movie import check_movie

        if dzi:
            raise InputError(f"--dzi: {output} is a movie; Deep Zoom views need a .cdb")
        check_movie(size, fps)
        if options.get("background") is None:
            options["background"] = (0, 0, 0)  # H.264 has no alpha
    return [(str(output), "cdb" if ext == ".cdb" else "mp4")]


def views_table(views: Sequence[View], layer: tuple[str, list] | None = None) -> dict:
    """The parameter columns of the database: ``phi``, ``theta``, ``zoom``
    when it varies, and ``layer`` = ``(name, values)`` (the isovalues, the
    time steps) when given, one image per layer value and view, layer-major."""
    nl = len(layer[1]) if layer else 1
    table: dict[str, list] = {"phi": [v.phi for v in views] * nl,
                              "theta": [v.theta for v in views] * nl}
    if len({v.zoom for v in views}) > 1:
        table["zoom"] = [v.zoom for v in views] * nl
    if layer is not None:
        table[layer[0]] = [x for x in layer[1] for _ in views]
    return table


def assemble_views_job(source: Any, output: str, setup: Any, vps: list, layers: Sequence[int],
                       table: dict, outputs: list, *, fps: float = 24.0,
                       overwrite: bool = False, meta: dict | None = None,
                       job_name: str = "render") -> tuple[Job, ViewsPlan]:
    """The many-view job of ``vps`` (one :class:`~mrviz.jobs.render.ViewPlan`
    an image, ``layers[i]`` the layer image ``i`` draws) over ``source``;
    ``setup`` (a :class:`~mrviz.jobs.render.RenderSetup`) gives the workers,
    memory, reducers and image kind."""
    plans = [replace(vp.plan, shuffle="tiles") for vp in vps]
    est = sum(vp.fragments for vp in vps)
    nred = int(setup.reducers or max(setup.workers,
                                     math.ceil(est * 8.0 * 2.3 / max(1, setup.memory)), 1))
    vplan = ViewsPlan.of(plans, nred, layers)
    replay = (all(_replayable(s) for s in source.sources) if isinstance(source, LayerSource)
              else _replayable(source))
    repeats = not (setup.effect == "opaque" and replay)
    step = Step("render", ViewsMap(vplan), TILE_BLOB, ViewsPartitionerFactory(vplan),
                ViewsReduce(vplan), combine=ViewsCombine(vplan) if repeats else None,
                combine_sorted=True)
    meta = {"size": [setup.width, setup.height], "kind": setup.kind,
            "title": os.path.basename(os.path.normpath(str(output)))} | (meta or {})
    job = Job(job_name, source, [step], output=str(output),
              publish=ViewsPublish(vplan, table, str(output), fps, meta),
              output_kind=outputs[0][1], overwrite=overwrite)
    job.estimate = {  # type: ignore[attr-defined]
        "fragments": est, "triangles": setup.count, "sort_last_bytes": est * 8.0,
        "sort_first_bytes": sum(vp.sort_first_bytes for vp in vps), "shuffle_asked": "tiles",
        "map_output_bytes": est * 8.0}
    job.views_setup = setup  # type: ignore[attr-defined]
    return job, vplan


def plan_views(items: Sequence[tuple[Any, View]]) -> list:
    """:func:`~mrviz.jobs.render.plan_view` of each ``(setup, view)``, on
    threads (framing a view fits its camera to ~200 k sample points in numpy,
    ~0.1 s, which releases the GIL): the plans are those of the single
    renders, in order."""
    if len(items) < 4:
        return [plan_view(st, v.phi, v.theta, v.zoom) for st, v in items]
    from concurrent.futures import ThreadPoolExecutor

    threads = min(len(items), len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                  else (os.cpu_count() or 1))
    with ThreadPoolExecutor(max(1, threads)) as pool:
        return list(pool.map(lambda it: plan_view(it[0], it[1].phi, it[1].theta, it[1].zoom),
                             items))


def time_steps(inputs: Sequence[Any]) -> list[Any]:
    """The time steps of several inputs in the order given; a directory
    stands for its meshes and soups (``.ply``, ``.obj``, ``.stl``, ``.soup``)
    in name order."""
    out: list[Any] = []
    for inp in inputs:
        if isinstance(inp, (str, os.PathLike)) and os.path.isdir(inp):
            names = sorted(n for n in os.listdir(inp)
                           if n.lower().endswith((".ply", ".obj", ".stl", ".soup")))
            if not names:
                raise InputError(f"{os.fspath(inp)}: a directory of time steps needs .ply, "
                                 ".obj, .stl or .soup files; it has none")
            out += [os.path.join(os.fspath(inp), n) for n in names]
        else:
            out.append(inp)
    return out


def build_views_job(input: Any, output: str, views: list[View], *,
                    size: tuple[int, int] = (1024, 768), supersample: int = 1,
                    effect: str = "opaque", opacity: float = 0.3,
                    colormap: str | None = None, ortho: bool = False,
                    dzi: bool = False, fps: float = 24.0, overwrite: bool = False,
                    inputs: Any = None, **options: Any) -> tuple[Job, ViewsPlan, list]:
    """Validate and build the many-view render job (see :func:`mrviz.render`).

    ``input`` is one input, or a list of them: time steps, one image per
    step and view (step-major), each step framed as its own single render
    (give ``bounds=`` for one frame for all). ``inputs`` are the input files
    (for the output checks).

    Returns
    -------
    job : Job
    vplan : ViewsPlan
    view_plans : list of mrviz.jobs.render.ViewPlan
        Each image's plan and estimates (for the report).
    """
    outputs = check_views_output(output, size, fps, dzi, options)
    kind = "dzi" if dzi else "png"
    steps = time_steps(input) if isinstance(input, (list, tuple)) else [input]
    zoom = float(options.pop("zoom", 1.0))
    setups = [render_setup(inp, kind, size, supersample, effect, opacity, colormap, zoom, ortho,
                           outputs=outputs, output=output, inputs=inputs, overwrite=overwrite,
                           **options) for inp in steps]
    vps = plan_views([(st, v) for st in setups for v in views])
    layers = [k for k in range(len(steps)) for _ in views]
    several = isinstance(input, (list, tuple))
    table = views_table(views, ("time", list(range(len(steps)))) if several else None)
    source = LayerSource([st.inp.source for st in setups]) if several else setups[0].inp.source
    meta = {"time": [os.path.basename(os.fspath(s)) if isinstance(s, (str, os.PathLike))
                     else str(k) for k, s in enumerate(steps)]} if several else {}
    setup = setups[0]
    if several:
        setup = replace(setup, count=sum(st.count for st in setups))
    job, vplan = assemble_views_job(source, output, setup, vps, layers if several else None,
                                    table, outputs, fps=fps, overwrite=overwrite, meta=meta)
    return job, vplan, vps


def views_summary(job: Job, vplan: ViewsPlan, vps: list, result: Any,
                  groups: int | None = None) -> dict[str, Any]:
    """The ``views`` section of the job report (``groups``: the reads of
    each split, when not :func:`view_groups`')."""
    c = result.counters
    src = int(getattr(job.source, "nbytes", 0) or 0)
    p0 = vplan.plans[0]
    if groups is None:
        groups = len(view_groups(vplan.plans, job.views_setup.memory))  # type: ignore[attr-defined]
    return {
        "count": len(vplan.plans),
        "size": [p0.width, p0.height], "supersample": p0.ss, "kind": p0.kind,
        "groups": groups,
        "input_bytes": src,
        "bytes_read": int(c.get("bytes_read", 0)),
        "input_reads": (c.get("bytes_read", 0) / src) if src else None,
        "estimated_fragments": job.estimate.get("fragments"),  # type: ignore[attr-defined]
        "view": vps[0].view,
        "cameras": [p.camera for p in vplan.plans[:1]],
    }


def views_line(summary: dict[str, Any]) -> str:
    """One line on a many-view render: views, passes, how often the input was read."""
    reads = summary.get("input_reads")
    return (f"{summary['count']:,} images of {summary['size'][0]}x{summary['size'][1]} in one "
            f"job, {summary['groups']:,} group(s) of views, the input read "
            + (f"{reads:.2f} times" if reads is not None else "once a pass"))
