"""Isosurface extraction as one map-only MapReduce step (paper sections 4.2 and 5.3).

* **splits**: a slab of whole slices of the volume's slowest axis and a group
  of isovalues (:class:`IsoSource`). A slab owns a range of cell layers and
  reads one slice beyond it (the overlap slice; with normals one more on each
  side for the gradient); slabs are sized for the task memory budget. When
  there are fewer slabs than workers, the isovalues are dealt out in groups
  first (a group's surfaces are written whole, nothing to join), then the
  slabs are cut finer. A group holds no more isovalues than the budget allows
  weld tables for. Neither count ever changes the result: vertices carry the
  global id of their grid edge and are computed from the same two values in
  every slab, and triangles come out in global cell order.
* **map** (map-only: a slab's triangles of an isovalue come from one task, so
  nothing is shuffled): marching cubes for every isovalue of the group in one
  pass over the slab (:mod:`mrviz.kernels.marching_cubes`), in pieces of cell
  layers so the output held at once stays within the budget, each isovalue's
  triangles written straight into its *part* (:mod:`mrviz.jobs.isosurface_parts`):
  welded by grid-edge id into PLY vertex and face blocks (the default) and/or
  the triangle soup.
* **publish** (driver): joins each isovalue's parts in slab order into
  ``iso_NNN.ply`` (and ``iso_NNN.soup`` + sidecar), matching seam vertices by
  their global edge id so the PLY has no duplicates and the same bytes for
  any slab count (a single part is completed in place), several isovalues at
  once; writes empty surfaces for isovalues that produced no triangles, a
  summary ``isosurface.json``, and renames the whole directory into place.
"""

from __future__ import annotations

import json
import math
import numbers
import os
import shutil
import time
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from mrviz.errors import InputError
from mrviz.io.volume import Volume, open_volume
from mrviz.job import Batch, Job, PlanInfo, TaskContext, map_only_step
from mrviz.kernels.marching_cubes import MAX_LEVELS, marching_cubes_chunks, record_dtype

SOUP_NAME = "iso_{:03d}.soup"
PLY_NAME = "iso_{:03d}.ply"
SUMMARY = "isosurface.json"


class IsosurfaceWarning(UserWarning):
    """An isovalue produced no surface (outside the data range, constant volume)."""


# --------------------------------------------------------------------------- levels


def parse_levels(levels: Any, where: str = "--levels") -> np.ndarray:
    """Isovalues as the user gave them: numbers (strings from the command line
    are parsed; ``"40"`` is the isovalue 40, never a count).

    Raises
    ------
    InputError
        Not numbers, non-finite, none, or more than ``MAX_LEVELS``.
    """
    if isinstance(levels, str):
        levels = levels.replace(",", " ").split()
    if isinstance(levels, numbers.Real) and not isinstance(levels, bool):
        levels = [levels]
    if isinstance(levels, np.ndarray):
        levels = levels.ravel().tolist()
    if not isinstance(levels, Sequence) or len(levels) == 0:
        raise InputError(f"{where}: give one or more isovalues, got {levels!r}")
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


def parse_count(count: Any, where: str = "--count") -> int:
    """The number of evenly spaced isovalues, ``1..MAX_LEVELS``."""
    if isinstance(count, bool) or not isinstance(count, (numbers.Integral, str)):
        raise InputError(f"{where}: give a whole number of isovalues, got {count!r}")
    try:
        n = int(count)
    except ValueError:
        raise InputError(f"{where}: give a whole number of isovalues, got {count!r}") from None
    if not 1 <= n <= MAX_LEVELS:
        raise InputError(f"{where}: the number of isovalues must be 1..{MAX_LEVELS}, got {n}")
    return n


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


#: Volumes up to this size have their value range read before the job (one
#: pass; the report and ``isosurface.json`` carry it); a larger one's is read
#: only to explain an empty surface.
RANGE_BYTES = 1 << 30


def resolve_levels(levels: Any, count: Any, volume: Volume
                   ) -> tuple[np.ndarray, tuple[float, float] | None]:
    """Isovalues from ``levels`` (values) or ``count`` (evenly spaced inside the
    data range), and the data range (read when ``count`` needs it or the
    volume is at most :data:`RANGE_BYTES`, else None)."""
    if (levels is None) == (count is None):
        raise InputError("give isovalues (--levels) or a number of isovalues (--count), "
                         "not both" if levels is not None else
                         "give isovalues (--levels) or a number of isovalues (--count)")
    if levels is not None:
        lv = parse_levels(levels)
        return lv, (volume.data_range() if volume.nbytes <= RANGE_BYTES else None)
    n = parse_count(count)
    rng = volume.data_range()
    return even_levels(n, rng, volume.value_dtype.kind in "iu"), rng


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
        return self.volume.view_slab(a, b), a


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

    def memory_count(self, plan: PlanInfo) -> int:
        """Slabs needed for the memory budget alone (or the forced count)."""
        layers = max(1, self.volume.shape[0] - 1)
        if self.slabs:
            return max(1, min(int(self.slabs), layers))
        v = self.volume
        # a slab in memory holds slices of the value dtype (scaled NIfTI: float32)
        mem_slice = v.shape[1] * v.shape[2] * max(v.itemsize, v.value_dtype.itemsize)
        target = max(mem_slice, plan.memory // 4)
        return max(1, min(layers, -(-v.shape[0] * mem_slice // target)))

    def count(self, plan: PlanInfo) -> int:
        """Slabs for the budget, and at least one per worker (unless forced)."""
        n = self.memory_count(plan)
        if self.slabs:
            return n
        return max(1, min(max(1, self.volume.shape[0] - 1), max(plan.workers, n)))

    def slab_splits(self, n: int) -> list[SlabSplit]:
        """``n`` slabs of (nearly) equal cell-layer counts."""
        layers = max(0, self.volume.shape[0] - 1)
        cuts = [round(i * layers / n) for i in range(n + 1)]
        return [SlabSplit(i, self.volume, cuts[i], cuts[i + 1], self.ghost) for i in range(n)]

    def splits(self, plan: PlanInfo) -> list[SlabSplit]:
        return self.slab_splits(self.count(plan))


@dataclass(frozen=True)
class IsoSplit:
    """One map task: a slab and the isovalues (indices into the sorted distinct
    isovalues) it extracts."""

    index: int
    slab: SlabSplit
    levels: tuple[int, ...]
    group: int = 0

    @property
    def nbytes(self) -> int:
        return self.slab.nbytes


@dataclass
class IsoSource:
    """Slabs times groups of isovalues (see the module doc).

    Parameters
    ----------
    slabs : SlabSource
    nlevels : int
        Distinct isovalues.
    level_bytes : int
        Memory a task holds per isovalue while writing (its weld table).
    """

    slabs: SlabSource
    nlevels: int
    level_bytes: int = 0

    @property
    def nbytes(self) -> int:
        return self.slabs.nbytes

    def layout(self, plan: PlanInfo) -> tuple[int, int]:
        """``(slabs, groups)``."""
        nl = max(1, self.nlevels)
        layers = max(1, self.slabs.volume.shape[0] - 1)
        n = self.slabs.memory_count(plan)
        per_group = nl
        if self.level_bytes:
            per_group = max(1, min(nl, (plan.memory // 4) // self.level_bytes))
        groups = -(-nl // per_group)
        if n * groups < plan.workers:
            # several tasks per worker even the load; groups first (no join)
            groups = max(groups, min(nl, -(-2 * plan.workers // n)))
            if not self.slabs.slabs:
                n = max(n, min(layers, -(-plan.workers // groups)))
        return n, groups

    def splits(self, plan: PlanInfo) -> list[IsoSplit]:
        n, groups = self.layout(plan)
        slabs = self.slabs.slab_splits(n)
        return [IsoSplit(g * n + s.index, s, tuple(range(g, self.nlevels, groups)), g)
                for g in range(groups) for s in slabs]


# --------------------------------------------------------------------------- map


@dataclass(frozen=True)
class IsoParams:
    """What map and publish need (picklable).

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
    ply: bool = True
    soup: bool = False
    ids: bool = True

    @property
    def value_dtype(self) -> np.dtype:
        return record_dtype(self.normals, self.ids)


def make_params(levels: np.ndarray, normals: bool = False, ply: bool = True,
                soup: bool = False, ids: bool | None = None) -> IsoParams:
    """Parameters of the map: records carry grid-edge ids only when something
    welds them (``ids`` defaults to ``ply``)."""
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
               ctx: TaskContext | None = None, levels: Sequence[int] | None = None
               ) -> Iterator[tuple[int, np.ndarray]]:
    """``(distinct level index, world-space records)`` of one slab, in cell
    order per level, computed in pieces of cell layers whose output stays
    within ``memory / 4``; ``levels`` (indices into ``params.unique``) limits
    the isovalues (default all)."""
    index = np.arange(len(params.unique)) if levels is None else np.asarray(levels, np.int64)
    if len(index) == 0 or split.c1 <= split.c0:
        if ctx is not None:
            ctx.advance(split.nbytes)
        return
    values = params.unique[index]
    vol = split.volume
    t = time.perf_counter()
    slab, zoff = split.read()
    if ctx is not None:
        ctx.count("read_time", time.perf_counter() - t)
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
            slab, values, cells=(a - zoff, b - zoff), z_offset=zoff,
            volume_nz=vol.shape[0], spacing=sp, origin=org, normals=params.normals,
            ids=params.ids, chunk=max(1024, budget // 8 // rec_bytes))
        for u, rec in chunks:
            produced += len(rec) * rec_bytes
            yield int(index[u]), to_world(rec, vol)
        done += b - a
        if ctx is not None:
            ctx.advance(int(split.nbytes * (b - a) / (split.c1 - split.c0)))
        per_layer = produced / done
        piece = max(1, min(4 * piece, int(budget / per_layer) if per_layer else 4 * piece))
        a = b


class IsoMap:
    """``map(split, ctx)`` of the map-only step: writes the split's part of each of
    its isovalues' surfaces into ``ctx.output_dir``; yields nothing (picklable)."""

    def __init__(self, params: IsoParams):
        self.params = params

    def __call__(self, split: IsoSplit, ctx: TaskContext) -> Iterator[Batch]:
        from mrviz.jobs.isosurface_parts import PartWriter, part_stem

        p, slab = self.params, split.slab
        ny, nx = slab.volume.shape[1:]
        writers: dict[int, PartWriter] = {}
        tris = 0
        try:
            for u, rec in iso_chunks(slab, p, ctx.memory, ctx, split.levels):
                w = writers.get(u)
                if w is None:  # a repeated isovalue is written once, copied at publish
                    stem = os.path.join(ctx.output_dir, part_stem(p.owners[u][0], slab.index))
                    w = writers[u] = PartWriter(stem, ply=p.ply, soup=p.soup, normals=p.normals,
                                                ny=ny, nx=nx, z_lo=slab.c0, z_hi=slab.c1)
                w.add(rec)
                tris += len(rec) * len(p.owners[u])
            for w in writers.values():
                w.close()
        except BaseException:
            for w in writers.values():
                w.abort()
            raise
        ctx.count("triangles", tris)
        if split.group == 0:
            ctx.count("slab_layers", slab.c1 - slab.c0)
        return iter(())


# --------------------------------------------------------------------------- publish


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


#: Threads joining isovalues at publish (the work is file copies and numpy
#: passes that release the GIL).
PUBLISH_THREADS = 4


class IsoPublish:
    """``publish(tmp_dir, final, result)``: join parts, empty surfaces, summary, rename."""

    def __init__(self, params: IsoParams, volume: Volume, data_range=None):
        self.params, self.volume, self.data_range = params, volume, data_range

    def __call__(self, tmp_dir: str, final: str, result: Any) -> None:
        from concurrent.futures import ThreadPoolExecutor

        from mrviz.io.atomic import publish
        from mrviz.io.soup import SoupWriter, sidecar_path
        from mrviz.jobs.isosurface_parts import join_level, level_parts

        os.makedirs(tmp_dir, exist_ok=True)
        p = self.params

        def paths(i: int) -> tuple[str | None, str | None]:
            return (os.path.join(tmp_dir, SOUP_NAME.format(i)) if p.soup else None,
                    os.path.join(tmp_dir, PLY_NAME.format(i)) if p.ply else None)

        parts = level_parts(tmp_dir)
        counts: dict[int, int] = {}
        threads = max(1, min(PUBLISH_THREADS, os.cpu_count() or 1, len(parts)))
        with ThreadPoolExecutor(threads) as pool:
            jobs = {lv: pool.submit(join_level, pp, *paths(lv), p.normals)
                    for lv, pp in parts.items()}
            for lv, fut in jobs.items():
                counts[lv] = fut.result()
        for owners in p.owners:  # repeated isovalues: copies of the first one's files
            for i in owners[1:]:
                for src, dst in zip(paths(owners[0]), paths(i), strict=True):
                    if src and os.path.exists(src):
                        shutil.copyfile(src, dst)
                        if src.endswith(".soup"):
                            shutil.copyfile(sidecar_path(src), sidecar_path(dst))
                counts[i] = counts.get(owners[0], 0)
        rows = []
        for i, level in enumerate(p.levels):
            soup, ply = paths(i)
            if soup and not os.path.exists(soup):
                SoupWriter(soup).close()
            if ply and not os.path.exists(ply):
                write_level_ply(ply, [], p.normals)
            rows.append({"index": i, "isovalue": None if not np.isfinite(level) else float(level),
                         "soup": SOUP_NAME.format(i) if p.soup else None,
                         "ply": PLY_NAME.format(i) if p.ply else None,
                         "triangles": int(counts.get(i, 0))})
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
    ply: bool = True,
    normals: bool = False,
    soup: bool = False,
    slabs: int | None = None,
    data_range: tuple[float, float] | None = None,
) -> Job:
    """The isosurface :class:`~mrviz.job.Job` for resolved isovalues (see
    :func:`isosurface`)."""
    from mrviz.jobs.isosurface_parts import weld_table_bytes

    normals = bool(normals and ply)  # normals only go into the PLY
    params = make_params(levels, normals=normals, ply=ply, soup=soup)
    slab_source = SlabSource(volume, slabs=slabs, ghost=1 if normals else 0)
    ny, nx = volume.shape[1:]
    source = IsoSource(slab_source, len(params.unique), weld_table_bytes(ny, nx) if ply else 0)
    step = map_only_step("isosurface", IsoMap(params), params.value_dtype)
    return Job("isosurface", source, [step], output=str(output),
               publish=IsoPublish(params, volume, data_range))


def prepare_isosurface(
    volume: Any,
    levels: Any,
    output: str | None,
    *,
    count: int | None = None,
    ply: bool = True,
    normals: bool = False,
    soup: bool = False,
    slabs: int | None = None,
    spacing: tuple[float, float, float] | None = None,
    origin: tuple[float, float, float] | None = None,
    axes: str | None = None,
    overwrite: bool = False,
) -> tuple[Job, Volume, tuple[float, float] | None]:
    """Check the outputs, open the volume, resolve the isovalues and build the job.

    Returns
    -------
    job : Job
    volume : Volume
    data_range : (float, float) or None
        The volume's finite range, when it had to be read to resolve ``count``.
    """
    from mrviz.io.atomic import check_outputs, input_files

    if output is None:
        raise InputError("isosurface: give an output directory")
    if not ply and not soup:
        raise InputError("isosurface: nothing to write (neither PLY nor soup)")
    check_outputs([(str(output), "isosurface")], input_files(volume), overwrite)
    vol = volume if isinstance(volume, Volume) else open_volume(
        volume, spacing=spacing, origin=origin, axes=axes)
    lv, rng = resolve_levels(levels, count, vol)
    job = build_isosurface_job(vol, lv, output, ply=ply, normals=normals, soup=soup,
                               slabs=slabs, data_range=rng)
    job.overwrite = overwrite
    return job, vol, rng


def isosurface_summary(output: str, vol: Volume, rng: tuple[float, float] | None,
                       stacklevel: int = 3) -> dict[str, Any]:
    """The written ``isosurface.json``, with a warning (also issued as an
    :class:`IsosurfaceWarning`) for every isovalue that gave an empty surface."""
    with open(os.path.join(output, SUMMARY)) as f:
        summary = json.load(f)
    rng = warn_empty_levels(summary["levels"], vol, rng, stacklevel=stacklevel + 1)
    if summary["data_range"] is None and rng is not None:
        summary["data_range"] = list(rng)
    return summary


def warn_empty_levels(rows: list[dict], vol: Volume, rng: tuple[float, float] | None,
                      stacklevel: int = 3) -> tuple[float, float] | None:
    """Issue an :class:`IsosurfaceWarning` (and set ``row["warning"]``) for
    every row ``{"isovalue", "triangles"}`` that gave no triangles, saying why
    (the data range is read for it when not given); returns the range."""
    empty = [r for r in rows if r["triangles"] == 0]
    if not empty:
        return rng
    rng = rng or vol.data_range()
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
                      IsosurfaceWarning, stacklevel=stacklevel)
    return rng
