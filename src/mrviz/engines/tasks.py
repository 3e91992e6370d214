"""The map and reduce tasks that every engine runs.

Engines differ only in where tasks run and how map-output runs travel from a
map task to a reduce task (local files, or Spark shuffle records); the code that
partitions, combines, sorts, merges and reduces is here, once, so every engine
gives the same bytes.

Map task: ``step.map`` yields batches; they are buffered up to a share of the
task memory budget, then partitioned (stable), optionally combined per
partition, and handed out as *runs* ``(partition, run_index, Batch)``.

Reduce task: receives its partition's runs from every map task, in map-task
order and run order; concatenates them, sorts stably by key (so ties keep
map-task order), and feeds ``step.reduce`` chunks of whole key groups. When
the partition does not fit the budget, runs are sorted in memory-sized groups,
spilled as sorted run files and merged.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from mrviz.job import KEY_DTYPE, Batch, Step, TaskContext
from mrviz.kernels.sort import (
    argsort_keys,
    gather,
    partition_scatter,
    partition_scatter_batches,
)

#: Share of the task budget used to buffer map output before a spill.
MAP_BUFFER_FRACTION = 0.35
#: In-memory sort needs the data about 2.2 times (input, sorted copy, order).
SORT_OVERHEAD = 2.3
#: The k-way merge holds about five times its run buffers.
MERGE_OVERHEAD = 5.0
#: Records per chunk handed to ``reduce`` (cut at key boundaries).
REDUCE_CHUNK_BYTES = 64 << 20

RunSink = Callable[[int, int, Batch], None]


# --------------------------------------------------------------------------- map side


def _check_batch(step: Step, batch: Batch) -> None:
    if not isinstance(batch, Batch):
        raise TypeError(
            f"step {step.name!r}: map must yield Batch objects, got {type(batch).__name__}"
        )
    if batch.values.dtype != step.value_dtype:
        raise TypeError(
            f"step {step.name!r}: map yielded values of dtype {batch.values.dtype}, "
            f"the step declares {step.value_dtype}"
        )


def _flush(step: Step, partitioner, buffered: list[Batch], run_index: int, sink: RunSink,
           stats: dict) -> None:
    nparts = partitioner.num_partitions
    if (step.combine is None and nparts > 1 and len(buffered) > 1
            and step.value_dtype.itemsize > 0):
        # nothing to sort first: scatter each batch straight into its partitions
        # (one copy of every record instead of a concatenation and a scatter)
        pids = [_partition_ids(step, partitioner, b.keys) for b in buffered]
        keys, values, bounds = partition_scatter_batches(
            pids, nparts, [b.keys for b in buffered],
            [np.ascontiguousarray(b.values) for b in buffered])
        _sink_runs(step, keys, values, bounds, run_index, sink, stats)
        return
    batch = Batch.concat(buffered, step.value_dtype)
    if len(batch) == 0:
        return
    keys, values = batch.keys, batch.values
    if step.combine is not None and step.combine_sorted:
        keys, korder = argsort_keys(keys)
        values = gather(values, korder)
    pid = _partition_ids(step, partitioner, keys)
    if nparts > 1:
        keys, values, bounds = partition_scatter(pid, nparts, keys, np.ascontiguousarray(values))
    else:
        bounds = np.array([0, len(keys)], np.int64)
    _sink_runs(step, keys, values, bounds, run_index, sink, stats)


def _partition_ids(step: Step, partitioner, keys: np.ndarray) -> np.ndarray:
    nparts = partitioner.num_partitions
    pid = np.asarray(partitioner(keys), dtype=np.int64)
    if pid.shape != keys.shape:
        raise ValueError(f"step {step.name!r}: partitioner returned shape {pid.shape}")
    if len(pid) and (pid.min() < 0 or pid.max() >= nparts):
        raise ValueError(f"step {step.name!r}: partitioner returned ids outside [0, {nparts})")
    return pid


def _sink_runs(step: Step, keys: np.ndarray, values: np.ndarray, bounds: np.ndarray,
               run_index: int, sink: RunSink, stats: dict) -> None:
    """Hand each partition's run of a flush (combined, if the step combines) to ``sink``."""
    for p in range(len(bounds) - 1):
        lo, hi = bounds[p], bounds[p + 1]
        if hi == lo:
            continue
        run = Batch(keys[lo:hi], values[lo:hi])
        if step.combine is not None:
            run = step.combine(run)
            _check_batch(step, run)
        stats["records_out"] += len(run)
        stats["bytes_out"] += run.nbytes
        sink(p, run_index, run)


def run_map(step: Step, partitioner, split, ctx: TaskContext, sink: RunSink,
            stats: dict) -> None:
    """Run one map task: ``step.map`` over ``split``, partitioned runs to ``sink``."""
    limit = max(1 << 20, int(ctx.memory * MAP_BUFFER_FRACTION))
    buffered: list[Batch] = []
    size = 0
    runs = 0
    for batch in step.map(split, ctx):
        _check_batch(step, batch)
        stats["records_emitted"] += len(batch)
        buffered.append(batch)
        size += batch.nbytes
        if size >= limit:
            _flush(step, partitioner, buffered, runs, sink, stats)
            buffered, size, runs = [], 0, runs + 1
    _flush(step, partitioner, buffered, runs, sink, stats)
    stats["bytes_in"] += int(getattr(split, "nbytes", 0))
    if hasattr(split, "count"):
        stats["records_in"] += int(split.count)


def run_map_only(step: Step, split, ctx: TaskContext, emit: Callable[[Batch], None],
                 stats: dict) -> None:
    """Run one map task of a map-only step: its batches are the step's output
    (no partitioning, no shuffle); files it writes are its own business."""
    for batch in step.map(split, ctx):
        _check_batch(step, batch)
        stats["records_emitted"] += len(batch)
        stats["records_out"] += len(batch)
        stats["bytes_out"] += batch.nbytes
        emit(batch)
    stats["bytes_in"] += int(getattr(split, "nbytes", 0))
    if hasattr(split, "count"):
        stats["records_in"] += int(split.count)


# --------------------------------------------------------------------------- segments


@dataclass(frozen=True)
class FileSegment:
    """One run of one partition stored in a file: ``count`` keys at
    ``key_offset`` then their values at ``value_offset``."""

    path: str
    key_offset: int
    value_offset: int
    count: int

    def read_into(self, value_dtype: np.dtype, keys: np.ndarray, values: np.ndarray) -> None:
        """Read the whole run straight into ``keys`` and ``values`` (views of
        the reducer's buffers: no intermediate copy)."""
        with open(self.path, "rb", buffering=0) as f:
            for arr, off in ((keys, self.key_offset), (values, self.value_offset)):
                f.seek(off)
                view = memoryview(arr.view(np.uint8))
                got = 0
                while got < len(view):
                    n = f.readinto(view[got:])
                    if not n:
                        raise OSError(f"{self.path}: map output is truncated")
                    got += n

    def read(self, value_dtype: np.dtype, start: int = 0, count: int | None = None) -> Batch:
        if count is None:
            count = self.count - start
        with open(self.path, "rb") as f:
            f.seek(self.key_offset + start * 8)
            keys = np.fromfile(f, KEY_DTYPE, count)
            f.seek(self.value_offset + start * value_dtype.itemsize)
            values = np.fromfile(f, value_dtype, count)
        if len(keys) != count or len(values) != count:
            raise OSError(f"{self.path}: map output is truncated")
        return Batch(keys, values)


@dataclass(frozen=True)
class MemorySegment:
    """One run carried in memory (a Spark shuffle record)."""

    keys: bytes
    values: bytes
    count: int

    def read(self, value_dtype: np.dtype, start: int = 0, count: int | None = None) -> Batch:
        if count is None:
            count = self.count - start
        k = np.frombuffer(self.keys, KEY_DTYPE, count, start * 8)
        v = np.frombuffer(self.values, value_dtype, count, start * value_dtype.itemsize)
        return Batch(k, v)


def segment_nbytes(seg, value_dtype: np.dtype) -> int:
    return seg.count * (8 + value_dtype.itemsize)


def write_batch(f, batch: Batch) -> tuple[int, int]:
    """Append keys then values of ``batch`` to the open file ``f``;
    returns (key_offset, value_offset)."""
    ko = f.tell()
    batch.keys.tofile(f)
    vo = f.tell()
    np.ascontiguousarray(batch.values).tofile(f)
    return ko, vo


# --------------------------------------------------------------------------- reduce side


def _chunks_of(batch: Batch, chunk_records: int) -> Iterator[Batch]:
    """Cut a key-sorted batch into chunks of about ``chunk_records`` at key boundaries."""
    n = len(batch)
    start = 0
    while start < n:
        end = min(n, start + chunk_records)
        if end < n:
            # move the cut back to the start of the key group that straddles it
            cut = int(np.searchsorted(batch.keys[start:end], batch.keys[end], side="left")) + start
            if cut > start:
                end = cut
            else:  # one key group longer than a chunk: take all of it
                end = int(np.searchsorted(batch.keys, batch.keys[start], side="right"))
        yield batch.take(slice(start, end))
        start = end


def _sort_batch(batch: Batch, stats: dict) -> Batch:
    t = time.perf_counter()
    keys, order = argsort_keys(batch.keys)
    out = Batch(keys, gather(batch.values, order))
    stats["sort_time"] += time.perf_counter() - t
    return out


def _read_all(segments: list, value_dtype: np.dtype, stats: dict,
              progress: Callable[[int], None] | None) -> Batch:
    t = time.perf_counter()
    total = sum(s.count for s in segments)
    keys = np.empty(total, KEY_DTYPE)
    values = np.empty(total, value_dtype)
    pos = 0
    for s in segments:
        if isinstance(s, FileSegment):
            s.read_into(value_dtype, keys[pos:pos + s.count], values[pos:pos + s.count])
        else:
            b = s.read(value_dtype)
            keys[pos:pos + s.count] = b.keys
            values[pos:pos + s.count] = b.values
        pos += s.count
        nb = segment_nbytes(s, value_dtype)
        if isinstance(s, FileSegment):
            stats["disk_read"] += nb
        if progress is not None:
            progress(nb)
    stats["fetch_time"] += time.perf_counter() - t
    return Batch(keys, values)


class _RunReader:
    """Buffered sequential reader of one sorted run file."""

    def __init__(self, seg: FileSegment, value_dtype: np.dtype, chunk: int, stats: dict):
        self.seg, self.dtype, self.chunk, self.stats = seg, value_dtype, chunk, stats
        self.pos = 0
        self.buf = Batch.empty(value_dtype)

    @property
    def exhausted(self) -> bool:
        return self.pos >= self.seg.count

    def top_up(self, extra: int = 0) -> None:
        want = self.chunk + extra - len(self.buf)
        if want <= 0 or self.exhausted:
            return
        n = min(want, self.seg.count - self.pos)
        b = self.seg.read(self.dtype, self.pos, n)
        self.pos += n
        self.stats["disk_read"] += b.nbytes
        self.buf = Batch.concat([self.buf, b], self.dtype) if len(self.buf) else b


def _merge_runs(runs: list[FileSegment], value_dtype: np.dtype, budget: int,
                stats: dict) -> Iterator[Batch]:
    """k-way merge of sorted runs, stable in run order, in bounded memory.

    Each round takes from every run's buffer the records with keys below the
    smallest last-buffered key (all records of those keys are then buffered),
    concatenates them in run order and sorts them stably.
    """
    per_record = 8 + value_dtype.itemsize
    # live at once: the run buffers, stale views of the previous buffers, the
    # round's concatenation, its sorted copy and sort indices: about 5 buffers' worth
    chunk = max(1024, int(budget / MERGE_OVERHEAD / per_record / max(1, len(runs))))
    readers = [_RunReader(r, value_dtype, chunk, stats) for r in runs]
    while True:
        t = time.perf_counter()
        for r in readers:
            r.top_up()
        live = [r for r in readers if len(r.buf)]
        if not live:
            return
        pending = [r for r in live if not r.exhausted]
        if pending:
            cutoff = min(r.buf.keys[-1] for r in pending)
            cuts = [int(np.searchsorted(r.buf.keys, cutoff, side="left")) for r in live]
            if sum(cuts) == 0:
                # a key group longer than the buffers: read more of the runs that end in it
                for r in pending:
                    if r.buf.keys[-1] == cutoff:
                        r.top_up(extra=len(r.buf))
                continue
        else:
            cuts = [len(r.buf) for r in live]
        parts = []
        for r, c in zip(live, cuts, strict=True):
            if c:
                parts.append(r.buf.take(slice(0, c)))
                r.buf = r.buf.take(slice(c, None))
        stats["fetch_time"] += time.perf_counter() - t
        yield _sort_batch(Batch.concat(parts, value_dtype), stats)


def sorted_chunks(segments: list, value_dtype: np.dtype, memory: int, scratch_dir: str,
                  stats: dict, progress: Callable[[int], None] | None = None) -> Iterator[Batch]:
    """The partition's records in key order (stable), as chunks of whole key groups.

    Parameters
    ----------
    segments : list of FileSegment or MemorySegment
        The partition's runs in map-task order, then run order.
    memory : int
        Task memory budget in bytes; beyond it runs are spilled and merged.
    """
    value_dtype = np.dtype(value_dtype)
    per_record = 8 + value_dtype.itemsize
    chunk_records = max(1, REDUCE_CHUNK_BYTES // per_record)
    total = sum(segment_nbytes(s, value_dtype) for s in segments)
    if total * SORT_OVERHEAD <= memory:
        batch = _sort_batch(_read_all(segments, value_dtype, stats, progress), stats)
        yield from _chunks_of(batch, chunk_records)
        return
    # External sort: sort groups of segments that fit, spill them as runs, merge.
    group_bytes = max(1 << 20, int(memory / SORT_OVERHEAD))
    runs: list[FileSegment] = []
    group: list = []
    size = 0

    def spill(group: list) -> None:
        batch = _sort_batch(_read_all(group, value_dtype, stats, progress), stats)
        path = os.path.join(scratch_dir, f"run-{len(runs):05d}.bin")
        with open(path, "wb") as f:
            ko, vo = write_batch(f, batch)
        stats["disk_written"] += batch.nbytes
        stats["spilled_bytes"] += batch.nbytes
        runs.append(FileSegment(path, ko, vo, len(batch)))

    for seg in segments:
        nb = segment_nbytes(seg, value_dtype)
        if group and size + nb > group_bytes:
            spill(group)
            group, size = [], 0
        # a single segment larger than the group size is read in slices
        if nb > group_bytes:
            step = max(1, group_bytes // per_record)
            for start in range(0, seg.count, step):
                part = _SliceSegment(seg, start, min(step, seg.count - start))
                spill([part])
            continue
        group.append(seg)
        size += nb
    if group:
        spill(group)
    for batch in _merge_runs(runs, value_dtype, memory, stats):
        yield from _chunks_of(batch, chunk_records)
    for r in runs:
        os.remove(r.path)


@dataclass(frozen=True)
class _SliceSegment:
    seg: object
    start: int
    count: int

    def read(self, value_dtype: np.dtype, start: int = 0, count: int | None = None) -> Batch:
        if count is None:
            count = self.count - start
        return self.seg.read(value_dtype, self.start + start, count)


def run_reduce(step: Step, segments: list, ctx: TaskContext, emit: Callable[[Batch], None],
               stats: dict, progress: Callable[[int], None] | None = None) -> None:
    """Run one reduce task over its partition's runs; outputs go to ``emit``."""
    t0 = time.perf_counter()
    chunks = sorted_chunks(segments, step.value_dtype, ctx.memory, ctx.scratch_dir, stats, progress)

    def counted(it: Iterable[Batch]) -> Iterator[Batch]:
        for b in it:
            stats["records_in"] += len(b)
            stats["bytes_in"] += b.nbytes
            yield b

    for out in step.reduce(counted(chunks), ctx) or ():
        if not isinstance(out, Batch):
            raise TypeError(f"step {step.name!r}: reduce must yield Batch objects")
        if step.out_dtype is not None and out.values.dtype != step.out_dtype:
            raise TypeError(
                f"step {step.name!r}: reduce yielded dtype {out.values.dtype}, "
                f"declared out_dtype {step.out_dtype}"
            )
        stats["records_out"] += len(out)
        stats["bytes_out"] += out.nbytes
        emit(out)
    stats["reduce_time"] += max(
        0.0, time.perf_counter() - t0 - stats["fetch_time"] - stats["sort_time"]
    )
