"""Mesh simplification by out-of-core quadric vertex clustering (OoCSx) as one
chained job of two MapReduce steps.

A regular grid is laid over the mesh's bounds; every occupied cell gets one
representative vertex, placed where the summed plane quadrics of the triangles
touching the cell are least (:func:`mrviz.kernels.quadrics.solve_vertices`), and
only triangles whose three corners fall in three different cells survive, as
triangles between representative vertices (Lindstrom 2000; Lindstrom & Silva
2001; paper section 4.3).

Keys are linear cell indices ``i + nx * (j + ny * k)`` (``uint64``); no grid
is ever allocated, so a 1024^3 grid costs only its occupied cells. Both steps
use a :class:`~mrviz.job.RangePartitioner` over the cell index space, so a
reducer owns a contiguous range of cells (z-slabs of the grid).

Step 1, ``cluster``
-------------------
*map* (one task per byte range of the triangle soup, read in 4 MiB chunks):
for every triangle with finite coordinates its area-weighted plane quadric and
the cells of its corners. One accumulator per task
(:class:`~mrviz.kernels.quadrics.CellAccumulator`, hash tables that grow up to
a quarter of the task's memory) sums the quadrics per cell (in float64) and
keeps the distinct triples; it emits when the task ends (or when full). Each
sum is then re-expressed about its cell's centre without the constant term,
which leaves 9 coefficients of the cell's own scale, shipped as float32 (``Q``
records: cell -> quadric; 37-byte records instead of 81 -- the rounding, ~1e-7
relative, moves vertices by ~1e-5 of a cell), and every triangle spanning
three distinct cells yields its cell triple, rotated so that its smallest cell
comes first (orientation kept) and kept once per set of cells
(``T`` records: smallest cell -> triple, its cells as raw bytes of the record).

*combine*: per spill of a map task, ``Q`` records of one cell are summed and
``T`` records of one cell set are deduplicated (first occurrence wins), so the
shuffle carries one quadric per occupied cell per task and one triple per
distinct output triangle per task.

Why not the paper's record (cell -> quadric + triangle indices, three per
triangle)? It cannot be combined and, with float64 quadrics, makes the
shuffle about nine times the input. Here the quadric and the connectivity
travel separately: quadrics shrink to the occupied cells and the triples to
the output triangles, each triple sent once (to its smallest cell) instead of
three times. The triangle-to-vertex join then happens by cell id: vertices are
identified by their cell, so an indexed output needs no coordinates inside the
triangles.

*reduce* (a range of cells): sum the quadrics of each cell and solve its
representative vertex (``V`` records: cell -> vertex); deduplicate the triples
across map tasks -- every copy of one cell set has the same smallest cell, so
all copies meet in one reducer -- keeping the orientation of the first
occurrence in input order (map-task order, then emission order; the same as
VTK's ``PreventDuplicateCells``), and emit them (``T``: smallest cell -> triple).

Step 2, ``assemble``
--------------------
*map*: ``V`` and ``T`` records pass; the second and third cells of the ``T``
records get a reference (``R``: cell -> nothing), one per cell and input
batch. *combine* keeps one ``R`` per cell. *reduce* (a range of cells): a
cell's vertex is output when a triangle references it (a ``T`` keyed by it or
an ``R``), so vertices of cells whose triangles all collapsed are dropped.
Each reducer writes its part into the job's temporary output directory: ``.v``
its vertices as PLY vertex records (in cell order), ``.cells`` their cells,
``.tri`` its triangles as cell triples.

Step 3, ``index`` (map-only)
----------------------------
One task per part: the part's cell triples become PLY face records (``.f``)
whose indices are global -- a vertex's index is its rank among all vertices,
which are in cell order across the parts (partitions are cell ranges).
*publish* (driver, once every task succeeded) writes the PLY header and joins
the vertex blocks, then the face blocks, in part order by kernel file copies
(``copy_file_range``); a soup output is streamed from the joined PLY. The
driver never holds the output mesh.

Memory: a map task holds one chunk and its accumulator (at most a quarter of
the task's memory); combine and reduce work on the engine's memory-bounded buffers and
sorted chunks; nothing grows with the input except the engine's spill files.

Output triangles never repeat a vertex (their cells are distinct), appear once
per set of three cells, and keep the input orientation. Triangles with a
non-finite coordinate are skipped and counted (``triangles_nonfinite``).

Compared with VTK's vtkQuadricClustering (AutoAdjustNumberOfDivisions off):
the same cells (same bounds, cell size and binning arithmetic) and the same
kept, deduplicated triangles -- up to 128^3; above that VTK's duplicate key
``min + N*mid + N*N*max`` (N cells) overflows 64 bits, so VTK drops a few
hundred distinct triangles as false duplicates (292 of 444,195 on a 1.36M
triangle bunny at 256^3). The other differences: the quadric weight (VTK's
``vtkTriangle::ComputeQuadric`` uses the unnormalised normal, i.e. weights a
plane by its area squared; here by its area), the constraint of the vertex
(VTK clamps the offset from the cell centre to the circumscribed sphere, which
may leave the cell; here the optimum inside the cell box) and the points (VTK
makes a point for every cell touched by a triangle, even if no output triangle
uses it; here only referenced ones). VTK also allocates its grid densely (88
bytes a cell), which fails at 1024^3.
"""

from __future__ import annotations

import glob
import math
import os
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass, replace
from functools import partial
from typing import Any

import numpy as np

from mrviz.errors import InputError
from mrviz.job import (
    Batch,
    Job,
    PlanInfo,
    RangePartitioner,
    Step,
    TaskContext,
    choose_reducers,
    map_only_step,
)

#: Records of step 1's map and combine: a quadric about the cell centre (Q, 9 float32:
#: A and b) or a cell triple (T, its 3 uint64 cells in the bytes of q[:6]).
CLUSTER_DTYPE = np.dtype([("q", "<f4", (9,)), ("kind", "u1")])
#: Records between step 1 and step 2: a vertex (V, xyz float64 bits) or a triple (T) or a
#: reference (R, nothing).
ASSEMBLE_DTYPE = np.dtype([("w", "<u8", (3,)), ("kind", "u1")])
KIND_Q, KIND_T, KIND_V, KIND_R = 0, 1, 2, 3

#: Step 2's output record: one per part, its vertex and face counts.
PART_DTYPE = np.dtype([("vertices", "<i8"), ("faces", "<i8")])

MAP_CHUNK_BYTES = 4 << 20
MAX_CELLS = 1 << 62


# --------------------------------------------------------------------------- the grid


@dataclass(frozen=True)
class ClusterGrid:
    """A regular grid of cells: ``origin`` + ``(i, j, k) * step``, ``dims`` cells.

    Attributes
    ----------
    origin, step : tuple of 3 float
        ClusterGrid corner and cell size (0 on an axis where the mesh is flat).
    dims : tuple of 3 int
    """

    origin: tuple[float, float, float]
    step: tuple[float, float, float]
    dims: tuple[int, int, int]

    @property
    def ncells(self) -> int:
        return int(self.dims[0]) * int(self.dims[1]) * int(self.dims[2])

    @property
    def diagonal(self) -> float:
        return float(np.linalg.norm(self.step))

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``origin, step, inv_step, dims, ref`` as the kernels take them."""
        origin = np.asarray(self.origin, np.float64)
        step = np.asarray(self.step, np.float64)
        safe = np.where(step > 0, step, 1.0)
        inv = np.where(step > 0, 1.0 / safe, 0.0)
        dims = np.asarray(self.dims, np.int64)
        ref = origin + 0.5 * step * dims  # quadrics are taken about the grid centre
        return origin, step, inv, dims, ref


def make_grid(bounds: np.ndarray, grid: int | Iterable[int] | None = None,
              cell: float | None = None) -> ClusterGrid:
    """The grid over ``bounds``: ``grid`` cells per axis, or cubic cells of size ``cell``.

    With ``grid``, the cells divide the bounds exactly (cell size
    ``(hi - lo) / n`` per axis, as vtkQuadricClustering with
    AutoAdjustNumberOfDivisions off). With ``cell``, cells are aligned to
    multiples of ``cell`` in world coordinates (the grid of two meshes with the
    same ``cell`` coincides), covering the bounds.

    Parameters
    ----------
    bounds : numpy.ndarray, shape (2, 3)
        Min and max corner.
    grid : int or sequence of 3 int
    cell : float

    Raises
    ------
    InputError
        Non-positive or too many cells, or both/neither of ``grid`` and ``cell``.
    """
    lo, hi = np.asarray(bounds, np.float64)
    if (grid is None) == (cell is None):
        raise InputError("give either a grid (cells per axis) or a cell size, not both")
    if grid is not None:
        dims = np.atleast_1d(np.asarray(grid))
        if dims.size == 1:
            dims = np.repeat(dims, 3)
        if dims.size != 3 or not np.all(np.equal(np.mod(dims, 1), 0)):
            raise InputError(f"--grid: need 1 or 3 whole numbers, got {grid!r}")
        dims = dims.astype(np.int64)
        if np.any(dims < 1):
            raise InputError(f"--grid: cells per axis must be at least 1, got {grid!r}")
        step = (hi - lo) / dims
        origin = lo
    else:
        size = float(cell)
        if not math.isfinite(size) or size <= 0:
            raise InputError(f"--cell: the cell size must be a positive number, got {cell!r}")
        # as vtkQuadricClustering's ComputeNumberOfDivisions with DivisionOrigin 0
        origin = np.floor(lo / size) * size
        n = np.ceil((hi - origin) / size)
        dims = np.maximum(n, 1).astype(np.int64)
        step = np.full(3, size)
    if np.any(dims > 1 << 21) or int(np.prod(dims.astype(object))) > MAX_CELLS:
        raise InputError(f"grid of {dims.tolist()} cells is too large (at most 2**62 cells)")
    return ClusterGrid(tuple(map(float, origin)), tuple(map(float, step)), tuple(map(int, dims)))


# --------------------------------------------------------------------------- step 1: cluster


def soup_chunks(split, ctx: TaskContext | None, chunk_bytes: int) -> Iterator[np.ndarray]:
    """The triangles of a soup byte range, ``(k, 9)`` float32 per chunk, read into
    one reused buffer (the kernels copy what they keep): no allocation and no
    fresh pages per chunk."""
    rec = split.dtype.itemsize
    per = max(1, chunk_bytes // rec)
    buf = np.empty(min(per, max(1, split.count)), split.dtype)
    with open(split.path, "rb", buffering=0) as f:
        f.seek(split.offset)
        for start in range(0, split.count, per):
            n = min(per, split.count - start)
            view = memoryview(buf[:n].view(np.uint8))
            got = 0
            while got < len(view):
                k = f.readinto(view[got:])
                if not k:
                    raise OSError(f"{split.path}: file is shorter than expected "
                                  "(truncated while reading)")
                got += k
            if ctx is not None:
                ctx.advance(n * rec)
            v = buf[:n]
            yield v.view(np.float32).reshape(n, 9) if rec == 36 else \
                np.ascontiguousarray(v["v"]).reshape(n, 9)


def _cluster_map(split, ctx: TaskContext, grid: ClusterGrid) -> Iterator[Batch]:
    """One accumulator for the whole task: it emits once at the end (or when
    its tables reach their share of the task's memory), so the shuffle gets one
    quadric per occupied cell and one triple per output triangle per task."""
    from mrviz.kernels.quadrics import CellAccumulator, localize_quadrics

    origin, step, inv, dims, ref = grid.arrays()

    def emit(cells, quads, triples) -> Batch:
        local = localize_quadrics(cells, quads, ref, origin, step, dims)
        return _cluster_batch(cells, local, triples)

    acc = CellAccumulator(ref, origin, inv, dims, ctx.memory)
    for tris in soup_chunks(split, ctx, MAP_CHUNK_BYTES):
        ctx.count("triangles_in", len(tris))
        for full in acc.add(tris):
            yield emit(*full)
    if acc.skipped:
        ctx.count("triangles_nonfinite", acc.skipped)
    yield emit(*acc.take())


def _cluster_batch(cells: np.ndarray, quads: np.ndarray, triples: np.ndarray,
                   sort: bool = False) -> Batch:
    """Q records for ``cells`` (cell-local quadrics, stored as float32) and T
    records for ``triples``; with ``sort`` (both inputs sorted by key)
    interleaved in key order, each key's Q record first."""
    m, k = len(cells), len(triples)
    tkeys = triples[:, 0]
    if sort:
        qpos = np.arange(m) + np.searchsorted(tkeys, cells, side="left")
        tpos = np.arange(k) + np.searchsorted(cells, tkeys, side="right")
    else:
        qpos, tpos = slice(0, m), slice(m, m + k)
    keys = np.empty(m + k, np.uint64)
    keys[qpos] = cells
    keys[tpos] = tkeys
    values = np.zeros(m + k, CLUSTER_DTYPE)
    values["q"][qpos] = quads
    # the cells go in as raw bytes (integer copies: no float ever holds them)
    bits = np.zeros((k, 9), np.uint32)
    bits[:, :6] = np.ascontiguousarray(triples).view(np.uint32)
    values["q"].view(np.uint32)[tpos] = bits
    values["kind"][tpos] = KIND_T
    return Batch(keys, values)


def _merge_cluster(batch: Batch) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sum the Q records per cell and deduplicate the T records of a key-sorted batch.

    Returns cells (m,), summed quadrics (m, 10), triples (k, 3) (sorted by cell set).
    """
    from mrviz.kernels.quadrics import merge_sorted_records

    # contiguous copies: a strided field view of 0 or 1 records is flagged
    # contiguous, which numba types as another layout and compiles again
    q = np.ascontiguousarray(batch.values["q"])
    cells = np.ascontiguousarray(q.view(np.uint32)[:, :6]).view(np.uint64)
    return merge_sorted_records(np.ascontiguousarray(batch.keys), q, cells,
                                batch.values["kind"] == KIND_T)


def _cluster_combine(batch: Batch) -> Batch:
    cells, sums, triples = _merge_cluster(batch)
    return _cluster_batch(cells, sums, triples, sort=True)


def _cluster_reduce(chunks: Iterator[Batch], ctx: TaskContext, grid: ClusterGrid
                    ) -> Iterator[Batch]:
    from mrviz.kernels.quadrics import solve_local_vertices

    origin, step, _, dims, _ = grid.arrays()
    for chunk in chunks:
        cells, sums, triples = _merge_cluster(chunk)
        verts = solve_local_vertices(cells, sums, origin, step, dims)
        m, k = len(cells), len(triples)
        values = np.zeros(m + k, ASSEMBLE_DTYPE)
        values["w"][:m] = verts.view(np.uint64)
        values["kind"][:m] = KIND_V
        values["w"][m:] = triples
        values["kind"][m:] = KIND_T
        ctx.count("cells_occupied", m)
        ctx.count("triangles_out", k)
        yield Batch(np.concatenate([cells, triples[:, 0]]), values)


def _range_partitioner(plan: PlanInfo, ncells: int, per_reducer_bytes: int | None = None
                       ) -> RangePartitioner:
    n = choose_reducers(plan, per_reducer_bytes)
    if not plan.reducers:  # whole rounds of reduce tasks: no worker idle in the last one
        n = -(-n // max(1, plan.workers)) * max(1, plan.workers)
    return RangePartitioner(max(1, min(n, ncells)), 0, ncells)


# --------------------------------------------------------------------------- step 2: assemble


def _assemble_map(split, ctx: TaskContext) -> Iterator[Batch]:
    for batch in split.batches():
        is_t = batch.values["kind"] == KIND_T
        tri = batch.values["w"][is_t]
        # one reference per cell and batch (a vertex is a corner of ~6 triangles):
        # the combine would drop the others, after sorting them
        cells = np.unique(tri[:, 1:])
        refs = np.zeros(len(cells), ASSEMBLE_DTYPE)
        refs["kind"] = KIND_R
        yield Batch(np.concatenate([batch.keys, cells]), np.concatenate([batch.values, refs]))


def _assemble_combine(batch: Batch) -> Batch:
    is_r = batch.values["kind"] == KIND_R
    if not is_r.any():
        return batch
    keep = ~is_r
    idx = np.flatnonzero(is_r)
    rk = batch.keys[idx]
    first = np.ones(len(idx), bool)
    first[1:] = rk[1:] != rk[:-1]  # keys are sorted: keep one R per cell
    keep[idx[first]] = True
    return batch.take(keep)


def _assemble_reduce(chunks: Iterator[Batch], ctx: TaskContext) -> Iterator[Batch]:
    """Write this cell range's part: ``.v`` its referenced vertices as PLY vertex
    records (cell order), ``.cells`` their cells, ``.tri`` its triangles as cell
    triples; yields one record (vertex and face counts) for step 3."""
    from mrviz.kernels.quadrics import referenced_mask

    base = os.path.join(ctx.output_dir, part_name(ctx.task))
    tmp = f".tmp-{ctx.attempt}-{os.getpid()}"
    nv = nf = 0
    names = (".v", ".cells", ".tri")
    files = [open(base + ext + tmp, "wb") for ext in names]
    try:
        fv, fc, ft = files
        for chunk in chunks:
            kind = chunk.values["kind"]
            is_v = kind == KIND_V
            used = referenced_mask(chunk.keys, is_v)
            chunk.values["w"][used].view(np.float64).astype("<f4").tofile(fv)
            chunk.keys[used].tofile(fc)
            faces = np.ascontiguousarray(chunk.values["w"][kind == KIND_T])
            faces.tofile(ft)
            k = int(used.sum())
            nv += k
            nf += len(faces)
            ctx.count("cells_unreferenced", int(is_v.sum()) - k)
    finally:
        for f in files:
            f.close()
    for ext in names:
        os.replace(base + ext + tmp, base + ext)
    ctx.count("vertices_out", nv)
    out = np.zeros(1, PART_DTYPE)
    out["vertices"], out["faces"] = nv, nf
    yield Batch(np.array([ctx.task], np.uint64), out)


def part_name(part: int) -> str:
    return f"part-{part:05d}"


def _index_map(split, ctx: TaskContext) -> Iterator[Batch]:
    """Step 3 (map-only), one task per part: the part's cell triples as PLY face
    records (``.f``), indices global: a vertex's index is its rank among all
    vertices, which are in cell order across the parts."""
    from mrviz.io.atomic import atomic_path
    from mrviz.io.meshes import PLY_FACE_DTYPE

    for _ in split.batches():  # the counts; the part is named by the split
        pass
    cells = np.concatenate([np.fromfile(p, np.uint64) for p in
                            sorted(glob.glob(os.path.join(ctx.output_dir, "part-*.cells")))]
                           or [np.empty(0, np.uint64)])
    base = os.path.join(ctx.output_dir, part_name(split.index))
    per = 1 << 20
    with atomic_path(base + ".f") as tmp, open(tmp, "wb") as out, \
            open(base + ".tri", "rb") as src:
        while True:
            tri = np.fromfile(src, np.uint64, 3 * per).reshape(-1, 3)
            if len(tri) == 0:
                break
            idx = np.searchsorted(cells, tri)
            if idx.max() >= len(cells) or np.any(cells[idx] != tri):
                raise RuntimeError("simplify: a triangle references a cell without a vertex")
            f = np.empty(len(tri), PLY_FACE_DTYPE)
            f["n"] = 3
            f["i"] = idx
            f.tofile(out)
    return iter(())


def _publish(tmp_dir: str, final: str, result: Any, soup: str | None = None) -> None:
    """Join the parts (vertex blocks, then face blocks, in part order) into the
    PLY, copied by the kernel; a soup is streamed from the joined PLY."""
    from mrviz.io.atomic import atomic_path
    from mrviz.io.meshes import PLY_FACE_DTYPE, PLY_HEADER_BYTES, copy_range, ply_header

    stems = sorted(p[:-2] for p in glob.glob(os.path.join(tmp_dir, "part-*.v")))
    nv = sum(os.path.getsize(s + ".v") for s in stems) // 12
    nf = sum(os.path.getsize(s + ".f") for s in stems) // PLY_FACE_DTYPE.itemsize
    is_ply = final.lower().endswith(".ply")
    ply = final if is_ply else os.path.join(tmp_dir, "joined.ply")
    with atomic_path(ply) as tmp:
        with open(tmp, "wb") as out:
            out.write(ply_header(nv, nf, False))
            for ext in (".v", ".f"):
                for s in stems:
                    copy_range(s + ext, out, 0, os.path.getsize(s + ext))
        for target in ([] if is_ply else [final]) + ([soup] if soup else []):
            _ply_to_soup(tmp, target, PLY_HEADER_BYTES, nv, nf)


def _ply_to_soup(ply: str, soup: str, offset: int, nv: int, nf: int,
                 chunk: int = 1 << 20) -> None:
    """Stream the triangles of a PLY written by :func:`_publish` into a soup."""
    from mrviz.io.meshes import PLY_FACE_DTYPE
    from mrviz.io.soup import SoupWriter

    verts = np.memmap(ply, np.float32, "r", offset, (nv, 3)) if nv else np.empty((0, 3))
    faces = np.memmap(ply, PLY_FACE_DTYPE, "r", offset + 12 * nv, (nf,)) if nf else \
        np.empty(0, PLY_FACE_DTYPE)
    with SoupWriter(soup) as w:
        for a in range(0, nf, chunk):
            w.write(verts[faces["i"][a:a + chunk]])
    del verts, faces


# --------------------------------------------------------------------------- the job

#: Without an explicit split size, aim at this many map tasks per worker (so that
#: the workers stay busy to the end), but never splits below MIN_SPLIT_BYTES.
SPLITS_PER_WORKER = 4
MIN_SPLIT_BYTES = 4 << 20


@dataclass
class BalancedSource:
    """A record file source whose default split size gives every worker several tasks.

    Parameters
    ----------
    source : mrviz.job.RecordFileSource
        With ``split_bytes`` set, its splits are used as they are.
    """

    source: Any

    @property
    def nbytes(self) -> int:
        return self.source.nbytes

    def splits(self, plan: PlanInfo) -> list:
        if self.source.split_bytes:
            return self.source.splits(plan)
        want = -(-self.source.nbytes // max(1, SPLITS_PER_WORKER * plan.workers))
        target = max(MIN_SPLIT_BYTES, min(plan.split_bytes, want))
        return self.source.splits(replace(plan, split_bytes=target))



def simplify_job(source, grid: ClusterGrid, output: str, soup: str | None = None) -> Job:
    """The two-step simplification job over a soup ``source``.

    Parameters
    ----------
    source : mrviz.job.Source
        Splits of triangle soup records (:data:`mrviz.io.soup.SOUP_DTYPE` or the
        scalar variant), e.g. :class:`BalancedSource`.
    grid : ClusterGrid
    output : str
        ``.ply`` for an indexed PLY, anything else for a triangle soup.
    soup : str, optional
        Also write the result as a triangle soup here.
    """
    n = grid.ncells
    cluster = Step(
        "cluster",
        map=partial(_cluster_map, grid=grid),
        value_dtype=CLUSTER_DTYPE,
        partitioner=partial(_range_partitioner, ncells=n),
        reduce=partial(_cluster_reduce, grid=grid),
        out_dtype=ASSEMBLE_DTYPE,
        combine=_cluster_combine,
    )
    assemble = Step(
        "assemble",
        map=_assemble_map,
        value_dtype=ASSEMBLE_DTYPE,
        partitioner=partial(_range_partitioner, ncells=n),
        reduce=_assemble_reduce,
        out_dtype=PART_DTYPE,
        combine=_assemble_combine,
    )
    index = map_only_step("index", _index_map, PART_DTYPE)
    return Job("simplify", source, [cluster, assemble, index], output=output,
               publish=partial(_publish, soup=soup))


def _prepare_input(path: str, tmp: str) -> tuple[str, Any]:
    """The soup to read (converting a mesh file into ``tmp``) and its info."""
    from mrviz.io.meshes import MESH_EXTENSIONS, mesh_to_soup
    from mrviz.io.soup import soup_info

    path = str(path)
    if not os.path.exists(path):
        raise InputError(f"{path}: no such file")
    if os.path.splitext(path)[1].lower() in MESH_EXTENSIONS:
        soup_path = os.path.join(tmp, "input.soup")
        mesh_to_soup(path, soup_path)
    else:
        soup_path = path
    return soup_path, soup_info(soup_path)


def simplify_outputs(output: str, soup: str | None) -> list[tuple[str, str]]:
    """The paths the job writes, with their kinds (for :func:`check_outputs`)."""
    from mrviz.io.soup import sidecar_path

    outs = [(output, "ply")] if str(output).lower().endswith(".ply") else [
        (output, "soup"), (sidecar_path(output), "soup-sidecar")]
    if soup:
        outs += [(soup, "soup"), (sidecar_path(soup), "soup-sidecar")]
    return outs


def build_simplify_job(input: str, output: str, grid: int | Iterable[int] | None,
                       cell: float | None, soup: str | None, split_bytes: int | None,
                       work: str) -> tuple[Job, ClusterGrid, Any]:
    """Read the input's header (converting a mesh file into ``work``), lay the
    grid and build the job.

    Returns
    -------
    job : Job
    grid : ClusterGrid
    info : mrviz.io.soup.SoupInfo
        Of the soup read (``count``, ``bounds``).
    """
    from mrviz.io.soup import soup_source

    soup_path, info = _prepare_input(input, work)
    if info.count == 0:
        raise InputError(f"{input}: the mesh has no triangles")
    if info.bounds is None:
        raise InputError(f"{input}: no triangle has finite coordinates")
    g = make_grid(info.bounds, grid, cell)
    job = simplify_job(BalancedSource(soup_source(soup_path, split_bytes)), g, output, soup)
    return job, g, info


def simplify_summary(input: str, g: ClusterGrid, info: Any, counters: dict[str, Any]
                     ) -> dict[str, Any]:
    """The ``simplify`` section of the job report."""
    return {
        "input": str(input),
        "grid": asdict(g),
        "cell_diagonal": g.diagonal,
        "input_triangles": int(info.count),
        "output_vertices": int(counters.get("vertices_out", 0)),
        "output_triangles": int(counters.get("triangles_out", 0)),
        "triangles_nonfinite": int(counters.get("triangles_nonfinite", 0)),
    }
