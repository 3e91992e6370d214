"""Map outputs and reduce outputs as local files (the inline and local engines).

A map task writes one data file holding all its runs plus an index
(``partition, run, key_offset, value_offset, count`` per run); the index is
renamed into place last, so a map output whose index exists is complete and
is never recomputed. A reduce task appends its output batches to one file with
its own index; a chained step's map reads it back batch by batch.
"""

from __future__ import annotations

import contextlib
import os
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mrviz.engines.report import new_stats
from mrviz.engines.tasks import FileSegment, run_map, run_map_only, run_reduce, write_batch
from mrviz.job import Batch, Step, TaskContext

_INDEX_COLS = 5  # partition, run, key_offset, value_offset, count


def map_output_paths(work_dir: str, step: int, task: int) -> tuple[str, str]:
    base = os.path.join(work_dir, f"step{step:02d}", f"map-{task:05d}")
    return base + ".bin", base + ".idx.npy"


def reduce_output_paths(work_dir: str, step: int, part: int) -> tuple[str, str]:
    base = os.path.join(work_dir, f"step{step:02d}", f"out-{part:05d}")
    return base + ".bin", base + ".idx.npy"


class _IndexedWriter:
    """Appends batches to ``data`` and their offsets to an index; both are
    written under temporary names and renamed (data first, index last)."""

    def __init__(self, data: str, index: str, stats: dict):
        self.data, self.index, self.stats = data, index, stats
        suffix = f".tmp-{os.getpid()}"
        self.tmp_data, self.tmp_index = data + suffix, index + suffix + ".npy"
        self.f = open(self.tmp_data, "wb")
        self.rows: list[tuple[int, ...]] = []

    def add(self, part: int, run: int, batch: Batch) -> None:
        ko, vo = write_batch(self.f, batch)
        self.rows.append((part, run, ko, vo, len(batch)))
        self.stats["disk_written"] += batch.nbytes

    def close(self) -> None:
        self.f.close()
        rows = np.array(self.rows, np.int64).reshape(-1, _INDEX_COLS)
        np.save(self.tmp_index, rows)
        os.replace(self.tmp_data, self.data)
        os.replace(self.tmp_index, self.index)

    def abort(self) -> None:
        self.f.close()
        for p in (self.tmp_data, self.tmp_index):
            if os.path.exists(p):
                os.remove(p)


def read_index(index: str) -> np.ndarray:
    return np.load(index)


@dataclass(frozen=True)
class FileBatchLoader:
    """Picklable loader of a reduce output file: yields its batches in order."""

    data: str
    index: str
    value_dtype: np.dtype

    def __call__(self):
        for _, _, ko, vo, n in read_index(self.index):
            yield FileSegment(self.data, int(ko), int(vo), int(n)).read(self.value_dtype)


@dataclass
class TaskSpec:
    """One task of a step, as sent to a worker."""

    kind: str  # "map" or "reduce"
    step: int
    task: int
    work_dir: str
    output_dir: str
    memory: int
    partitioner: Any = None
    split: Any = None  # map input
    maps: int = 0  # reduce: number of map outputs to read
    attempt: int = 1
    nbytes: int = 0  # for progress weighting
    meta: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        return f"step {self.step} {self.kind} task {self.task}"


def partition_segments(work_dir: str, step: int, maps: int, part: int) -> list[FileSegment]:
    """The runs of partition ``part`` from every map output, in map then run order."""
    segs = []
    for m in range(maps):
        data, index = map_output_paths(work_dir, step, m)
        rows = read_index(index)
        for _p, _run, ko, vo, n in rows[rows[:, 0] == part]:
            segs.append(FileSegment(data, int(ko), int(vo), int(n)))
    return segs


def partition_sizes(work_dir: str, step: int, maps: int, num_partitions: int,
                    value_dtype: np.dtype) -> np.ndarray:
    """Shuffled bytes per partition, known exactly once the maps finished."""
    sizes = np.zeros(num_partitions, np.int64)
    per = 8 + np.dtype(value_dtype).itemsize
    for m in range(maps):
        rows = read_index(map_output_paths(work_dir, step, m)[1])
        np.add.at(sizes, rows[:, 0], rows[:, 4] * per)
    return sizes


def execute(spec: TaskSpec, steps: list[Step], progress=None) -> dict:
    """Run one task in this process; returns its stats and job counters.

    Raises whatever the task raises; partial outputs are removed.
    """
    step = steps[spec.step]
    t0, c0 = time.perf_counter(), time.process_time()
    stats = new_stats()
    scratch = os.path.join(spec.work_dir, "scratch",
                           f"{spec.kind}-{spec.step}-{spec.task}-{os.getpid()}")
    # never recreates a work directory the driver removed (a task of a failed
    # job that a cluster ran on after its cancellation)
    with contextlib.suppress(FileExistsError):
        os.mkdir(os.path.dirname(scratch))
    os.makedirs(scratch, exist_ok=True)
    ctx = TaskContext(step.name, spec.kind, spec.task, spec.attempt, spec.output_dir, scratch,
                      spec.memory, {}, progress)
    if spec.kind == "map" and step.map_only:
        # the map's output is the step's output: stored as a reduce output
        writer = _IndexedWriter(*reduce_output_paths(spec.work_dir, spec.step, spec.task), stats)
        try:
            run_map_only(step, spec.split, ctx, lambda b: writer.add(spec.task, 0, b), stats)
        except BaseException:
            writer.abort()
            raise
        writer.close()
        stats["disk_read"] += int(getattr(spec.split, "nbytes", 0))
    elif spec.kind == "map":
        writer = _IndexedWriter(*map_output_paths(spec.work_dir, spec.step, spec.task), stats)
        try:
            run_map(step, spec.partitioner, spec.split, ctx, writer.add, stats)
        except BaseException:
            writer.abort()
            raise
        writer.close()
        stats["disk_read"] += int(getattr(spec.split, "nbytes", 0))  # splits are files here
    else:
        segments = partition_segments(spec.work_dir, spec.step, spec.maps, spec.task)
        writer = _IndexedWriter(*reduce_output_paths(spec.work_dir, spec.step, spec.task), stats)
        try:
            run_reduce(step, segments, ctx, lambda b: writer.add(spec.task, 0, b), stats, progress)
        except BaseException:
            writer.abort()
            raise
        writer.close()
    _rmtree(scratch)
    stats["wall"] = time.perf_counter() - t0
    stats["cpu"] = time.process_time() - c0
    return {"stats": stats, "counters": ctx.counters}


def _rmtree(path: str) -> None:
    import shutil

    shutil.rmtree(path, ignore_errors=True)
