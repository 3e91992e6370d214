"""Volume rendering as one MapReduce step (paper section 5.2, Figure 6).

Two methods, one optical model (emission-absorption through a piecewise-linear
transfer function, :mod:`mrviz.kernels.volume_integrate`):

``faces`` (tetrahedral meshes; grids with voxels as faces, the paper's way)
    **map** rasterises every cell face once (an interior face is shared by two
    cells) into fragments keyed by sample: eye depth, interpolated scalar and
    the cell behind the face. **reduce** sorts each sample's fragments by depth
    and integrates every stretch between two consecutive fragments that lies
    inside a cell, the scalar varying linearly along it; stretches outside the
    mesh add nothing; front to back with early termination.
``bricks`` (grids; sort-last)
    **map** ray-casts its own bricks of the volume (trilinear, samples at
    ``t = k * step`` along each ray, shared by all bricks) into partial RGBA
    images with the brick's entry distance, keyed by sample. **reduce**
    composites each sample's partials in depth order with "over".

Both share the surface renderer's camera framing, tile partitioner, tile
files, supersampling, PNG / DZI publishing (:mod:`mrviz.jobs.render`).
The same input gives the same bytes on every engine and for any number of
map or reduce tasks (splits are ranges of faces or groups of a fixed brick
decomposition; a sample's records reach the reducer in a fixed order).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from mrviz.blobs import blob_dtype, pack_blobs
from mrviz.camera import Camera, view_summary
from mrviz.errors import InputError
from mrviz.job import Batch, Job, ListSource, Step, TaskContext
from mrviz.jobs import image_tiles
from mrviz.jobs.render import (
    MAX_PIXELS,
    MAX_SUPERSAMPLE,
    PNG_MAX_PIXELS,
    RenderPlan,
    estimate_fragments,
    finish_pixels,
    parse_background,
)
from mrviz.kernels import (
    composite,
    preintegrate,
    raster,
    raycast,
    tet_composite,
    tet_faces,
    tf_presets,
    tileblock,
    transfer,
    volume_integrate,
)
from mrviz.kernels.sort import argsort_keys

METHODS = ("faces", "cells", "bricks", "rays")
#: Share of the task budget for one window of a leaf's fragments (cells method).
LEAF_WINDOW_SHARE = 0.25
#: Bytes a fragment costs while a leaf is composited (raster output, the copy
#: bucketed by sample, output records; generous).
LEAF_FRAGMENT_BYTES = 72
#: Cells method: at least this many map tasks per worker; a mesh of fewer
#: leaves deals each leaf's sample rows to several tasks in interleaved bands
#: of :data:`RAY_BAND` rows (sort-first inside a leaf: each sample's
#: fragments of a leaf are still all in one task).
LEAF_TASKS_PER_WORKER = 4
DEFAULT_BRICK = 32
FACE_CHUNK = 1 << 15
#: Side in voxels of the blocks whose scalar range decides empty-space skipping.
SKIP_CELL = 8
#: ``rays`` (image space) is chosen for volumes of at most this many task
#: budgets: every task may map the whole volume (shared page cache).
RAYS_MAX_BUDGETS = 2.0
#: Image-space map tasks per worker (tiles dealt round-robin: load balance).
RAY_TASKS_PER_WORKER = 2
#: Sample rows in one band of an image-space task.
RAY_BAND = 16
#: Voxel types the ray casters sample in place (anything else is read as float32).
NATIVE_DTYPES = tuple(np.dtype(t) for t in ("uint8", "int16", "uint16", "float32", "float64"))


# --------------------------------------------------------------------------- grids


@dataclass(frozen=True)
class GridVolume:
    """A structured volume to render: where its samples are and how they sit in the world.

    Kernel axes are array axes ``(2, 1, 0)`` named ``x, y, z``; sample
    ``[k, j, i]`` is at kernel position ``origin + spacing * (i, j, k)`` and
    world axis ``w`` is kernel axis ``perm[w]``.

    Attributes
    ----------
    shape : (n0, n1, n2)
    spacing, origin : (3,) kernel order
    perm : (3,) world axis -> kernel axis
    volume : mrviz.io.volume.Volume or None
    array : numpy.ndarray or None
        In-memory samples (when there is no file).
    """

    shape: tuple
    spacing: tuple
    origin: tuple
    perm: tuple
    volume: Any = None
    array: Any = None

    def read_planes(self, k0: int, k1: int) -> np.ndarray:
        """Sample planes ``k0 .. k1 - 1`` of axis 0 as float64, shape (k1 - k0, n1, n2)."""
        return np.asarray(self.read_raw(k0, k1), np.float64)

    def read_raw(self, k0: int, k1: int) -> np.ndarray:
        """Sample planes ``k0 .. k1 - 1`` in the volume's value dtype (scaled)."""
        if self.array is not None:
            return np.asarray(self.array[k0:k1])
        return self.volume.read_slab(k0, k1)

    def samples(self, populate: bool = False) -> tuple[np.ndarray, float, float]:
        """All samples as the ray casters read them: ``(data, a, b)``, values
        ``a * data + b``, ``data`` shape ``(n0, n1, n2)`` — a read-only memory
        map of the file when it can be one (shared through the page cache),
        else the samples in memory.

        ``populate``: map every page at once (one sequential pass in the
        kernel) rather than fault them in one by one as rays reach them, for
        tasks that read most of the volume.
        """
        import mmap

        if self.array is not None:
            a = np.ascontiguousarray(self.array)
            if a.dtype.newbyteorder("=") not in NATIVE_DTYPES or not a.dtype.isnative:
                a = a.astype(np.float32)
            return a, 1.0, 0.0
        v = self.volume
        if not np.dtype(v.dtype).isnative:
            return v.read_slab(0, v.shape[0]).astype(np.float32), 1.0, 0.0
        a, b = v.scale if v.scale is not None else (1.0, 0.0)
        start = v.offset // mmap.ALLOCATIONGRANULARITY * mmap.ALLOCATIONGRANULARITY
        flags = mmap.MAP_SHARED | (getattr(mmap, "MAP_POPULATE", 0) if populate else 0)
        with open(v.path, "rb") as f:
            mm = mmap.mmap(f.fileno(), v.offset - start + v.nbytes, flags=flags,
                           prot=mmap.PROT_READ, offset=start)
        data = np.frombuffer(mm, np.dtype(v.dtype), int(np.prod(v.shape)), v.offset - start)
        return data.reshape(v.shape), float(a), float(b)

    def scan_blocks(self, cell: int = 8) -> tuple[np.ndarray, np.ndarray, int]:
        """Range of the finite values of every block of ``cell`` voxels per
        side, in one pass (values scaled as :meth:`read_raw` gives them).

        Returns
        -------
        bmin, bmax : numpy.ndarray, shape (nbz, nby, nbx), float32
            ``bmin > bmax`` where a block has no finite sample.
        nonfinite : int
            NaN and infinite samples.
        """
        n0, n1, n2 = self.shape
        nb = [max(1, -(-(n - 1) // cell)) for n in (n0, n1, n2)]
        bmin = np.full(nb, np.inf, np.float32)
        bmax = np.full(nb, -np.inf, np.float32)
        bad = 0
        # layers of blocks, at least ~32 MB a read
        per = cell * max(1, (32 << 20) // max(1, cell * n1 * n2 * 4))
        for z in range(0, max(1, n0 - 1), per):
            z1 = min(n0, z + per + 1)
            planes = self.read_raw(z, z1)
            bad += preintegrate.block_minmax(planes, z, cell, bmin, bmax,
                                             z1 - z if z1 == n0 else z1 - z - 1)
        return bmin, bmax, bad

    @property
    def dtype(self) -> np.dtype:
        """Type of the samples as stored (before any scaling)."""
        return np.dtype(self.array.dtype if self.array is not None else self.volume.dtype)

    @property
    def axis_world(self) -> np.ndarray:
        """World axis of kernel axis c, shape (3,) int64."""
        out = np.empty(3, np.int64)
        for w, c in enumerate(self.perm):
            out[c] = w
        return out

    @property
    def odd(self) -> bool:
        p = list(self.perm)
        return bool(sum(1 for i in range(3) for j in range(i + 1, 3) if p[i] > p[j]) % 2)

    def world(self, kernel_pos: np.ndarray) -> np.ndarray:
        """Kernel positions ``(..., 3)`` to world."""
        return kernel_pos[..., list(self.perm)]

    def plane_points(self, k0: int, k1: int) -> np.ndarray:
        """World positions of sample planes ``k0 .. k1 - 1``, shape (m * n1 * n2, 3)."""
        n0, n1, n2 = self.shape
        k, j, i = np.meshgrid(np.arange(k0, k1), np.arange(n1), np.arange(n2), indexing="ij")
        kp = np.c_[i.ravel(), j.ravel(), k.ravel()] * np.asarray(self.spacing) \
            + np.asarray(self.origin)
        return np.ascontiguousarray(self.world(kp))

    @property
    def bounds(self) -> np.ndarray:
        n0, n1, n2 = self.shape
        lo = np.asarray(self.origin, np.float64)
        hi = lo + np.asarray(self.spacing) * np.array([n2 - 1, n1 - 1, n0 - 1])
        box = np.array([self.world(lo), self.world(hi)])
        return np.array([box.min(0), box.max(0)])


def open_grid(input: Any, spacing=None, origin=None, axes: str | None = None) -> GridVolume:
    """A :class:`GridVolume` from a volume path, a :class:`~mrviz.io.volume.Volume` or
    a 3-D array ``a[z, y, x]``."""
    from mrviz.io.volume import Volume, open_volume

    if isinstance(input, np.ndarray):
        if input.ndim != 3:
            raise InputError(f"volume_render: a volume array must be 3-D, got shape "
                             f"{list(input.shape)}")
        sp = tuple(float(v) for v in (spacing or (1.0, 1.0, 1.0)))
        org = tuple(float(v) for v in (origin or (0.0, 0.0, 0.0)))
        return GridVolume(tuple(input.shape), sp, org, (0, 1, 2), array=input)
    vol = input if isinstance(input, Volume) else open_volume(os.fspath(input), spacing=spacing,
                                                              origin=origin, axes=axes)
    perm, _ = vol.world_permutation()
    return GridVolume(tuple(vol.shape), vol.array_spacing(), vol.array_origin(), tuple(perm),
                volume=vol)


@dataclass
class GridShade:
    """A grid's transfer function as the ray casters take it.

    Attributes
    ----------
    xs, rgb, sigma : numpy.ndarray
        The resolved transfer function.
    table : mrviz.kernels.preintegrate.PreTable
    opaque : numpy.ndarray, shape (nbz, nby, nbx), uint8
        Blocks of :data:`SKIP_CELL` voxels that may emit or absorb.
    """

    xs: np.ndarray
    rgb: np.ndarray
    sigma: np.ndarray
    table: Any
    opaque: np.ndarray


def scan_samples(data: np.ndarray, a: float, b: float, cell: int = SKIP_CELL,
                 pool: ThreadPoolExecutor | None = None, threads: int = 1
                 ) -> tuple[np.ndarray, np.ndarray, int]:
    """Range of the finite values ``a * data + b`` of every block of ``cell``
    voxels per side (:func:`mrviz.kernels.preintegrate.block_minmax`), in
    layers of blocks shared by ``threads`` threads of ``pool``.

    Parameters
    ----------
    data : numpy.ndarray, shape (n0, n1, n2), any real dtype (a memory map is fine)

    Returns
    -------
    bmin, bmax : numpy.ndarray, shape (nbz, nby, nbx), float32
        ``bmin > bmax`` where a block has no finite sample.
    nonfinite : int
    """
    n0, n1, n2 = data.shape
    nb = [max(1, -(-(n - 1) // cell)) for n in (n0, n1, n2)]
    parts = max(1, min(nb[0], 4 * threads if pool is not None else 1))
    cuts = np.linspace(0, nb[0], parts + 1).round().astype(np.int64)

    def one(c: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, int]:
        c0, c1 = c
        k0, k1 = c0 * cell, min(c1 * cell, n0 - 1)
        lo = np.full(nb, np.inf, np.float32)
        hi = np.full(nb, -np.inf, np.float32)
        bad = preintegrate.block_minmax(data[k0:k1 + 1], k0, cell, lo, hi,
                                        k1 - k0 + 1 if k1 == n0 - 1 else k1 - k0)
        return lo, hi, bad

    chunks = [(int(c0), int(c1)) for c0, c1 in zip(cuts[:-1], cuts[1:], strict=True) if c1 > c0]
    res = list(pool.map(one, chunks)) if pool is not None else [one(c) for c in chunks]
    bmin = np.minimum.reduce([r[0] for r in res])
    bmax = np.maximum.reduce([r[1] for r in res])
    if (a, b) != (1.0, 0.0):
        empty = bmin > bmax
        lo, hi = a * bmin.astype(np.float64) + b, a * bmax.astype(np.float64) + b
        bmin, bmax = np.minimum(lo, hi).astype(np.float32), np.maximum(lo, hi).astype(np.float32)
        bmin[empty], bmax[empty] = np.inf, -np.inf
    return bmin, bmax, int(sum(r[2] for r in res))


def shade_grid(name: str, tf: Any, diag: float, step: float, bmin: np.ndarray,
               bmax: np.ndarray) -> GridShade:
    """Resolve ``tf`` over the grid's data range (the blocks' finite values),
    tabulate it for ``step`` and flag the blocks that may emit or absorb.

    Raises
    ------
    InputError
        No finite sample at all, or a transfer function with no opacity
        anywhere in the data's range (the image would be empty).
    """
    has = bmin <= bmax
    if not has.any():
        raise InputError(f"{name}: the volume has no finite sample (all NaN or infinite)")
    rng = (float(bmin[has].min()), float(bmax[has].max()))
    res = tf.resolve(rng, diag)
    if preintegrate.max_sigma(res.xs, res.rgb, res.sigma, rng[0], rng[1]) <= 0.0:
        raise InputError(f"{name}: the transfer function has no opacity over the data's range "
                         f"{rng[0]:g} .. {rng[1]:g} (the image would be empty)")
    table = preintegrate.build_table(res.xs, res.rgb, res.sigma, float(step))
    opaque = preintegrate.opaque_cells(bmin, bmax, res.xs, res.rgb, res.sigma)
    return GridShade(res.xs, res.rgb, res.sigma, table, opaque)


# --------------------------------------------------------------------------- plan and splits


@dataclass
class VolumePlan:
    """What map, reduce and publish need (picklable).

    Attributes
    ----------
    render : mrviz.jobs.render.RenderPlan
        Image, tiles, supersampling, output kind, background.
    method : str
    xs, rgb, sigma : numpy.ndarray
        The resolved transfer function.
    cam : numpy.ndarray, shape (17,)
        ``eye, s, u, f, ortho, tan_v, aspect, ortho_height, near``.
    step : float
        Grids: sampling step in world units.
    tmin : float
        Early-termination transmittance.
    table : mrviz.kernels.preintegrate.PreTable or None
        Grids (bricks, rays): the pre-integration table for ``step``.
    exact : bool
        Integrate every ray segment exactly (the oracle) instead of the table.
    opaque : numpy.ndarray or None, shape (nbz, nby, nbx), uint8
        Grids: blocks of ``SKIP_CELL`` voxels that may emit or absorb.
    tf : mrviz.kernels.transfer.TransferFunction or None
        Grids cast in image space (``rays``): the transfer function, resolved
        in the map task once its scan of the volume knows the data range
        (``xs``, ``rgb``, ``sigma``, ``table`` and ``opaque`` are then None
        here: the driver never reads the volume).
    diag : float
        Bounding-box diagonal (resolves opacity per diagonal).
    name : str
        The input, for messages.
    threads : int
        Image-space grids: threads of the map task (one process, one
        mapping of the volume).
    """

    render: RenderPlan
    method: str
    xs: np.ndarray
    rgb: np.ndarray
    sigma: np.ndarray
    cam: np.ndarray
    step: float = 0.0
    tmin: float = volume_integrate.TMIN
    table: Any = None
    exact: bool = False
    opaque: Any = None
    tf: Any = None
    diag: float = 0.0
    name: str = ""
    threads: int = 1

    def cast_args(self, shade: GridShade | None = None) -> tuple:
        """The transfer-function arguments the ray casters take, in order
        (``shade``: the task's own, for image-space grids)."""
        sh = shade or GridShade(self.xs, self.rgb, self.sigma, self.table, self.opaque)
        t = sh.table
        nbz, nby, nbx = sh.opaque.shape
        return (self.step, t.table.reshape(-1), t.table.shape[0], t.lo, t.inv_h, t.nearest,
                self.exact, sh.xs, sh.rgb, sh.sigma, self.tmin, sh.opaque.reshape(-1), nbx, nby,
                nbz, SKIP_CELL)

    @property
    def value_dtype(self) -> np.dtype:
        return {"faces": tet_faces.FACE_FRAG_DTYPE,
                "cells": tet_composite.MIXED_DTYPE}.get(self.method, PARTIAL_BLOB)

    @property
    def camera(self) -> Camera:
        return Camera.from_dict(self.render.camera)


@dataclass
class FaceSplit:
    """A range of mesh faces (with the whole point set, shared by all splits)."""

    index: int
    points: np.ndarray
    scalar: np.ndarray
    faces: np.ndarray
    cells: np.ndarray

    @property
    def nbytes(self) -> int:
        return int(self.faces.nbytes + self.cells.nbytes)


@dataclass
class LeafSplit:
    """Leaves of a ``.tets`` mesh (:mod:`mrviz.io.tets`), read by byte range in the task."""

    index: int
    tets: Any
    leaves: list
    memory: int = 512 << 20
    #: Only the sample rows ``y`` with ``(y // RAY_BAND) % period == phase``.
    period: int = 1
    phase: int = 0

    @property
    def nbytes(self) -> int:
        return int(sum(self.tets.leaves[i].faces * 20 + self.tets.leaves[i].points * 32
                       for i in self.leaves))


@dataclass
class RaySplit:
    """Sample rectangles ``(x0, x1, y0, y1)`` whose rays a map task casts
    through the whole grid."""

    index: int
    grid: GridVolume
    rects: np.ndarray
    share: int = 0

    @property
    def nbytes(self) -> int:
        return int(self.share)


@dataclass
class LayerSplit:
    """Voxel layers ``k0 <= k < k1`` of a grid (``k1 <= n0 - 1``)."""

    index: int
    grid: GridVolume
    k0: int
    k1: int
    brick: int = DEFAULT_BRICK

    @property
    def nbytes(self) -> int:
        n0, n1, n2 = self.grid.shape
        return int((self.k1 - self.k0 + 1) * n1 * n2 * 4)


# --------------------------------------------------------------------------- map


def _frag_batches(plan: VolumePlan, points, scalar, faces, cells, ctx: TaskContext
                  ) -> Iterator[Batch]:
    rp = plan.render
    cam = plan.cam
    win = np.array([0, 0, rp.W, rp.H], np.int64)
    mvp = np.asarray(rp.mvp, np.float64)
    for s in range(0, len(faces), FACE_CHUNK):
        f = faces[s:s + FACE_CHUNK]
        k, d, sc, ce, edge = tet_faces.raster_faces(
            points, scalar, f, cells[s:s + FACE_CHUNK], mvp, cam[0:3], cam[9:12],
            bool(cam[12]), rp.W, rp.H, win, rp.T, rp.ntx, 4 * len(f))
        ctx.count("faces", len(f))
        ctx.count("faces_edge_on", int(edge))
        ctx.count("fragments_generated", len(k))
        if len(k):
            v = np.empty(len(k), tet_faces.FACE_FRAG_DTYPE)
            v["depth"], v["scalar"], v["cell"] = d, sc, ce
            yield Batch(k, v)


#: Words of one partial-image layer in a tile block: premultiplied RGBA and the
#: depth where the partial starts along the ray (float32 each).
PARTIAL_WORDS = 5
PARTIAL_BLOB = blob_dtype()


def partial_blocks(rp: RenderPlan, keys: np.ndarray, depth: np.ndarray | None,
                   rgba: np.ndarray) -> Batch:
    """Partial images (sample keys, start depths, premultiplied RGBA) as one
    sparse tile block per tile (:mod:`mrviz.kernels.tileblock`), keyed by tile."""
    keys, order = argsort_keys(keys)
    layers = np.empty((len(keys), PARTIAL_WORDS), np.float32)
    layers[:, :4] = rgba[order]
    layers[:, 4] = 0.0 if depth is None else depth[order]
    S = np.uint64(rp.T * rp.T)
    tiles, words, offsets = tileblock.encode_layers((keys // S).astype(np.int64),
                                             (keys % S).astype(np.int64),
                                             layers.view(np.uint32), int(S))
    return pack_blobs(tiles.astype(np.uint64), words.view(np.uint8), offsets * 4, PARTIAL_BLOB)


class _NoPool:
    """``ThreadPoolExecutor``'s ``map`` in the calling thread (one thread)."""

    def __enter__(self) -> _NoPool:
        return self

    def __exit__(self, *exc: Any) -> None:
        return None

    def map(self, fn, items):
        return [fn(i) for i in items]


#: Counters of what a split holds (not of the work per image): a many-view
#: map task counts them for its first image only.
SPLIT_FACTS = frozenset({"faces", "cells", "degenerate_cells", "voxels", "bricks",
                         "bricks_empty", "blocks", "blocks_transparent", "table_nodes",
                         "table_nearest", "nonfinite_samples", "data_min", "data_max",
                         "scan_seconds"})


class _LaterImage:
    """The task context of a many-view map task's second and later images:
    the split's facts (:data:`SPLIT_FACTS`) are counted by the first."""

    def __init__(self, ctx: TaskContext):
        self.ctx = ctx

    def __getattr__(self, name: str) -> Any:
        return getattr(self.ctx, name)

    def count(self, name: str, value: float) -> None:
        if name not in SPLIT_FACTS:
            self.ctx.count(name, value)


def _read(ctx: TaskContext, nbytes: int) -> None:
    """Input bytes read (progress, and ``bytes_read``: once whatever the images)."""
    ctx.advance(nbytes)
    ctx.count("bytes_read", nbytes)


def _shifted(batch: Batch, offset: int) -> Batch:
    """``batch`` with ``offset`` added to its keys (image ``i``'s key space)."""
    return batch if not offset else Batch(batch.keys + np.uint64(offset), batch.values)


class VolumeMap:
    """``map(split, ctx)`` of the volume render step (picklable).

    Parameters
    ----------
    plan : VolumePlan or list of VolumePlan
        One plan an image: a many-view job reads each split once and draws
        it into every image (:mod:`mrviz.jobs.volume_views`).
    offsets : sequence of int, optional
        Image ``i``'s keys are its plan's keys plus ``offsets[i]`` (default 0).
    """

    def __init__(self, plan: VolumePlan | list[VolumePlan], offsets: Any = None):
        self.plans = [plan] if isinstance(plan, VolumePlan) else list(plan)
        self.offsets = [0] * len(self.plans) if offsets is None else [int(o) for o in offsets]
        self.plan = self.plans[0]

    def _images(self, ctx: TaskContext) -> Iterator[tuple[VolumePlan, int, Any]]:
        """``(plan, key offset, context)`` of every image."""
        later = _LaterImage(ctx)
        for i, (p, off) in enumerate(zip(self.plans, self.offsets, strict=True)):
            yield p, off, ctx if i == 0 else later

    def __call__(self, split: Any, ctx: TaskContext) -> Iterator[Batch]:
        if isinstance(split, FaceSplit):
            _read(ctx, split.nbytes)
            for p, off, c in self._images(ctx):
                for b in _frag_batches(p, split.points, split.scalar, split.faces,
                                       split.cells, c):
                    yield _shifted(b, off)
        elif isinstance(split, RaySplit):
            yield from self._rays(split, ctx)
        elif isinstance(split, LeafSplit):
            yield from self._leaves(split, ctx)
        elif self.plan.method == "faces":
            yield from self._voxel_faces(split, ctx)
        else:
            yield from self._bricks(split, ctx)

    def _leaves(self, split: LeafSplit, ctx: TaskContext) -> Iterator[Batch]:
        """Each leaf alone: its faces rasterised; ``faces`` sends the fragments,
        ``cells`` composites them here (:func:`mrviz.kernels.tet_composite.composite_leaf`)."""
        tf = split.tets
        boxes = tf.boxes
        b = tf.bounds
        eps = 1e-6 * float(np.linalg.norm(b[1] - b[0]) + 1.0)
        for li in split.leaves:
            pts, sca = tf.leaf_points(li)
            faces, cells, degenerate = tf.leaf_faces(li)
            _read(ctx, pts.nbytes + sca.nbytes + 20 * len(faces))
            ob = None
            for p, off, c in self._images(ctx):
                rp = p.render
                mvp = np.asarray(rp.mvp, np.float64)
                cam = p.cam
                if split.phase == 0:  # a leaf's cells counted once, whatever its tasks
                    c.count("cells", tf.leaves[li].cells)
                    c.count("degenerate_cells", degenerate)
                if p.method == "faces":
                    for fb in _frag_batches(p, pts, sca, faces, cells, c):
                        yield _shifted(fb, off)
                    continue
                if ob is None:
                    ob = tet_composite.overlap_boxes(boxes, li, eps)
                if split.phase == 0:
                    c.count("faces", len(faces))
                for win in _leaf_windows(p, pts, faces, boxes[li],
                                         split.memory * split.period):
                    c.count("leaf_windows", 1)
                    k, d, sc, ce, edge = tet_faces.raster_faces(
                        pts, sca, faces, cells, mvp, cam[0:3], cam[9:12], bool(cam[12]), rp.W,
                        rp.H, win, -1, rp.ntx, 4 * len(faces) // split.period, RAY_BAND,
                        split.period, split.phase)
                    c.count("fragments_generated", len(k))
                    if not len(k):
                        continue
                    starts, d, sc, ce = tet_composite.bucket_by_sample(
                        k, d, sc, ce, int((win[2] - win[0]) * (win[3] - win[1])))
                    del k
                    keys, od, oc, ov, passed = tet_composite.composite_leaf(
                        starts, d, sc, ce, win, rp.T, rp.ntx, rp.W, rp.H, cam, ob, eps,
                        p.xs, p.rgb, p.sigma, p.tmin)
                    vals = np.empty(len(keys), tet_composite.MIXED_DTYPE)
                    vals["depth"], vals["cell"], vals["v"] = od, oc, ov
                    c.count("fragments_passed", passed)
                    c.count("partials", len(keys) - passed)
                    if len(keys):
                        yield _shifted(Batch(keys, vals), off)

    def _rays(self, split: RaySplit, ctx: TaskContext) -> Iterator[Batch]:
        """Scan the volume, resolve the transfer function over its range, and
        cast the split's rays: ``plan.threads`` threads over interleaved
        bands, one mapping of the volume (the kernels release the GIL). A
        many-view task maps and scans the volume once, resolves each
        transfer function once and casts every image from that mapping."""
        p = self.plan
        g = split.grid
        t_start = time.perf_counter()
        data, a, b = g.samples(populate=True)
        threads = max(1, int(p.threads))
        scan = None
        shades: dict[int, GridShade] = {}
        with ThreadPoolExecutor(threads) if threads > 1 else _NoPool() as pool:
            for p, off, c in self._images(ctx):
                rp = p.render
                if p.tf is not None:  # resolved here, not in the driver
                    if scan is None:
                        scan = scan_samples(data, a, b, SKIP_CELL, pool, threads)
                        ctx.count("nonfinite_samples", scan[2])
                        rng = _block_range(scan[0], scan[1])  # for the report (one task)
                        ctx.count("data_min", rng[0] if rng else math.nan)
                        ctx.count("data_max", rng[1] if rng else math.nan)
                    shade = shades.get(id(p.tf))
                    if shade is None:
                        shade = shades[id(p.tf)] = shade_grid(p.name, p.tf, p.diag, p.step,
                                                              scan[0], scan[1])
                else:
                    shade = GridShade(p.xs, p.rgb, p.sigma, p.table, p.opaque)
                t_cast = time.perf_counter()
                c.count("scan_seconds", t_cast - t_start)
                c.count("blocks", shade.opaque.size)
                c.count("blocks_transparent", int((shade.opaque == 0).sum()))
                c.count("table_nodes", shade.table.table.shape[0])
                c.count("table_nearest", int(shade.table.nearest))
                n0, n1, n2 = data.shape
                args = (data.reshape(-1), n2, n1, n0, a, b, p.cam, g.axis_world,
                        1.0 / np.asarray(g.spacing, np.float64), np.asarray(g.origin, np.float64))
                rest = (rp.T, rp.ntx, rp.W, rp.H, *p.cast_args(shade))

                def cast(rects: np.ndarray, args: tuple = args, rest: tuple = rest) -> tuple:
                    return raycast.cast_rays(*args, rects, *rest)

                parts = [np.ascontiguousarray(split.rects[i::threads]) for i in range(threads)]
                out = list(pool.map(cast, parts))
                c.count("cast_seconds", time.perf_counter() - t_cast)
                r = split.rects
                c.count("rays", int(((r[:, 1] - r[:, 0]) * (r[:, 3] - r[:, 2])).sum()))
                c.count("ray_samples", sum(o[2] for o in out))
                keys = np.concatenate([o[0] for o in out])
                c.count("partials", len(keys))
                if len(keys):
                    yield _shifted(partial_blocks(rp, keys, None,
                                                  np.concatenate([o[1] for o in out])), off)
                del out, keys
        _read(ctx, split.nbytes)

    def _voxel_faces(self, split: LayerSplit, ctx: TaskContext) -> Iterator[Batch]:
        g = split.grid
        n0, n1, n2 = g.shape
        positive = np.full(3, not g.odd)
        for k in range(split.k0, split.k1):
            vals = g.read_planes(k, k + 2)
            _read(ctx, vals.size * 4)
            pts = g.plane_points(k, k + 2)
            faces, cells = tet_faces.voxel_faces(n2, n1, n0, k, k + 1, k, positive)
            scalar = np.ascontiguousarray(vals.ravel())
            for p, off, c in self._images(ctx):
                c.count("voxels", (n1 - 1) * (n2 - 1))
                for b in _frag_batches(p, pts, scalar, faces, cells, c):
                    yield _shifted(b, off)

    def _bricks(self, split: LayerSplit, ctx: TaskContext) -> Iterator[Batch]:
        """Ray-cast the split's bricks, a layer of bricks at a time; a
        many-view task casts each layer into every image before the next (the
        layer read once, from the page cache for the later images)."""
        g = split.grid
        n0, n1, n2 = g.shape
        B = split.brick
        axis_world = g.axis_world
        inv_sp = 1.0 / np.asarray(g.spacing, np.float64)
        org = np.asarray(g.origin, np.float64)
        top = np.array([n2 - 1, n1 - 1, n0 - 1], np.float64)
        data, a, b = g.samples()
        C = SKIP_CELL
        cams = [p.camera for p in self.plans]
        for kb in range(split.k0, split.k1, B):
            ke = min(kb + B, split.k1)
            read: set[tuple[int, int]] = set()
            for i, (p, off, c) in enumerate(self._images(ctx)):
                rp = p.render
                cast_args = p.cast_args()
                layer: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
                for jb in range(0, n1 - 1, B):
                    je = min(jb + B, n1 - 1)
                    for ib in range(0, n2 - 1, B):
                        ie = min(ib + B, n2 - 1)
                        c.count("bricks", 1)
                        if not p.opaque[kb // C:-(-ke // C), jb // C:-(-je // C),
                                        ib // C:-(-ie // C)].any():
                            c.count("bricks_empty", 1)  # never read
                            continue
                        box_lo = np.array([ib, jb, kb], np.float64)
                        box_hi = np.array([ie, je, ke], np.float64)
                        rect = _screen_rect(cams[i], g, box_lo, box_hi, rp)
                        if rect[0] >= rect[1] or rect[2] >= rect[3]:
                            continue
                        # the brick's own samples, by byte range (a memory map's pages)
                        sub = np.ascontiguousarray(data[kb:ke + 1, jb:je + 1, ib:ie + 1])
                        if (jb, ib) not in read:
                            read.add((jb, ib))
                            _read(ctx, sub.nbytes)
                        keys, dep, rgba, taken = raycast.cast_brick(
                            sub.reshape(-1), sub.shape[2], sub.shape[1], sub.shape[0], box_lo,
                            a, b, box_lo, box_hi, top, p.cam, axis_world, inv_sp, org, rect,
                            rp.W, rp.H, rp.T, rp.ntx, *cast_args)
                        c.count("rays", int((rect[1] - rect[0]) * (rect[3] - rect[2])))
                        c.count("ray_samples", taken)
                        c.count("partials", len(keys))
                        if len(keys):
                            layer.append((keys, dep, rgba))
                if layer:  # one block per tile for the brick layer
                    yield _shifted(partial_blocks(rp, np.concatenate([k for k, _, _ in layer]),
                                                  np.concatenate([d for _, d, _ in layer]),
                                                  np.concatenate([r for _, _, r in layer])),
                                   off)


def _leaf_windows(p: VolumePlan, pts: np.ndarray, faces: np.ndarray, box: np.ndarray,
                  memory: int) -> list[np.ndarray]:
    """Sample windows ``(x0, y0, x1, y1)`` of a leaf's screen rectangle, bands
    few enough fragments each to composite within the task budget."""
    rp = p.render
    cam = p.camera
    corners = np.array([[box[a][0], box[b][1], box[c][2]] for a in (0, 1) for b in (0, 1)
                        for c in (0, 1)])
    pr = cam.project(corners, samples=rp.ss)
    if (pr[:, 2] <= 0).any() and not cam.ortho:
        x0, x1, y0, y1 = 0, rp.W, 0, rp.H
    else:
        x0 = int(max(0, math.floor(pr[:, 0].min() - 1)))
        x1 = int(min(rp.W, math.ceil(pr[:, 0].max() + 1)))
        y0 = int(max(0, math.floor(pr[:, 1].min() - 1)))
        y1 = int(min(rp.H, math.ceil(pr[:, 1].max() + 1)))
    if x0 >= x1 or y0 >= y1 or not len(faces):
        return []
    pick = faces[np.linspace(0, len(faces) - 1, min(len(faces), 2048)).astype(np.int64)]
    est = estimate_fragments(cam, rp.ss, pts[pick].astype(np.float32), len(faces))
    budget = max(1.0, LEAF_WINDOW_SHARE * memory / LEAF_FRAGMENT_BYTES)
    # the window's per-sample counts and offsets cost 16 bytes a sample too
    per_row = 16.0 * (x1 - x0) / (LEAF_WINDOW_SHARE * memory)
    bands = max(1, min(y1 - y0, math.ceil(max(est / budget, (y1 - y0) * per_row))))
    cuts = np.linspace(y0, y1, bands + 1).round().astype(np.int64)
    return [np.array([x0, a, x1, c], np.int64) for a, c in zip(cuts[:-1], cuts[1:],
                                                               strict=True) if c > a]


def _screen_rect(cam: Camera, g: GridVolume, box_lo: np.ndarray, box_hi: np.ndarray,
                 rp: RenderPlan) -> np.ndarray:
    """Samples ``[x0, x1) x [y0, y1)`` whose rays may meet an index-space box."""
    corners = np.array([[box_lo[0] if a == 0 else box_hi[0], box_lo[1] if b == 0 else box_hi[1],
                         box_lo[2] if c == 0 else box_hi[2]]
                        for a in (0, 1) for b in (0, 1) for c in (0, 1)])
    kp = corners * np.asarray(g.spacing) + np.asarray(g.origin)
    pr = cam.project(g.world(kp), samples=rp.ss)
    if (pr[:, 2] <= 0).any() and not cam.ortho:
        return np.array([0, rp.W, 0, rp.H], np.int64)
    x0 = int(max(0, math.floor(pr[:, 0].min() - 1)))
    x1 = int(min(rp.W, math.ceil(pr[:, 0].max() + 1)))
    y0 = int(max(0, math.floor(pr[:, 1].min() - 1)))
    y1 = int(min(rp.H, math.ceil(pr[:, 1].max() + 1)))
    return np.array([x0, x1, y0, y1], np.int64)


# --------------------------------------------------------------------------- reduce


class VolumeReduce:
    """``reduce(chunks, ctx)``: integrate or composite each tile and write it
    where :class:`mrviz.jobs.image_tiles.TilePublish` expects it."""

    def __init__(self, plan: VolumePlan):
        self.plan = plan

    def resolve(self, tid: int, parts: list[Batch]) -> np.ndarray:
        """Premultiplied RGBA of tile ``tid`` from its fragments (faces), shape
        (th, tw, 4) float32 (pixels)."""
        p = self.plan
        rp = p.render
        T = rp.T
        b = Batch.concat(parts, p.value_dtype)
        local = (b.keys - np.uint64(tid * T * T)).astype(np.int64)
        tx, ty = tid % rp.ntx, tid // rp.ntx
        v = b.values
        cam = p.cam
        if p.method == "cells":
            rgba = tet_composite.composite_mixed(
                local, np.ascontiguousarray(v["depth"]), np.ascontiguousarray(v["cell"]),
                np.ascontiguousarray(v["v"]), T, tx * T, ty * T, rp.W, rp.H, cam[13],
                cam[14], bool(cam[12]), p.xs, p.rgb, p.sigma, p.tmin)
        else:
            rgba = volume_integrate.composite_fragments(
                local, np.ascontiguousarray(v["depth"]), np.ascontiguousarray(v["scalar"]),
                np.ascontiguousarray(v["cell"]), T, tx * T, ty * T, rp.W, rp.H, cam[13],
                cam[14], bool(cam[12]), p.xs, p.rgb, p.sigma, p.tmin)
        return self._pixels(tid, rgba)

    def resolve_blocks(self, tid: int, words: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """Premultiplied RGBA of tile ``tid`` from its partial-image blocks:
        every sample's partials "over" in depth order (:mod:`mrviz.kernels.composite`)."""
        p = self.plan
        S = p.render.T * p.render.T
        local, layers = tileblock.decode_layers(words, offsets)
        order = composite.group_by_sample(local, S)
        lay = layers[order].view(np.float32)
        rgba = composite.blend_premultiplied(local[order], np.ascontiguousarray(lay[:, 4]),
                                             np.ascontiguousarray(lay[:, :4]), S, p.tmin)
        return self._pixels(tid, rgba)

    def _pixels(self, tid: int, rgba: np.ndarray) -> np.ndarray:
        rp = self.plan.render
        T = rp.T
        tx, ty = tid % rp.ntx, tid // rp.ntx
        th = min(rp.tile_px, rp.height - ty * rp.tile_px)
        tw = min(rp.tile_px, rp.width - tx * rp.tile_px)
        img = rgba.reshape(T, T, 4)[:th * rp.ss, :tw * rp.ss]
        return raster.supersample_average(img, rp.ss)

    def __call__(self, chunks: Iterator[Batch], ctx: TaskContext) -> Iterator[Batch]:
        rp = self.plan.render
        writer = image_tiles.TileWriter(rp, ctx.output_dir)
        if self.plan.method in ("faces", "cells"):
            for tid, parts in image_tiles.tile_segments(chunks, rp.T * rp.T, ctx):
                writer.add(tid, finish_pixels(rp, self.resolve(tid, parts)))
        else:
            for tid, words, offsets in image_tiles.tile_blocks(chunks, ctx):
                writer.add(tid, finish_pixels(rp, self.resolve_blocks(tid, words, offsets)))
        writer.close(ctx)
        return iter(())


# --------------------------------------------------------------------------- building


@dataclass
class _Input:
    kind: str  # "tets", "tetsfile" or "grid"
    tets: Any = None  # a mrviz.io.tets.TetsFile
    mesh: Any = None
    grid: GridVolume | None = None
    bounds: np.ndarray | None = None
    scalar_range: tuple | None = None
    name: str = ""
    blocks: tuple | None = None  # grids: (bmin, bmax) per SKIP_CELL block
    scalar_name: str = "voxel values"


def _open(input: Any, scalar: str | None, spacing, origin, axes=None) -> _Input:
    from mrviz.io.tetmesh import EXTENSIONS, TetMesh, read_tetmesh
    from mrviz.io.tets import is_tets, open_tets
    from mrviz.io.volume import Volume

    if is_tets(input):
        tf = open_tets(os.fspath(input))
        if scalar is not None and scalar != tf.scalar_name:
            raise InputError(f"{tf.path}: holds the point scalar {tf.scalar_name!r}, not "
                             f"{scalar!r} (convert again with --point-scalar {scalar})")
        return _Input("tetsfile", tets=tf, bounds=tf.bounds, scalar_range=tf.scalar_range,
                      name=tf.path, scalar_name=tf.scalar_name)
    if isinstance(input, TetMesh):
        mesh = input
    elif isinstance(input, (str, os.PathLike)) and \
            os.fspath(input).lower().endswith(EXTENSIONS):
        mesh = read_tetmesh(os.fspath(input), scalar)
    elif isinstance(input, (str, os.PathLike, np.ndarray, Volume)):
        g = open_grid(input, spacing, origin, axes)
        name = getattr(input, "name", None) or (os.fspath(input) if not isinstance(
            input, np.ndarray) else "volume array")
        if min(g.shape) < 2:
            raise InputError(f"{name}: a volume needs at least 2 samples along every axis, "
                             f"got shape {list(g.shape)}")
        return _Input("grid", grid=g, bounds=g.bounds, name=name)
    else:
        raise InputError(f"volume_render: cannot render a {type(input).__name__}")
    name = mesh.source or "tetrahedral mesh"
    if len(mesh.tets) == 0:
        raise InputError(f"{name}: the mesh has no tetrahedra")
    if not np.isfinite(mesh.scalar).all():
        raise InputError(f"{name}: point scalar {mesh.scalar_name!r} has "
                         f"{int((~np.isfinite(mesh.scalar)).sum())} NaN or infinite values")
    return _Input("tets", mesh=mesh, bounds=mesh.bounds,
                  scalar_range=(float(mesh.scalar.min()), float(mesh.scalar.max())), name=name,
                  scalar_name=mesh.scalar_name)


#: A volume's histogram for a preset is taken from at most this many bytes of it
#: (evenly spaced slices beyond).
HISTOGRAM_BYTES = 64 << 20


def _scalar_histogram(inp: _Input):
    """The histogram of the scalar to render (:mod:`mrviz.kernels.histogram`),
    for the presets placed on the data; a large volume's from evenly spaced
    slices."""
    from mrviz.kernels.histogram import histogram

    if inp.kind == "tets":
        return histogram([inp.mesh.scalar], inp.scalar_range)
    if inp.kind == "tetsfile":
        values = np.memmap(os.path.join(inp.tets.path, "scalar.f64"), "<f8", mode="r")
        step = max(1, -(-values.nbytes // HISTOGRAM_BYTES))
        return histogram([np.asarray(values[::step])], inp.scalar_range)
    g = inp.grid
    n0 = g.shape[0]
    step = max(1, -(-int(np.prod(g.shape)) * 4 // HISTOGRAM_BYTES))
    # a list: without the range the histogram takes two passes (at most
    # HISTOGRAM_BYTES as float32)
    if g.volume is not None:
        slabs = [g.volume.read_slab(z, z + 1) for z in range(0, n0, step)]
    else:
        slabs = [np.asarray(g.array[z]) for z in range(0, n0, step)]
    return histogram(slabs, inp.scalar_range)


def _input_up(inp: _Input, front: str | None) -> tuple[str, str | None, str]:
    """The up axis (and front) of a volume or mesh to render, and why: what
    a volume file says (a NIfTI's orientation, a sidecar's ``"up"``), else
    ``z``, the convention of scans (slices stacked along z) and of CFD and
    CAD meshes."""
    vol = getattr(inp.grid, "volume", None) if inp.grid is not None else None
    if vol is not None and vol.up:
        return vol.up, front or vol.front or None, (
            "the file's orientation" if vol.front else "the file's \"up\"")
    return "z", front, "the convention of scans and CFD meshes"


#: A ``.tets`` mesh's points are read to frame what the transfer function shows
#: only while they are at most this large (else its bounds are framed).
VISIBLE_READ_BYTES = 64 << 20


def _visible_points(inp: _Input, res, blocks: tuple | None) -> np.ndarray | None:
    """The corners of a box around what the transfer function ``res`` shows
    (the default view frames it, not the empty space around): a grid's
    ``blocks`` (``bmin, bmax`` per :data:`SKIP_CELL` block) that may emit or
    absorb, a mesh's points whose scalar meets a non-zero extinction; None to
    frame the bounds (nothing visible, a grid not scanned here, a large
    ``.tets``)."""
    if res is None:
        return None
    if inp.kind == "grid":
        if blocks is None:
            return None
        seen = preintegrate.opaque_cells(blocks[0], blocks[1], res.xs, res.rgb, res.sigma)
        idx = np.nonzero(seen)
        if not len(idx[0]):
            return None
        g = inp.grid
        lo = np.array([idx[2].min(), idx[1].min(), idx[0].min()]) * SKIP_CELL
        top = np.array([idx[2].max(), idx[1].max(), idx[0].max()]) + 1
        hi = np.minimum(top * SKIP_CELL, np.array(g.shape[::-1]) - 1)
        box = np.array([lo, hi], np.float64) * np.asarray(g.spacing) + np.asarray(g.origin)
        return g.world(_box_corners(box))
    if inp.kind == "tets":
        pts, sca = np.asarray(inp.mesh.points, np.float64), np.asarray(inp.mesh.scalar)
    else:
        folder = inp.tets.path
        if os.path.getsize(os.path.join(folder, "points.f64")) > VISIBLE_READ_BYTES:
            return None
        pts = np.fromfile(os.path.join(folder, "points.f64"), "<f8").reshape(-1, 3)
        sca = np.fromfile(os.path.join(folder, "scalar.f64"), "<f8")
    seen = np.interp(sca, res.xs, res.sigma) > 0
    if not seen.any():
        return None
    p = pts[seen]
    # the box's corners only: the same frame whichever order the points are stored in
    return _box_corners(np.array([p.min(axis=0), p.max(axis=0)]))


def _box_corners(box: np.ndarray) -> np.ndarray:
    """The eight corners (8, 3) of a box (2, 3)."""
    return np.array([[box[i, 0], box[j, 1], box[k, 2]]
                     for i in (0, 1) for j in (0, 1) for k in (0, 1)])


#: A grid rendered by image-space rays is scanned in the driver too (for the
#: framing and the report's resolved transfer function) only while it is at
#: most this large; a larger one's are resolved in its map task only.
VISIBLE_SCAN_BYTES = 64 << 20


def _block_range(bmin: np.ndarray, bmax: np.ndarray) -> tuple[float, float] | None:
    """The data range from the blocks' finite ranges (None: no finite sample)."""
    has = bmin <= bmax
    return (float(bmin[has].min()), float(bmax[has].max())) if has.any() else None


def tf_summary(tfun: Any, scalar: str, rng: tuple[float, float] | None,
               diag: float) -> dict[str, Any]:
    """The report's ``tf``: the preset or file, the scalar, the data range the
    transfer function was placed on and its control points resolved there
    (``[s, r, g, b, opacity per world unit]``; None while the range is unknown)."""
    return {"name": tfun.name, "scalar": scalar, "range": list(rng) if rng else None,
            "points": tf_presets.resolved_rows(tfun, rng, diag) if rng else None}


def _camera_array(cam: Camera) -> np.ndarray:
    v = cam.view_matrix()
    out = np.zeros(17)
    out[0:3] = cam.eye
    out[3:6] = v[0, :3]
    out[6:9] = v[1, :3]
    out[9:12] = -v[2, :3]
    out[12] = 1.0 if cam.ortho else 0.0
    out[13] = math.tan(math.radians(cam.fov) / 2.0)
    out[14] = cam.aspect
    out[15] = cam.ortho_height
    out[16] = cam.near
    return out


def _grid_splits(g: GridVolume, brick: int, layers_per_split: int) -> list[LayerSplit]:
    nl = g.shape[0] - 1
    per = max(1, layers_per_split)
    return [LayerSplit(i, g, k, min(nl, k + per), brick)
            for i, k in enumerate(range(0, nl, per))]


def _choose_method(inp: _Input, memory: int) -> tuple[str, str]:
    """Default method and why: faces for meshes; for grids image space (rays)
    while the volume is at most :data:`RAYS_MAX_BUDGETS` task budgets, else
    sort-last bricks (each brick read once)."""
    if inp.kind == "tets":
        if _mesh_bytes(inp.mesh) <= memory:
            return "cells", "tetrahedral mesh: k-d leaves made in memory, composited in the map"
        return "cells", ("tetrahedral mesh larger than the task budget: k-d leaves written to "
                         "a temporary .tets, composited in the map")
    if inp.kind == "tetsfile":
        return "cells", ".tets mesh: leaves composited in the map"
    vbytes = float(np.prod(inp.grid.shape)) * 4
    if vbytes <= RAYS_MAX_BUDGETS * memory:
        return "rays", (f"image space: the volume ({vbytes / 2**20:.0f} MiB as float32) is "
                        f"at most {RAYS_MAX_BUDGETS:g} task budgets ({memory / 2**20:.0f} MiB)")
    return "bricks", (f"sort-last bricks: the volume ({vbytes / 2**20:.0f} MiB as float32) "
                      f"is more than {RAYS_MAX_BUDGETS:g} task budgets "
                      f"({memory / 2**20:.0f} MiB)")


def _mesh_bytes(mesh: Any) -> int:
    """Bytes of a mesh cut into leaves with its faces (about two per cell)."""
    return int(len(mesh.points) * 32 + len(mesh.tets) * (32 + 2 * 40))


def _mesh_leaves(inp: _Input, memory: int, tmp_dir: str | None) -> tuple[_Input, str | None]:
    """A mesh's k-d leaves for the cells method: in memory when the mesh fits
    the task budget, else written to a temporary ``.tets`` (returned, for the
    caller to remove)."""
    from mrviz.io.tets import leaves_in_memory, open_tets, write_tets

    mesh = inp.mesh
    if _mesh_bytes(mesh) <= memory:
        tf: Any = leaves_in_memory(mesh)
        tmp = None
    else:
        import tempfile

        tmp = tempfile.mkdtemp(prefix="mrviz-tets-", dir=tmp_dir or os.environ.get(
            "MRVIZ_TMPDIR") or None)
        try:
            path = os.path.join(tmp, "mesh.tets")
            write_tets(mesh, path)
            tf = open_tets(path)
        except BaseException:
            import shutil

            shutil.rmtree(tmp, ignore_errors=True)
            raise
    return _Input("tetsfile", tets=tf, bounds=inp.bounds, scalar_range=inp.scalar_range,
                  name=inp.name, scalar_name=inp.scalar_name), tmp


def _ray_splits(g: GridVolume, W: int, H: int) -> list[RaySplit]:  # noqa: N803 - samples
    """One image-space task: all bands of :data:`RAY_BAND` sample rows of a
    ``W x H``-sample image, cast
    by the task's threads (dealt round-robin: load balance). One process
    maps the volume once; two processes each mapping and faulting in the
    same pages ran 40 % slower per sample on a 512^3 grid."""
    bands = np.array([(0, W, y, min(H, y + RAY_BAND)) for y in range(0, H, RAY_BAND)],
                     np.int64)
    return [RaySplit(0, g, bands, int(np.prod(g.shape)) * np.dtype(g.dtype).itemsize)]


@dataclass
class VolumeSetup:
    """What every image of one volume input shares, planned once (the input
    opened, the method chosen, a grid's blocks scanned): a single render
    plans one view of it (:func:`plan_volume_view`), a many-view job many
    (:mod:`mrviz.jobs.volume_views`)."""

    inp: _Input
    seen: _Input  # a mesh's points before its leaves (which may be on disk): the framing
    method: str
    choice: str
    width: int
    height: int
    ss: int
    kind: str
    background: Any
    workers: int
    memory: int
    diag: float
    step: float
    exact: bool
    tile: int | None
    reducers: int | None
    ortho: bool
    fov: float
    up: str | None
    front: str | None
    why: str
    camera: Camera | None
    blocks: tuple | None
    rng: tuple | None
    splits: list
    estimate: dict
    est_bytes: float | None  # None: from each view's camera (mesh faces)
    faces_pick: np.ndarray | None = None  # mesh faces: sample points for the estimate
    nfaces: int = 0
    temporary: str | None = None
    histogram: Any = None


class _Once:
    """A function of no arguments called at most once (its value kept)."""

    def __init__(self, fn: Any):
        self.fn, self.done, self.value = fn, False, None

    def __call__(self) -> Any:
        if not self.done:
            self.value, self.done = self.fn(), True
        return self.value


@dataclass
class VolumeShade:
    """One transfer function resolved for a :class:`VolumeSetup`."""

    tfun: Any
    res: Any  # mrviz.kernels.transfer.ResolvedTF, or None (resolved in the map task)
    shade: GridShade | None
    report: dict


def check_tf(tf: Any) -> Any:
    """The transfer function ``tf`` names, or None for a preset placed on the
    data (built once its histogram is known); :class:`InputError` when it
    names nothing."""
    try:
        return None if tf_presets.is_named(tf) else tf_presets.choose(tf)
    except ValueError as e:
        raise InputError(f"--tf: {e}") from None


def check_image_options(size: Any, supersample: int, zoom: float, method: str | None,
                        tile: int | None, brick: int, step: float | None
                        ) -> tuple[int, int, int]:
    """``(width, height, supersample)`` once the image options are valid."""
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
        raise InputError(f"--size: {w}x{h} (supersample {ss}) is too large")
    if not (math.isfinite(zoom) and zoom > 0):
        raise InputError(f"--zoom: must be positive, got {zoom}")
    if method is not None and method not in METHODS:
        raise InputError(f"--method: unknown method {method!r} (choose from "
                         f"{', '.join(METHODS)})")
    if tile is not None and not (8 <= int(tile) <= 4096):
        raise InputError(f"--tile: must be 8..4096 pixels, got {tile}")
    if int(brick) < 1:
        raise InputError(f"--brick: must be at least 1 voxel, got {brick}")
    if step is not None and not (math.isfinite(step) and step > 0):
        raise InputError(f"--step: must be positive, got {step}")
    return w, h, ss


def volume_setup(input: Any, kind: str, w: int, h: int, ss: int, scalar: str | None = None,
                 method: str | None = None, *, ortho: bool = False, fov: float = 30.0,
                 up: str | None = None, front: str | None = None,
                 camera: Camera | None = None, background: Any = None,
                 tile: int | None = None, step: float | None = None,
                 brick: int = DEFAULT_BRICK, exact: bool = False,
                 faces_per_split: int | None = None, layers_per_split: int | None = None,
                 spacing: Any = None, origin: Any = None, axes: str | None = None,
                 workers: int | None = None, reducers: int | None = None,
                 memory: int | None = None, tmp_dir: str | None = None) -> VolumeSetup:
    """Open the input, choose the method, scan a grid's blocks and cut the
    splits: everything of a volume render but the transfer function
    (:func:`shade_volume`) and the view (:func:`plan_volume_view`)."""
    bg = parse_background(background)
    inp = _open(input, scalar, spacing, origin, axes)
    if workers is None:
        workers = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
            os.cpu_count() or 1)
    mem = int(memory or (512 << 20))
    choice = "given"
    if method is None:
        method, choice = _choose_method(inp, mem)
    if method in ("bricks", "rays") and inp.kind != "grid":
        raise InputError(f"{inp.name}: the {method} method needs a structured volume; "
                         "tetrahedral meshes use --method faces or cells")
    if method == "cells" and inp.kind == "grid":
        raise InputError(f"{inp.name}: the cells method renders tetrahedral meshes; "
                         "volumes use --method rays, bricks or faces")
    temporary = None
    seen_inp = inp  # a mesh's points, before its leaves (which may be on disk)
    if method == "cells" and inp.kind == "tets":
        inp, temporary = _mesh_leaves(inp, mem, tmp_dir)
    b = inp.bounds
    diag = float(np.linalg.norm(b[1] - b[0]))
    rng, blocks = None, None
    if inp.kind == "grid" and (method != "rays" or int(np.prod(inp.grid.shape))
                               * inp.grid.dtype.itemsize <= VISIBLE_SCAN_BYTES):
        # the sort-last and faces splits need the blocks here; image space
        # scans in its map task (the driver reads only a small volume, to
        # frame what the transfer function shows and report it)
        blocks = inp.grid.scan_blocks(SKIP_CELL)[:2]
        rng = _block_range(*blocks)
    elif inp.kind != "grid":
        rng = inp.scalar_range
    why = "given"
    if camera is None and up is None:
        up, front, why = _input_up(inp, front)

    estimate: dict[str, Any] = {"method_choice": choice}
    pick, nfaces = None, 0
    est_bytes: float | None
    if inp.kind == "tetsfile":
        tf = inp.tets
        period = 1
        if method == "cells":
            period = max(1, -(-LEAF_TASKS_PER_WORKER * max(1, workers) // len(tf.leaves)))
        own = getattr(tf, "only", None)  # leaves in memory: a split holds its own
        splits: list = [LeafSplit(len(tf.leaves) * ph + i, own([i]) if own else tf, [i], mem,
                                  period, ph) for ph in range(period)
                        for i in range(len(tf.leaves))]
        npix = float(w * h * ss * ss)
        if method == "cells":
            est = npix * max(1.0, len(tf.leaves) ** (1.0 / 3.0)) * 1.5
            est_bytes = est * (8 + tet_composite.MIXED_DTYPE.itemsize)
        else:
            est = npix * 4.0 * max(1.0, tf.cells ** (1.0 / 3.0))
            est_bytes = est * (8 + tet_faces.FACE_FRAG_DTYPE.itemsize)
        estimate.update(cells=tf.cells, leaves=len(tf.leaves), tasks_per_leaf=period,
                        records=est)
    elif inp.kind == "tets":
        faces, cells, degenerate = inp.mesh.faces()
        pts = np.ascontiguousarray(inp.mesh.points, np.float64)
        sca = np.ascontiguousarray(inp.mesh.scalar, np.float64)
        per = int(faces_per_split or max(4096, min(1 << 20, -(-len(faces) // (2 * workers)))))
        splits = [FaceSplit(i, pts, sca, faces[s:s + per], cells[s:s + per])
                  for i, s in enumerate(range(0, len(faces), per))]
        sel = faces[np.linspace(0, len(faces) - 1, min(len(faces), 4096)).astype(np.int64)]
        pick, nfaces = pts[sel].astype(np.float32), len(faces)
        est_bytes = None  # from each view's camera
        estimate.update(faces=len(faces), cells=len(inp.mesh.tets),
                        degenerate_cells=degenerate)
    else:
        g = inp.grid
        nl = g.shape[0] - 1
        if method == "bricks":
            B = int(brick)
            slabs = -(-nl // B)
            group = layers_per_split or B * max(1, -(-slabs // (2 * workers)))
            group = max(B, (int(group) // B) * B)  # whole bricks: splits never change bricks
            splits = _grid_splits(g, B, group)
            nb = slabs * -(-(g.shape[1] - 1) // B) * -(-(g.shape[2] - 1) // B)
            est = float(w * h * ss * ss) * max(1.0, nb ** (1.0 / 3.0))
            est_bytes = est * 4 * PARTIAL_WORDS
            estimate.update(partials=est, bricks=nb)
        elif method == "rays":
            est = float(w * h * ss * ss)
            est_bytes = est * 4 * PARTIAL_WORDS
            estimate.update(partials=est)
            splits = _ray_splits(g, w * ss, h * ss)
        else:
            splits = _grid_splits(g, int(brick), int(layers_per_split or
                                                     max(1, -(-nl // (4 * workers)))))
            nv = float(np.prod(np.asarray(g.shape, np.float64) - 1))
            est = 3.0 * nv ** (1.0 / 3.0) * w * h * ss * ss
            est_bytes = est * (8 + tet_faces.FACE_FRAG_DTYPE.itemsize)
            estimate.update(fragments=est, voxels=nv)
    if step is None:
        step = 0.5 * float(min(inp.grid.spacing)) if inp.kind == "grid" else 0.0
    return VolumeSetup(inp, seen_inp, method, choice, w, h, ss, kind, bg, int(workers), mem,
                       diag, float(step), bool(exact), tile, reducers, bool(ortho),
                       float(fov), up, front, why, camera, blocks, rng, splits, estimate,
                       est_bytes, pick, nfaces, temporary)


def shade_volume(setup: VolumeSetup, tf: Any) -> VolumeShade:
    """Resolve the transfer function ``tf`` over the input's data: a grid's
    table and empty blocks (unless its image-space map task resolves it)."""
    inp = setup.inp
    tfun = check_tf(tf)
    if tfun is None:
        if setup.histogram is None:  # one histogram for every preset placed on the data
            setup.histogram = _Once(lambda: _scalar_histogram(setup.seen))
        tfun = tf_presets.choose(tf, setup.histogram)
    res, shade = None, None
    if inp.kind == "grid" and setup.method != "rays":
        shade = shade_grid(inp.name, tfun, setup.diag, setup.step, *setup.blocks)
        res = transfer.ResolvedTF(shade.xs, shade.rgb, shade.sigma)
    elif inp.kind != "grid" or setup.rng is not None:
        res = tfun.resolve(setup.rng, setup.diag)
    return VolumeShade(tfun, res, shade, tf_summary(tfun, inp.scalar_name, setup.rng,
                                                    setup.diag))


@dataclass
class VolumeViewPlan:
    """One image's plan: the :class:`VolumePlan`, the report's view and estimate."""

    plan: VolumePlan
    view: dict | None
    estimate: dict
    shuffle_bytes: float = 0.0


def plan_volume_view(setup: VolumeSetup, vs: VolumeShade, azimuth: float | None = None,
                     elevation: float | None = None, zoom: float = 1.0) -> VolumeViewPlan:
    """The plan of one image of ``setup`` through the transfer function ``vs``
    (the camera framed on what it shows, tiles and reducers), as its single
    render plans it."""
    st, inp = setup, setup.inp
    w, h, ss = st.width, st.height, st.ss
    view = None
    if st.camera is None:
        camera = Camera.around(inp.bounds, w, h, azimuth=azimuth, elevation=elevation,
                               zoom=zoom, ortho=st.ortho, fov=st.fov, up=st.up, front=st.front,
                               points=_visible_points(st.seen, vs.res, st.blocks))
        view = view_summary(st.up, st.why, azimuth, elevation)
    else:
        camera = st.camera.resized(w, h)
    estimate = dict(st.estimate)
    est_bytes = st.est_bytes
    if est_bytes is None:  # mesh faces: from this view
        est = estimate_fragments(camera, ss, st.faces_pick, st.nfaces)
        est_bytes = est * (8 + tet_faces.FACE_FRAG_DTYPE.itemsize)
        estimate = {"method_choice": estimate["method_choice"], "fragments": est} | {
            k: v for k, v in estimate.items() if k != "method_choice"}
    tile_px, block, nred = image_tiles.choose_tile_and_reducers(
        w, h, ss, st.kind, est_bytes, st.workers, st.memory, st.tile, st.reducers)
    shading = raster.Shading(camera.eye, camera.forward, ortho=camera.ortho)
    rp = RenderPlan(w, h, ss, tile_px, camera.matrix(), shading, "volume", 0.0, 0, st.kind,
                    block, nred, st.background, None, camera.to_dict())
    if st.method == "rays":  # resolved in the map task
        plan = VolumePlan(rp, st.method, None, None, None, _camera_array(camera), st.step,
                          exact=st.exact, tf=vs.tfun, diag=st.diag, name=inp.name,
                          threads=max(1, st.workers))
    else:
        res = vs.res
        plan = VolumePlan(rp, st.method, res.xs, res.rgb, res.sigma, _camera_array(camera),
                          st.step, exact=st.exact, name=inp.name)
    if vs.shade is not None:
        plan.table, plan.opaque = vs.shade.table, vs.shade.opaque
        estimate["blocks_transparent"] = int((plan.opaque == 0).sum())
        estimate["blocks"] = int(plan.opaque.size)
    return VolumeViewPlan(plan, view, estimate, float(est_bytes))


def drop_temporary(setup: VolumeSetup) -> None:
    """Remove the mesh leaves ``setup`` wrote to disk, if any."""
    if setup.temporary:
        import shutil

        shutil.rmtree(setup.temporary, ignore_errors=True)


def build_volume_job(
    input: Any,
    output: str,
    scalar: str | None = None,
    tf: Any = "auto",
    method: str | None = None,
    size: tuple[int, int] = (512, 512),
    supersample: int = 1,
    azimuth: float | None = None,
    elevation: float | None = None,
    zoom: float = 1.0,
    ortho: bool = False,
    *,
    overwrite: bool = False,
    brick: int = DEFAULT_BRICK,
    step: float | None = None,
    tile: int | None = None,
    **options: Any,
) -> tuple[Job, VolumePlan]:
    """Validate the options and build the volume render job (parameters as
    :func:`volume_render`)."""
    from mrviz.io.atomic import check_outputs, image_outputs, input_files

    w, h, ss = check_image_options(size, supersample, zoom, method, tile, brick, step)
    ext = os.path.splitext(str(output))[1].lower()
    if ext not in (".png", ".dzi"):
        raise InputError(f"{output}: output must end in .png or .dzi")
    kind = ext[1:]
    if kind == "png" and w * h > PNG_MAX_PIXELS:
        raise InputError(f"{output}: {w}x{h} is too large for one PNG; write a .dzi instead")
    check_outputs(image_outputs(output), input_files(input, tf), overwrite)
    parse_background(options.get("background"))
    check_tf(tf)
    setup = volume_setup(input, kind, w, h, ss, scalar, method, ortho=ortho, brick=brick,
                         step=step, tile=tile, **options)
    try:
        vs = shade_volume(setup, tf)
        vv = plan_volume_view(setup, vs, azimuth, elevation, zoom)
    except BaseException:
        drop_temporary(setup)
        raise
    plan = vv.plan
    rp = plan.render
    st = Step("volume-render", VolumeMap(plan), plan.value_dtype,
              image_tiles.TilePartitionerFactory(rp, tile_keys=setup.method in ("bricks",
                                                                                "rays")),
              VolumeReduce(plan))
    job = Job("volume-render", ListSource(setup.splits), [st], output=str(output),
              publish=image_tiles.TilePublish(rp), output_kind=kind, overwrite=overwrite)
    job.estimate = vv.estimate  # type: ignore[attr-defined]
    job.view = vv.view  # type: ignore[attr-defined]
    job.temporary = setup.temporary  # type: ignore[attr-defined]
    job.tf = vs.report  # type: ignore[attr-defined]
    return job, plan


def volume_summary(job: Job, plan: VolumePlan, counters: dict | None = None
                   ) -> dict[str, Any]:
    """The ``volume_render`` section of the job report: method, integration,
    plan (``counters``: the job's, where image-space tasks say which table
    they built)."""
    rp = plan.render
    c = counters or {}
    if plan.table is not None:
        nodes, nearest = plan.table.table.shape[0], plan.table.nearest
    else:
        nodes, nearest = int(c.get("table_nodes", 0)), bool(c.get("table_nearest", 0))
    integration = "exact"
    if not plan.exact and nodes:
        integration = ("pre-integrated table, " + ("nearest" if nearest else "bilinear")
                       + f", {nodes} nodes")
    elif not plan.exact:
        integration = "exact (faces)"
    tf = getattr(job, "tf", None)
    if tf is not None and tf["range"] is None and "data_min" in c and plan.tf is not None:
        # a large grid's range is known once its image-space task scanned it
        tf = tf_summary(plan.tf, tf["scalar"], (c["data_min"], c["data_max"]), plan.diag)
    return {
        "size": [rp.width, rp.height], "supersample": rp.ss, "tile": rp.tile_px,
        "method": plan.method, "method_choice": job.estimate["method_choice"],  # type: ignore
        "integration": integration,
        "kind": rp.kind, "camera": rp.camera, "view": getattr(job, "view", None),
        # the scalar, the transfer function resolved (data units, opacity per world
        # unit) and the scalar range it was placed on
        "tf": tf,
        "estimate": job.estimate,  # type: ignore[attr-defined]
    }
