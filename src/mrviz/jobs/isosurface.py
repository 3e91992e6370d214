"""Isosurface extraction as one MapReduce step (paper sections 4.2 and 5.3).

* **splits**: slabs of whole slices of the volume's slowest axis, each owning a
  range of cell layers and reading one slice beyond it (the overlap slice;
  with normals one more on each side for the gradient). Slabs are sized for the
  task memory budget, at least one per worker. The slab count never changes
  the result: vertices carry the global id of their grid edge and are
  computed from the same two values in every slab, and triangles come out in
  global cell order.
* **map**: marching cubes for every isovalue in one pass over the slab
  (:mod:`mrviz.kernels.marching_cubes`), in pieces of cell layers so the
  output held at once stays within the budget; emits (isovalue index, slab)
  -> triangle records (grid-edge ids, corners, optional normals).
* **partition**: by isovalue and slab range (:class:`LevelSlabPartitioner`):
  with no more reducers than isovalues each reducer owns whole isovalues;
  with more, an isovalue's slabs are cut into contiguous ranges, one reducer
  each, so several reducers write one surface in parallel.
* **reduce**: receives its isovalues' triangles in slab order and writes one
  *part* per isovalue (:mod:`mrviz.jobs.isosurface_parts`): the triangle
  soup, streamed, and on request the part welded by grid-edge id into an
  indexed PLY, streamed too (only the vertices of the last few slices are
  held), with the ids of its vertices on its first and last slice.
* **publish** (driver): joins each isovalue's parts in slab order into
  ``iso_NNN.soup`` (+ sidecar) and ``iso_NNN.ply``, matching seam vertices
  by their global edge id so the PLY has no duplicates and the same bytes
  for any slab or reducer count (a single part is just renamed); writes
  empty surfaces for isovalues that produced no triangles, a summary
  ``isosurface.json``, and renames the whole directory into place.
"""

from __future__ import annotations

import json
import math
import numbers
import os
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from mrviz.errors import InputError
from mrviz.io.volume import Volume, open_volume
from mrviz.job import Batch, Job, PlanInfo, Step, TaskContext
from mrviz.kernels.marching_cubes import MAX_LEVELS, marching_cubes_chunks, record_dtype

SOUP_NAME = "iso_{:03d}.soup"
PLY_NAME = "iso_{:03d}.ply"
SUMMARY = "isosurface.json"


class IsosurfaceWarning(UserWarning):
    """An isovalue produced no surface (outside the data range, constant volume)."""


# --------------------------------------------------------------------------- levels


def parse_levels(levels: Any, where: str = "--levels") -> int | np.ndarray:
    """Levels as the user gave them: an int N (evenly spaced) or isovalues.

    Strings are accepted (from the command line): a single integer literal
    means a count, anything else must be numbers.

    Raises
    ------
    InputError
        Not numbers, non-finite, or a count outside ``1..MAX_LEVELS``.
    """
    if isinstance(levels, str):
        levels = levels.replace(",", " ").split()
    if isinstance(levels, (list, tuple)) and len(levels) == 1 and isinstance(levels[0], str):
        text = levels[0].strip()
        if text.isdigit():
            levels = int(text)
    if isinstance(levels, numbers.Integral) and not isinstance(levels, bool):
        n = int(levels)
        if not 1 <= n <= MAX_LEVELS:
            raise InputError(f"{where}: the number of levels must be 1..{MAX_LEVELS}, got {n}")
        return n
    if isinstance(levels, numbers.Real) and not isinstance(levels, bool):
        levels = [levels]
    if isinstance(levels, np.ndarray):
        levels = levels.ravel().tolist()
    if not isinstance(levels, Sequence) or len(levels) == 0:
        raise InputError(f"{where}: give isovalues or a count, got {levels!r}")
    out = []
    for v in levels:
        if isinstance(v, bool):
            raise InputError(f"{where}: not a number: {v!r}")
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise InputError(f"{where}: not a number: {v!r}") from None
        if not math.isfinite(f):
            raise InputError(f"{where}: isovalues must be finite, got {v!r}")
        out.append(f)
    if len(out) > MAX_LEVELS:
        raise InputError(f"{where}: at most {MAX_LEVELS} isovalues in one job, got {len(out)}")
    return np.asarray(out, np.float64)


def even_levels(n: int, data_range: tuple[float, float] | None,
                integer: bool = False) -> np.ndarray:
    """``n`` isovalues evenly spaced strictly inside the data range (the ends
    themselves would give empty surfaces): ``lo + (hi - lo) * i / (n + 1)``.

    For integer volumes (``integer``) each is moved to the nearest half-integer
    inside the range, so no voxel equals an isovalue (a voxel exactly at the
    isovalue puts vertices on grid points and makes zero-area triangles).
    """
    if data_range is None:
        return np.full(n, np.nan)
    lo, hi = data_range
    lv = lo + (hi - lo) * np.arange(1, n + 1) / (n + 1)
    if integer and hi - lo >= 1:
        lv = np.clip(np.floor(lv) + 0.5, lo + 0.5, hi - 0.5)
    return lv


# --------------------------------------------------------------------------- splits


@dataclass(frozen=True)
class SlabSplit:
    """Cell layers ``[c0, c1)`` of a volume (layer ``c`` lies between slices
    ``c`` and ``c + 1``), reading slices ``c0 - ghost .. c1 + ghost``."""

    index: int
    volume: Volume
    c0: int
    c1: int
    ghost: int = 0

    @property
    def z_range(self) -> tuple[int, int]:
        nz = self.volume.shape[0]
        return max(0, self.c0 - self.ghost), min(nz, self.c1 + 1 + self.ghost)

    @property
    def nbytes(self) -> int:
        a, b = self.z_range
        return (b - a) * self.volume.slice_bytes

    def read(self) -> tuple[np.ndarray, int]:
        """``(slab, z_offset)``: the slices this split reads."""
        a, b = self.z_range
        return self.volume.read_slab(a, b), a


@dataclass
class SlabSource:
    """Slabs of whole slices, sized from the task memory budget.

    Parameters
    ----------
    volume : Volume
    slabs : int, optional
        Force this many slabs (at most one per cell layer).
    ghost : int
        Extra slices read beyond each slab (1 for gradient normals).
    """

    volume: Volume
    slabs: int | None = None
    ghost: int = 0

    @property
    def nbytes(self) -> int:
        return self.volume.nbytes

    def count(self, plan: PlanInfo) -> int:
        layers = max(1, self.volume.shape[0] - 1)
        if self.slabs:
            return max(1, min(int(self.slabs), layers))
        v = self.volume
        # a slab in memory holds slices of the value dtype (scaled NIfTI: float32)
        mem_slice = v.shape[1] * v.shape[2] * max(v.itemsize, v.value_dtype.itemsize)
        target = max(mem_slice, plan.memory // 4)
        return max(1, min(layers, max(plan.workers, -(-v.shape[0] * mem_slice // target))))

    def splits(self, plan: PlanInfo) -> list[SlabSplit]:
        layers = max(0, self.volume.shape[0] - 1)
        n = self.count(plan)
        cuts = [round(i * layers / n) for i in range(n + 1)]
        return [SlabSplit(i, self.volume, cuts[i], cuts[i + 1], self.ghost) for i in range(n)]


# --------------------------------------------------------------------------- map


@dataclass(frozen=True)
class IsoParams:
    """What map, reduce and publish need (picklable).

    Attributes
    ----------
    levels : numpy.ndarray, shape (L,)
        Isovalues in the user's order (may repeat).
    unique : numpy.ndarray, shape (U,)
        Sorted distinct isovalues the kernel extracts.
    owners : tuple of tuple of int
        ``owners[u]`` = the user indices whose isovalue is ``unique[u]``.
    """

    levels: np.ndarray
    unique: np.ndarray
    owners: tuple[tuple[int, ...], ...]
    normals: bool = False
    ply: bool = False
    soup: bool = True
    ids: bool = False

    @property
    def value_dtype(self) -> np.dtype:
        return record_dtype(self.normals, self.ids)


def make_params(levels: np.ndarray, normals: bool = False, ply: bool = False,
                soup: bool = True, ids: bool | None = None) -> IsoParams:
    """Parameters of the map: records carry grid-edge ids only when something
    welds them (``ids`` defaults to ``ply``), so a soup-only job shuffles plain
    36-byte soup records."""
    levels = np.asarray(levels, np.float64)
    finite = levels[np.isfinite(levels)]
    unique = np.unique(finite)
    owners = tuple(tuple(int(i) for i in np.flatnonzero(levels == u)) for u in unique)
    return IsoParams(levels, unique, owners, bool(normals), bool(ply), bool(soup),
                     bool(ply if ids is None else ids))


def to_world(rec: np.ndarray, volume: Volume) -> np.ndarray:
    """Reorder a chunk's coordinates from array axes (2, 1, 0) to world ``x, y, z``
    (in place when possible), flipping the winding if that mirrors."""
    perm, odd = volume.world_permutation()
    if perm == [0, 1, 2] and not odd:
        return rec
    rec = rec.copy()
    n = len(rec)
    for name in ("p", "n"):
        if name in rec.dtype.names:
            v = rec[name].reshape(n, 3, 3)
            v[:] = v[:, :, perm]
            if odd:
                v[:] = v[:, [0, 2, 1], :]
    if odd and "e" in rec.dtype.names:
        e = rec["e"].reshape(n, 3, 2)
        e[:] = e[:, [0, 2, 1], :]
    return rec


def iso_chunks(split: SlabSplit, params: IsoParams, memory: int,
               ctx: TaskContext | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """``(unique level index, world-space records)`` of one slab, in cell order,
    computed in pieces of cell layers whose output stays within ``memory / 4``."""
    if len(params.unique) == 0 or split.c1 <= split.c0:
        if ctx is not None:
            ctx.advance(split.nbytes)
        return
    vol = split.volume
    slab, zoff = split.read()
    rec_bytes = params.value_dtype.itemsize
    budget = max(1 << 20, memory // 4)
    # start with a few layers (the output of a layer can be tens of times its
    # input), then size the pieces from the output seen so far
    piece = max(1, min(split.c1 - split.c0, (memory // 256) // max(1, vol.slice_bytes)))
    a, produced, done = split.c0, 0, 0
    sp, org = vol.array_spacing(), vol.array_origin()
    while a < split.c1:
        b = min(split.c1, a + piece)
        chunks = marching_cubes_chunks(
            slab, params.unique, cells=(a - zoff, b - zoff), z_offset=zoff,
            volume_nz=vol.shape[0], spacing=sp, origin=org, normals=params.normals,
            ids=params.ids, chunk=max(1024, budget // 8 // rec_bytes))
        for u, rec in chunks:
            produced += len(rec) * rec_bytes
            yield u, to_world(rec, vol)
        done += b - a
        if ctx is not None:
            ctx.advance(int(split.nbytes * (b - a) / (split.c1 - split.c0)))
        per_layer = produced / done
        piece = max(1, min(4 * piece, int(budget / per_layer) if per_layer else 4 * piece))
        a = b


#: Keys are ``level << SLAB_BITS | slab``: an isovalue and the slab it comes from.
SLAB_BITS = 32


def level_slab_key(level: int, slab: int) -> int:
    """The shuffle key of isovalue (user index) ``level`` from slab ``slab``."""
    return (int(level) << SLAB_BITS) | int(slab)


class IsoMap:
    """``map(split, ctx)``: (isovalue index, slab) -> triangle records (picklable)."""

    def __init__(self, params: IsoParams):
        self.params = params

    def __call__(self, split: SlabSplit, ctx: TaskContext) -> Iterator[Batch]:
        tris = 0
        for u, rec in iso_chunks(split, self.params, ctx.memory, ctx):
            tris += len(rec) * len(self.params.owners[u])
            for i in self.params.owners[u]:
                yield Batch(np.full(len(rec), level_slab_key(i, split.index), np.uint64), rec)
        ctx.count("triangles", tris)
        ctx.count("slab_layers", split.c1 - split.c0)


@dataclass(frozen=True)
class LevelSlabPartitioner:
    """Keys ``level << 32 | slab`` to reducers.

    With at most one reducer per isovalue, ``partition = level mod P`` (each
    reducer writes whole surfaces). With more reducers than isovalues, level
    ``l`` gets ``ranges[l]`` reducers, each owning a contiguous slab range
    ``slab * ranges[l] // slabs``; they write parts that publish joins.
    """

    num_partitions: int
    nlevels: int
    slabs: int
    ranges: tuple[int, ...] = ()

    def __call__(self, keys: np.ndarray) -> np.ndarray:
        level = (keys >> np.uint64(SLAB_BITS)).astype(np.int64)
        if not self.ranges:
            return level % self.num_partitions
        slab = (keys & np.uint64((1 << SLAB_BITS) - 1)).astype(np.int64)
        r = np.asarray(self.ranges, np.int64)
        start = np.concatenate([[0], np.cumsum(r)[:-1]])
        return start[level] + slab * r[level] // self.slabs


class IsoPartitioner:
    """Builds the :class:`LevelSlabPartitioner`: the user's reducer count, else
    one per isovalue and at least one per worker (capped at one per isovalue
    and slab)."""

    def __init__(self, nlevels: int, source: SlabSource):
        self.nlevels = nlevels
        self.source = source

    def __call__(self, plan: PlanInfo) -> LevelSlabPartitioner:
        slabs = self.source.count(plan)
        nl = max(1, self.nlevels)
        n = plan.reducers or max(nl, plan.workers)
        n = max(1, min(int(n), nl * slabs))
        if n <= nl:
            return LevelSlabPartitioner(n, nl, slabs)
        ranges = tuple(min(slabs, n // nl + (1 if i < n % nl else 0)) for i in range(nl))
        return LevelSlabPartitioner(sum(ranges), nl, slabs, ranges)


# --------------------------------------------------------------------------- reduce


class _PartWriter:
    """Writes one isovalue's part (one slab range): soup and welded PLY, streamed."""

    def __init__(self, params: IsoParams, ctx: TaskContext, level: int, slab: int,
                 shape: tuple[int, int, int]):
        from mrviz.io.soup import SoupWriter
        from mrviz.jobs.isosurface_parts import WeldedPartWriter, part_stem

        self.level = level
        stem = os.path.join(ctx.output_dir, part_stem(level, slab))
        self.soup = SoupWriter(stem + ".soup") if params.soup else None
        self.ply = WeldedPartWriter(stem + ".ply", params.normals, shape[1], shape[2],
                                    ctx.memory, ctx.scratch_dir) if params.ply else None

    def add(self, rec: np.ndarray) -> None:
        if self.soup is not None:
            self.soup.write(rec["p"].reshape(len(rec), 3, 3))
        if self.ply is not None:
            self.ply.add(rec)

    def close(self) -> None:
        if self.soup is not None:
            self.soup.close()
        if self.ply is not None:
            self.ply.close()

    def abort(self) -> None:
        if self.soup is not None:
            self.soup.abort()
        if self.ply is not None:
            self.ply.abort()


def write_level_ply(path: str, parts: list[np.ndarray], normals: bool) -> tuple[int, int]:
    """Weld triangle records (in memory) by grid-edge id and write an indexed PLY
    (for empty surfaces, and as the in-memory reference of the streamed weld).

    Returns
    -------
    (vertices, faces) : (int, int)
    """
    from mrviz.io.meshes import write_ply
    from mrviz.kernels.marching_cubes import record_edges, weld

    dt = record_dtype(normals, ids=True)
    rec = np.concatenate(parts) if parts else np.empty(0, dt)
    n = len(rec)
    verts, faces, vn = weld(record_edges(rec), rec["p"].reshape(n, 3, 3),
                            rec["n"].reshape(n, 3, 3) if normals else None)
    if normals and vn is None:
        vn = np.empty((0, 3), np.float32)
    write_ply(path, verts, faces, vn if normals else None)
    return len(verts), len(faces)


class IsoReduce:
    """``reduce(chunks, ctx)``: one part (soup, PLY) per isovalue of the
    partition, covering the partition's slabs of that isovalue."""

    def __init__(self, params: IsoParams, shape: tuple[int, int, int]):
        self.params = params
        self.shape = tuple(int(s) for s in shape)

    def __call__(self, chunks: Iterator[Batch], ctx: TaskContext) -> Iterator[Batch]:
        cur: _PartWriter | None = None
        sb = np.uint64(SLAB_BITS)
        try:
            for b in chunks:
                if len(b) == 0:
                    continue
                levels = b.keys >> sb
                cuts = np.flatnonzero(levels[1:] != levels[:-1]) + 1
                bounds = [0, *[int(c) for c in cuts], len(b)]
                for s, e in zip(bounds[:-1], bounds[1:], strict=True):
                    lv = int(levels[s])
                    if cur is None or cur.level != lv:
                        if cur is not None:
                            cur.close()
                        slab = int(b.keys[s] & np.uint64((1 << SLAB_BITS) - 1))
                        cur = _PartWriter(self.params, ctx, lv, slab, self.shape)
                    cur.add(b.values[s:e])
            if cur is not None:
                cur.close()
                cur = None
        except BaseException:
            if cur is not None:
                cur.abort()
            raise
        return iter(())


# --------------------------------------------------------------------------- publish


class IsoPublish:
    """``publish(tmp_dir, final, result)``: empty surfaces, summary, rename."""

    def __init__(self, params: IsoParams, volume: Volume, data_range=None):
        self.params, self.volume, self.data_range = params, volume, data_range

    def __call__(self, tmp_dir: str, final: str, result: Any) -> None:
        from mrviz.io.atomic import publish
        from mrviz.io.soup import SoupWriter, soup_info
        from mrviz.jobs.isosurface_parts import level_parts, merge_level

        os.makedirs(tmp_dir, exist_ok=True)
        p = self.params
        for lv, parts in level_parts(tmp_dir).items():
            merge_level(tmp_dir, lv, parts, SOUP_NAME.format(lv), PLY_NAME.format(lv),
                        p.soup, p.ply, p.normals)
        rows = []
        for i, level in enumerate(p.levels):
            soup = os.path.join(tmp_dir, SOUP_NAME.format(i))
            ply = os.path.join(tmp_dir, PLY_NAME.format(i))
            if p.soup and not os.path.exists(soup):
                SoupWriter(soup).close()
            if p.ply and not os.path.exists(ply):
                write_level_ply(ply, [], p.normals)
            count = soup_info(soup, scan=False).count if p.soup else None
            row = {"index": i, "isovalue": None if not np.isfinite(level) else float(level),
                   "soup": SOUP_NAME.format(i) if p.soup else None,
                   "ply": PLY_NAME.format(i) if p.ply else None, "triangles": count}
            rows.append(row)
        v = self.volume
        summary = {
            "format": "mrviz-isosurface", "version": 1, "volume": v.name,
            "shape": list(v.shape), "axes": v.axes, "dtype": v.dtype,
            "spacing": list(v.spacing), "origin": list(v.origin),
            "data_range": list(self.data_range) if self.data_range else None,
            "normals": p.normals, "levels": rows,
        }
        with open(os.path.join(tmp_dir, SUMMARY), "w") as f:
            json.dump(summary, f, indent=1)
        publish(tmp_dir, final)


# --------------------------------------------------------------------------- API


def build_isosurface_job(
    volume: Volume,
    levels: np.ndarray,
    output: str,
    *,
    ply: bool = False,
    normals: bool = False,
    soup: bool = True,
    slabs: int | None = None,
    data_range: tuple[float, float] | None = None,
) -> Job:
    """The isosurface :class:`~mrviz.job.Job` for resolved isovalues (see
    :func:`isosurface`)."""
    normals = bool(normals and ply)  # normals only go into the PLY
    params = make_params(levels, normals=normals, ply=ply, soup=soup)
    source = SlabSource(volume, slabs=slabs, ghost=1 if normals else 0)
    step = Step("isosurface", IsoMap(params), params.value_dtype,
                IsoPartitioner(len(params.levels), source), IsoReduce(params, volume.shape))
    return Job("isosurface", source, [step], output=str(output),
               publish=IsoPublish(params, volume, data_range))


def resolve_levels(levels: Any, volume: Volume) -> tuple[np.ndarray, tuple[float, float] | None]:
    """Isovalues from ``levels`` (a count or values) and the data range if computed."""
    lv = parse_levels(levels)
    if isinstance(lv, int):
        rng = volume.data_range()
        return even_levels(lv, rng, volume.value_dtype.kind in "iu"), rng
    return lv, None


def isosurface(
    volume: Any,
    levels: Any,
    output: str,
    ply: bool = False,
    normals: bool = False,
    engine: str = "local",
    workers: int | None = None,
    reducers: int | None = None,
    memory: int | None = None,
    spark_master: str | None = None,
    max_attempts: int = 4,
    progress: bool | None = False,
    *,
    slabs: int | None = None,
    spacing: tuple[float, float, float] | None = None,
    origin: tuple[float, float, float] | None = None,
    soup: bool = True,
    overwrite: bool = False,
):
    """Extract isosurfaces of a volume as a MapReduce job.

    Parameters
    ----------
    volume : str or Volume
        ``.nii``/``.nii.gz``, ``.npy``, or raw data with a ``.json`` sidecar
        (see :mod:`mrviz.io.volume`).
    levels : int or sequence of float
        A count ``N`` (evenly spaced strictly inside the data range) or the
        isovalues. An isovalue outside the data range (or any, on a constant
        volume) gives a warning and an empty surface.
    output : str
        Output directory: ``iso_NNN.soup`` (+ ``.json`` sidecar) per isovalue
        in the order given, ``iso_NNN.ply`` with ``ply``, ``isosurface.json``.
    ply : bool
        Also write each surface as an indexed binary PLY, welded at grid edges.
    normals : bool
        Per-vertex normals from the volume gradient in the PLY (pointing to
        lower values).
    engine, workers, reducers, memory, spark_master, max_attempts, progress
        As for :func:`mrviz.run`.
    slabs : int, optional
        Number of slabs (default: from the memory budget, at least one per
        worker); never changes the result.
    spacing, origin : (float, float, float), optional
        Override the volume's (world ``x, y, z``).
    soup : bool
        Write the triangle soups (default True).
    overwrite : bool
        Replace whatever is at ``output`` (by default only a previous
        isosurface output directory is replaced).

    Returns
    -------
    mrviz.engines.report.JobResult
        ``report["isosurface"]`` holds the summary written to ``isosurface.json``;
        ``counters["triangles"]`` the total.
    """
    from mrviz.engines import run
    from mrviz.io.atomic import check_outputs, input_files

    check_outputs([(str(output), "isosurface")], input_files(volume), overwrite)
    vol = volume if isinstance(volume, Volume) else open_volume(
        volume, spacing=spacing, origin=origin)
    lv, rng = resolve_levels(levels, vol)
    job = build_isosurface_job(vol, lv, output, ply=ply, normals=normals, soup=soup,
                               slabs=slabs, data_range=rng)
    job.overwrite = overwrite
    result = run(job, engine=engine, workers=workers, reducers=reducers, memory=memory,
                 spark_master=spark_master, max_attempts=max_attempts, progress=progress)
    with open(os.path.join(output, SUMMARY)) as f:
        summary = json.load(f)
    empty = [r for r in summary["levels"] if r["triangles"] == 0]
    if empty:
        rng = rng or vol.data_range()
        if summary["data_range"] is None and rng is not None:
            summary["data_range"] = list(rng)
        for r in empty:
            if rng is None:
                why = "the volume has no finite values"
            elif rng[0] == rng[1]:
                why = f"the volume is constant ({rng[0]:g})"
            elif r["isovalue"] is not None and not rng[0] < r["isovalue"] <= rng[1]:
                why = f"outside the data range [{rng[0]:g}, {rng[1]:g}]"
            else:
                why = "no cell crosses it"
            r["warning"] = why
            iso = "nan" if r["isovalue"] is None else f"{r['isovalue']:g}"
            warnings.warn(f"{vol.name}: isovalue {iso} gives an empty surface ({why})",
                          IsosurfaceWarning, stacklevel=2)
    result.report["isosurface"] = summary
    return result


# --------------------------------------------------------------------------- render chaining


@dataclass(frozen=True)
class IsoTriangleSplit:
    """A slab whose isosurface triangles feed another job's map directly
    (paper section 5.3: the isosurface map chained into the surface renderer).

    ``triangles(ctx, chunk)`` yields ``(tris, normals, scalars)`` like the render
    job's own splits; the per-vertex scalar is the isovalue, so a colormap gives
    every surface its own colour. With ``alphas`` (one byte per distinct
    isovalue) it yields ``(tris, normals, scalars, alpha)``: the surface's
    opacity for a render plan with ``fragment_alpha``.
    """

    slab: SlabSplit
    params: IsoParams
    alphas: tuple[int, ...] | None = None

    @property
    def index(self) -> int:
        return self.slab.index

    @property
    def nbytes(self) -> int:
        return self.slab.nbytes

    def triangles(self, ctx: TaskContext | None = None, chunk: int = 1 << 20):
        memory = ctx.memory if ctx is not None else 512 << 20
        n_tri = 0
        for u, rec in iso_chunks(self.slab, self.params, memory, ctx):
            n = len(rec)
            n_tri += n
            tris = np.ascontiguousarray(rec["p"]).reshape(n, 3, 3)
            nrm = np.ascontiguousarray(rec["n"]).reshape(n, 3, 3) if self.params.normals \
                else None
            sc = np.full((n, 3), self.params.unique[u], np.float32)
            if self.alphas is None:
                yield tris, nrm, sc
            else:
                yield tris, nrm, sc, self.alphas[u]
        if ctx is not None:
            ctx.count("isosurface_triangles", n_tri)


@dataclass
class IsoTriangleSource:
    """Slabs of a volume as :class:`IsoTriangleSplit` (a render job's source)."""

    slabs: SlabSource
    params: IsoParams
    alphas: tuple[int, ...] | None = None

    @property
    def nbytes(self) -> int:
        return self.slabs.nbytes

    def splits(self, plan: PlanInfo) -> list[IsoTriangleSplit]:
        return [IsoTriangleSplit(s, self.params, self.alphas) for s in self.slabs.splits(plan)]


def innermost_level(volume: Volume, unique: np.ndarray, inner: str = "auto") -> int:
    """Index (into the sorted distinct isovalues) of the innermost surface.

    ``"high"``: the highest isovalue (fields that rise inwards: densities,
    MRI, ``R - r``); ``"low"``: the lowest; ``"auto"``: decided from the
    values outside, taken as the median of the first and last slices (two
    slice reads): if it is below the isovalues' median the highest isovalue
    is innermost, else the lowest.
    """
    if inner not in ("auto", "high", "low"):
        raise InputError(f"--glass-outer: choose auto, high or low, got {inner!r}")
    if len(unique) <= 1 or inner == "high":
        return len(unique) - 1
    if inner == "low":
        return 0
    nz = volume.shape[0]
    ends = [volume.read_slab(z, z + 1) for z in sorted({0, nz - 1})]
    vals = np.concatenate([np.asarray(e, np.float64).ravel() for e in ends])
    vals = vals[np.isfinite(vals)]
    outside = float(np.median(vals)) if len(vals) else -np.inf
    return len(unique) - 1 if outside <= float(np.median(unique)) else 0


def volume_bounds(volume: Volume) -> np.ndarray:
    """World bounds ``(2, 3)`` of the grid points."""
    names = "xyz"
    n = [volume.shape[volume.axes.index(w)] for w in names]
    lo = np.asarray(volume.origin, np.float64)
    hi = lo + np.asarray(volume.spacing) * (np.asarray(n) - 1)
    return np.array([np.minimum(lo, hi), np.maximum(lo, hi)])


def render_isosurface(
    volume: Any,
    levels: Any,
    image: str,
    normals: bool = True,
    engine: str = "local",
    workers: int | None = None,
    reducers: int | None = None,
    memory: int | None = None,
    spark_master: str | None = None,
    max_attempts: int = 4,
    progress: bool | None = False,
    *,
    slabs: int | None = None,
    spacing: tuple[float, float, float] | None = None,
    origin: tuple[float, float, float] | None = None,
    glass_outer: bool | str = False,
    **view: Any,
):
    """Render isosurfaces straight from the volume, without writing them.

    The render job's map rasterises the triangles the isosurface map produces
    for its slab (one job: map = marching cubes + rasterise, combine and reduce
    = the render job's z-buffer or glass blending).

    Parameters
    ----------
    volume, levels, slabs, spacing, origin
        As for :func:`isosurface`.
    image : str
        ``OUT.png`` or ``OUT.dzi``.
    normals : bool
        Shade with the volume-gradient normals (default) instead of flat faces.
    engine, workers, reducers, memory, spark_master, max_attempts, progress
        As for :func:`mrviz.run`.
    glass_outer : bool or {"auto", "high", "low"}
        Every surface but the innermost is glass (opacity ``opacity``), the
        innermost opaque; implies ``effect="glass"`` unless
        ``"colormap-glass"`` is given. The innermost is the highest or lowest
        isovalue (``True`` = ``"auto"``, see :func:`innermost_level`).
    **view
        Options of :func:`mrviz.jobs.render.render` (``size``, ``effect``,
        ``opacity``, ``colormap``, ``azimuth``, ``elevation``, ``zoom``, ...).
        With several isovalues every surface gets its own colour from the
        colormap (``viridis`` unless given), low to high isovalue.

    Returns
    -------
    mrviz.engines.report.JobResult
    """
    from mrviz.engines import run
    from mrviz.jobs.render import build_render_job
    from mrviz.kernels import raster as R
    from mrviz.kernels.colormap import lut

    vol = volume if isinstance(volume, Volume) else open_volume(
        volume, spacing=spacing, origin=origin)
    lv, _ = resolve_levels(levels, vol)
    params = make_params(lv, normals=normals, soup=False, ids=False)
    view = dict(view)
    alphas = None
    if glass_outer:
        if view.get("effect") in (None, "opaque"):
            view["effect"] = "glass"
        opacity = float(view.get("opacity") or 0.3)
        if not 0.0 < opacity <= 1.0:
            raise InputError(f"--opacity: must be in (0, 1], got {opacity}")
        inner = innermost_level(vol, params.unique,
                                "auto" if glass_outer is True else str(glass_outer))
        glass = min(255, max(1, int(opacity * 255 + 0.5)))
        alphas = tuple(255 if u == inner else glass for u in range(len(params.unique)))
    source = IsoTriangleSource(SlabSource(vol, slabs=slabs, ghost=1 if normals else 0), params,
                               alphas)
    view.setdefault("bounds", volume_bounds(vol))
    several = len(params.unique) > 1
    cmap = view.get("colormap") or ("viridis" if several else None)
    from mrviz.io.atomic import input_files

    job, plan = build_render_job(source, image, workers=workers, reducers=reducers,
                                 memory=memory, inputs=input_files(volume), **view)
    plan.fragment_alpha = alphas is not None
    if cmap is not None and len(params.unique):
        # colour each surface by its isovalue (the render job cannot know the
        # scalar range of a source it has not read)
        sh = plan.shading
        lo, hi = float(params.unique[0]), float(params.unique[-1])
        if hi <= lo:
            hi = lo + 1.0
        plan.shading = R.Shading(sh.eye, sh.forward, ortho=sh.ortho, ambient=sh.ambient,
                                 base=sh.base, lut=lut(cmap), color_mode=R.COLOR_SCALAR,
                                 vmin=lo, vmax=hi)
    result = run(job, engine=engine, workers=workers, reducers=reducers, memory=memory,
                 split_bytes=view.get("split_bytes"), spark_master=spark_master,
                 max_attempts=max_attempts, progress=progress)
    result.report["isosurface"] = {"levels": [float(v) for v in params.levels],
                                   "volume": vol.name, "rendered": str(image)}
    return result
