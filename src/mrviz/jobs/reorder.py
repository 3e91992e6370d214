"""Reorder a triangle soup along a space-filling curve (an out-of-core sort).

A soup written in the order a mesh lists its faces, or concatenated from
pieces, can spread every split over the whole screen: each map task of a
render then covers a sparse sample of the whole image, and ships a sparse
block of nearly every tile. Sorting the triangles by the Morton code of their
centroid makes every byte range of the file a compact region of space, so a
split covers a compact region of the screen.

The sort is a MapReduce job, so it runs on every engine and for soups larger
than memory (the engine's reducers spill and merge):

* **map**: the Morton code of each triangle's centroid (in the soup's bounds)
  is the key, the record is the value;
* **partition**: key ranges cut at quantiles of a sample of codes, so the
  partitions are balanced and in key order;
* **reduce**: write the partition's records in key order (ties in input order);
* **publish**: join the parts in partition order and write the sidecar.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np

from mrviz.errors import InputError
from mrviz.job import Batch, ByteRangeSplit, Job, PlanInfo, Step, TaskContext, choose_reducers
from mrviz.kernels.morton import triangle_codes

ORDERS = ("morton",)
#: Triangles sampled (spread over the file) to cut the key ranges.
SAMPLE = 1 << 16


@dataclass(frozen=True)
class SplitterPartitioner:
    """Partition ``p`` holds keys in ``[splitters[p - 1], splitters[p])``: key
    ranges in order, cut where a sample of the keys says."""

    splitters: tuple[int, ...]

    @property
    def num_partitions(self) -> int:
        return len(self.splitters) + 1

    def __call__(self, keys: np.ndarray) -> np.ndarray:
        cuts = np.asarray(self.splitters, np.uint64)
        return np.searchsorted(cuts, keys, side="right").astype(np.int64)


def _map(split: ByteRangeSplit, ctx: TaskContext, lo: np.ndarray, hi: np.ndarray
         ) -> Iterator[Batch]:
    from mrviz.io.soup import split_records

    for rec in split.chunks(ctx, chunk_bytes=16 << 20):
        tris, _ = split_records(rec)
        ctx.count("triangles", len(rec))
        yield Batch(triangle_codes(np.ascontiguousarray(tris, np.float32), lo, hi), rec)


def _reduce(chunks: Iterator[Batch], ctx: TaskContext) -> Iterator[Batch]:
    path = os.path.join(ctx.output_dir, f"part-{ctx.task:05d}.soup")
    with open(path + ".tmp", "wb") as f:
        for b in chunks:
            np.ascontiguousarray(b.values).tofile(f)
    os.replace(path + ".tmp", path)
    return iter(())


@dataclass(frozen=True)
class _Partitioner:
    """Cuts the key space at quantiles of a sample of codes, one range per reducer."""

    sample: np.ndarray

    def __call__(self, plan: PlanInfo) -> SplitterPartitioner:
        n = choose_reducers(plan)
        if n <= 1 or len(self.sample) == 0:
            return SplitterPartitioner(())
        q = np.quantile(self.sample, np.arange(1, n) / n, method="lower").astype(np.uint64)
        return SplitterPartitioner(tuple(int(v) for v in np.unique(q)))


class _Publish:
    """Write the sidecar, then join the parts in partition (= key) order."""

    def __init__(self, sidecar: dict, order: str):
        self.sidecar = dict(sidecar, order=order)

    def __call__(self, tmp_dir: str, final: str, result: Any) -> None:
        from mrviz.io.atomic import atomic_path
        from mrviz.io.soup import sidecar_path

        with atomic_path(sidecar_path(final)) as tmp, open(tmp, "w") as f:
            json.dump(self.sidecar, f, indent=1)
        parts = sorted(n for n in os.listdir(tmp_dir) if n.startswith("part-")
                       and n.endswith(".soup"))
        with atomic_path(final) as tmp, open(tmp, "wb") as out:
            for name in parts:
                with open(os.path.join(tmp_dir, name), "rb") as src:
                    shutil.copyfileobj(src, out, 16 << 20)


def reorder_job(soup: str, output: str, order: str = "morton") -> Job:
    """The job that writes ``soup`` to ``output`` sorted along ``order``."""
    from mrviz.io.soup import sidecar_path, soup_info, soup_source

    if order not in ORDERS:
        raise InputError(f"--order: unknown order {order!r} (choose from {', '.join(ORDERS)})")
    info = soup_info(soup, scan=False)
    if info.bounds is None:
        raise InputError(f"{soup}: no triangle has finite coordinates")
    lo, hi = (np.asarray(b, np.float64) for b in info.bounds)
    with open(sidecar_path(soup)) as f:
        sidecar = json.load(f)
    sample = _sample_codes(soup, info, lo, hi)
    step = Step("reorder", partial(_map, lo=lo, hi=hi), info.dtype, _Partitioner(sample),
                _reduce)
    return Job("reorder", soup_source(soup), [step], output=output,
               publish=_Publish(sidecar, order))


def build_reorder_job(input: str, output: str, order: str, scalar: bool | None,
                      work: str) -> Job:
    """The sort job of ``input`` (a mesh file is converted to a soup in ``work`` first)."""
    from mrviz.io.meshes import MESH_EXTENSIONS, mesh_to_soup

    input = str(input)
    if not os.path.exists(input):
        raise InputError(f"{input}: no such file")
    soup = input
    if os.path.splitext(input)[1].lower() in MESH_EXTENSIONS:
        soup = os.path.join(work, "mesh.soup")
        mesh_to_soup(input, soup, scalar=scalar)
    return reorder_job(soup, output, order)


def _sample_codes(soup: str, info: Any, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    from mrviz.io.soup import split_records

    n = info.count
    if n == 0:
        return np.empty(0, np.uint64)
    picks = min(64, n)
    per = max(1, SAMPLE // picks)
    out = []
    with open(soup, "rb") as f:
        for i in range(picks):
            start = (n * i) // picks
            f.seek(start * info.dtype.itemsize)
            rec = np.fromfile(f, info.dtype, min(per, n - start))
            tris, _ = split_records(rec)
            out.append(triangle_codes(np.ascontiguousarray(tris, np.float32), lo, hi))
    return np.concatenate(out)
