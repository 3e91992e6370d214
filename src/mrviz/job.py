"""The job model: batches, splits, steps and jobs.

A job is a chain of :class:`Step` objects. Each step is
``map -> (combine) -> partition -> reduce`` over :class:`Batch` objects: a
``uint64`` key array and a structured numpy value array of the same length.
Nothing in this module knows about an engine; engines (``mrviz.engines``) run
the steps, jobs (``mrviz.jobs``) build them.

Contract an engine guarantees to a step
---------------------------------------
* ``map(split, ctx)`` is called once per input split and yields batches. For
  the first step the split is one of ``job.source.splits(...)``; for a later
  step it is a :class:`BatchSplit` over one reduce task's output of the step
  before (``split.batches()`` yields them).
* Each emitted batch is partitioned with ``step.partitioner(keys)``, an explicit
  integer function (never Python's ``hash``).
* ``combine`` (optional) receives one partition's key-sorted batch of one map
  task (possibly several times, once per spill) and returns a key-sorted batch
  that the reduce treats like the input (an associative map-side reduction).
* ``reduce(chunks, ctx)`` receives an iterator of batches of its partition in
  ascending key order, sorted stably (ties in map-task order, then emission
  order), each chunk holding whole groups of equal keys. It yields output
  batches (chained to the next step, or collected for the caller) and may
  write files into ``ctx.output_dir``.
* A **map-only** step (``Step.map_only``, built by :func:`map_only_step`) has
  no shuffle and no reduce: each map task owns its output (for example the
  part of a surface that one slab produces) and may write files into
  ``ctx.output_dir`` itself; the batches it yields are the step's output, one
  output per map task in split order (chained to the next step, or collected).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

KEY_DTYPE = np.dtype(np.uint64)


@dataclass
class Batch:
    """A batch of key/value records.

    Parameters
    ----------
    keys : numpy.ndarray, shape (n,), uint64
        Record keys.
    values : numpy.ndarray, shape (n,), structured dtype
        Record values, one per key.
    """

    keys: np.ndarray
    values: np.ndarray

    def __post_init__(self) -> None:
        if self.keys.dtype != KEY_DTYPE:
            raise TypeError(f"batch keys must be uint64, got {self.keys.dtype}")
        if self.keys.ndim != 1 or self.values.ndim != 1 or len(self.keys) != len(self.values):
            raise ValueError(
                f"batch keys {self.keys.shape} and values {self.values.shape} must be 1-D "
                "arrays of the same length"
            )

    def __len__(self) -> int:
        return len(self.keys)

    @property
    def nbytes(self) -> int:
        return int(self.keys.nbytes + self.values.nbytes)

    def take(self, index: np.ndarray | slice) -> Batch:
        """Return the records at ``index`` (an index array, mask or slice)."""
        return Batch(self.keys[index], self.values[index])

    @staticmethod
    def empty(value_dtype: np.dtype) -> Batch:
        return Batch(np.empty(0, KEY_DTYPE), np.empty(0, value_dtype))

    @staticmethod
    def concat(batches: list[Batch], value_dtype: np.dtype) -> Batch:
        """Concatenate batches in order (an empty list gives an empty batch)."""
        if not batches:
            return Batch.empty(value_dtype)
        if len(batches) == 1:
            return batches[0]
        # not np.concatenate: it silently turns big-endian fields of a
        # structured dtype into native ones, changing the bytes
        n = sum(len(b) for b in batches)
        keys = np.empty(n, KEY_DTYPE)
        values = np.empty(n, batches[0].values.dtype)
        pos = 0
        for b in batches:
            keys[pos:pos + len(b)] = b.keys
            values[pos:pos + len(b)] = b.values
            pos += len(b)
        return Batch(keys, values)


def segment_starts(sorted_keys: np.ndarray) -> np.ndarray:
    """Start index of every run of equal keys in a sorted key array.

    Parameters
    ----------
    sorted_keys : numpy.ndarray, shape (n,)

    Returns
    -------
    numpy.ndarray, shape (m,), int64
        ``starts[i]`` is the first index of the i-th distinct key; use with
        ``np.add.reduceat`` / ``np.minimum.reduceat`` for segment reductions.
    """
    n = len(sorted_keys)
    if n == 0:
        return np.empty(0, np.int64)
    change = np.flatnonzero(sorted_keys[1:] != sorted_keys[:-1]) + 1
    return np.concatenate([np.zeros(1, np.int64), change.astype(np.int64)])


# --------------------------------------------------------------------------- splits


class Split(Protocol):
    """An input split: a picklable description of one map task's input."""

    index: int

    @property
    def nbytes(self) -> int:  # input bytes, for progress and planning
        ...


@dataclass(frozen=True)
class ByteRangeSplit:
    """A byte range of a file of fixed-size records.

    ``offset`` and ``length`` are multiples of ``dtype.itemsize`` (relative to
    ``header`` bytes skipped at the start of the file).
    """

    index: int
    path: str
    offset: int
    length: int
    dtype: np.dtype

    @property
    def nbytes(self) -> int:
        return self.length

    @property
    def count(self) -> int:
        return self.length // self.dtype.itemsize

    def read(self, start: int = 0, count: int | None = None) -> np.ndarray:
        """Read records ``start .. start+count`` of this split (never the whole file).

        Returns
        -------
        numpy.ndarray, shape (count,), ``self.dtype``
        """
        if count is None:
            count = self.count - start
        count = max(0, min(count, self.count - start))
        with open(self.path, "rb") as f:
            f.seek(self.offset + start * self.dtype.itemsize)
            data = np.fromfile(f, dtype=self.dtype, count=count)
        if len(data) != count:
            raise OSError(f"{self.path}: file is shorter than expected (truncated while reading)")
        return data

    def chunks(
        self, ctx: TaskContext | None = None, chunk_bytes: int = 16 << 20
    ) -> Iterator[np.ndarray]:
        """Yield the split's records in chunks of about ``chunk_bytes``,
        reporting progress to ``ctx`` as each chunk is read."""
        per = max(1, chunk_bytes // self.dtype.itemsize)
        for start in range(0, self.count, per):
            data = self.read(start, per)
            if ctx is not None:
                ctx.advance(data.nbytes)
            yield data


class Source(Protocol):
    """Where a job's first step gets its splits from."""

    def splits(self, plan: PlanInfo) -> list[Any]:
        ...

    @property
    def nbytes(self) -> int:
        ...


@dataclass
class RecordFileSource:
    """A file of fixed-size records split into record-aligned byte ranges.

    Parameters
    ----------
    path : str
        The file.
    dtype : numpy.dtype
        One record; the file size must be a multiple of ``dtype.itemsize``
        (after ``header`` bytes).
    split_bytes : int, optional
        Target split size; rounded down to a whole number of records. By
        default chosen by the engine (``PlanInfo.split_bytes``).
    header : int
        Bytes to skip at the start of the file.
    """

    path: str
    dtype: np.dtype
    split_bytes: int | None = None
    header: int = 0

    def __post_init__(self) -> None:
        from mrviz.errors import InputError

        self.dtype = np.dtype(self.dtype)
        try:
            size = os.path.getsize(self.path)
        except FileNotFoundError:
            raise InputError(f"{self.path}: no such file") from None
        except OSError as e:
            raise InputError(f"{self.path}: cannot read ({e.strerror})") from None
        body = size - self.header
        if body < 0 or body % self.dtype.itemsize:
            raise InputError(
                f"{self.path}: size {size} bytes is not a whole number of "
                f"{self.dtype.itemsize}-byte records"
            )
        self._size = body

    @property
    def nbytes(self) -> int:
        return self._size

    def splits(self, plan: PlanInfo) -> list[ByteRangeSplit]:
        rec = self.dtype.itemsize
        target = self.split_bytes or plan.split_bytes
        per = max(rec, (target // rec) * rec)
        out = []
        for i, off in enumerate(range(0, self._size, per)):
            length = min(per, self._size - off)
            out.append(ByteRangeSplit(i, self.path, self.header + off, length, self.dtype))
        return out


@dataclass
class ListSource:
    """Splits given explicitly (any picklable objects with ``index`` and ``nbytes``)."""

    items: list[Any]

    @property
    def nbytes(self) -> int:
        return int(sum(s.nbytes for s in self.items))

    def splits(self, plan: PlanInfo) -> list[Any]:
        return list(self.items)


@dataclass
class BatchSplit:
    """The input of a chained step's map task: one reduce task's output.

    Engines subclass-free: they fill ``loader``, a picklable callable that yields
    the batches (read from a local file, or carried in a Spark record).
    """

    index: int
    nbytes: int
    loader: Callable[[], Iterable[Batch]]

    def batches(self) -> Iterable[Batch]:
        return self.loader()


# --------------------------------------------------------------------------- planning


@dataclass(frozen=True)
class PlanInfo:
    """What a step may look at to choose its partitioner and reducer count.

    Attributes
    ----------
    input_bytes : int
        Bytes of this step's input (the source, or the previous step's output).
    workers : int
        Concurrent tasks the engine runs.
    memory : int
        Memory budget of one task in bytes.
    reducers : int or None
        Reducer count the user asked for, if any.
    split_bytes : int
        Split size the engine suggests for record files.
    """

    input_bytes: int
    workers: int
    memory: int
    reducers: int | None
    split_bytes: int


class Partitioner(Protocol):
    """Maps keys to partitions with integer arithmetic."""

    num_partitions: int

    def __call__(self, keys: np.ndarray) -> np.ndarray:  # (n,) uint64 -> (n,) int64 in [0, P)
        ...


@dataclass(frozen=True)
class RangePartitioner:
    """Contiguous key ranges of equal width over ``[lo, hi)``.

    Partition ``p`` holds keys in ``[lo + p*w, lo + (p+1)*w)`` with
    ``w = ceil((hi - lo) / num_partitions)``, so partitions are ordered by key.
    ``hi`` may be ``2**64`` (the whole key space).
    """

    num_partitions: int
    lo: int = 0
    hi: int = 1 << 64

    def __post_init__(self) -> None:
        if self.num_partitions < 1:
            raise ValueError("num_partitions must be >= 1")
        if not 0 <= self.lo < self.hi <= 1 << 64:
            raise ValueError("need 0 <= lo < hi <= 2**64")

    @property
    def width(self) -> int:
        return -(-(self.hi - self.lo) // self.num_partitions)

    def __call__(self, keys: np.ndarray) -> np.ndarray:
        w = self.width
        k = keys - np.uint64(self.lo) if self.lo else keys
        if w >= 1 << 64:
            return np.zeros(len(keys), np.int64)
        p = (k // np.uint64(w)).astype(np.int64)
        np.minimum(p, self.num_partitions - 1, out=p)
        return p


@dataclass(frozen=True)
class ModuloPartitioner:
    """``key mod num_partitions``: for small dense key spaces (isovalue indices,
    tile ids) where round-robin spreads the load."""

    num_partitions: int

    def __call__(self, keys: np.ndarray) -> np.ndarray:
        return (keys % np.uint64(self.num_partitions)).astype(np.int64)


# --------------------------------------------------------------------------- contexts


@dataclass
class TaskContext:
    """What a running map or reduce task can use.

    Attributes
    ----------
    step : str
        Name of the step.
    phase : str
        ``"map"`` or ``"reduce"``.
    task : int
        Split index (map) or partition index (reduce).
    attempt : int
        1 for the first attempt.
    output_dir : str
        Directory where reduce tasks may write files; it is published (renamed
        to the job's output) only when the whole job succeeds.
    scratch_dir : str
        Task-private temporary directory.
    memory : int
        Task memory budget in bytes.
    counters : dict
        Job-specific counters (name -> int or float), summed over tasks.
    """

    step: str
    phase: str
    task: int
    attempt: int
    output_dir: str
    scratch_dir: str
    memory: int
    counters: dict[str, float] = field(default_factory=dict)
    _progress: Callable[[int], None] | None = None

    def count(self, name: str, value: float = 1) -> None:
        """Add ``value`` to the job counter ``name``."""
        self.counters[name] = self.counters.get(name, 0) + value

    def advance(self, nbytes: int) -> None:
        """Report ``nbytes`` of this task's input as processed (for the progress bar)."""
        if self._progress is not None:
            self._progress(int(nbytes))


# --------------------------------------------------------------------------- steps and jobs

MapFn = Callable[[Any, TaskContext], Iterable[Batch]]
CombineFn = Callable[[Batch], Batch]
ReduceFn = Callable[[Iterator[Batch], TaskContext], Iterable[Batch]]


def choose_reducers(plan: PlanInfo, per_reducer_bytes: int | None = None) -> int:
    """Default reducer count: the user's, else enough that each reducer's share
    of the input sorts in memory within its budget (a third of it: the sort
    needs the data about 2.3 times), and at least one per worker."""
    if plan.reducers:
        return plan.reducers
    per = per_reducer_bytes or max(1, plan.memory // 3)
    return max(plan.workers, -(-plan.input_bytes // per), 1)


@dataclass
class Step:
    """One map/combine/partition/reduce step.

    Parameters
    ----------
    name : str
        Used in reports and progress.
    map : callable ``(split, ctx) -> Iterable[Batch]``
        Must be picklable (a module-level function or a picklable object).
    value_dtype : numpy.dtype
        Dtype of the values ``map`` emits (and ``combine`` returns).
    partitioner : callable ``(PlanInfo) -> Partitioner``
        Builds the partitioner once the engine knows the input size, worker
        count, memory budget and the user's ``--reducers``.
    reduce : callable ``(chunks, ctx) -> Iterable[Batch]``
        Receives the partition's batches in ascending key order.
    out_dtype : numpy.dtype, optional
        Dtype of the values ``reduce`` yields (needed when the step feeds a
        next step or its output is collected).
    combine : callable ``(Batch) -> Batch``, optional
        Map-side reduction of one partition's records of one map task (per
        spill). It must be associative with ``reduce``.
    combine_sorted : bool
        If true (default) ``combine`` receives its batch sorted by key
        (stable); if false, in emission order (for combines that scatter into
        a dense buffer, such as a z-buffer, and need no sort).
    map_only : bool
        No shuffle and no reduce (``partitioner``, ``reduce`` and ``combine``
        unused): the map's batches are the step's output. See
        :func:`map_only_step`.
    """

    name: str
    map: MapFn
    value_dtype: np.dtype
    partitioner: Callable[[PlanInfo], Partitioner] | None
    reduce: ReduceFn | None
    out_dtype: np.dtype | None = None
    combine: CombineFn | None = None
    combine_sorted: bool = True
    map_only: bool = False

    def __post_init__(self) -> None:
        self.value_dtype = np.dtype(self.value_dtype)
        if self.map_only:
            self.out_dtype = self.value_dtype
        elif self.partitioner is None or self.reduce is None:
            raise ValueError(f"step {self.name!r}: a partitioner and a reduce are needed "
                             "unless the step is map-only")
        if self.out_dtype is not None:
            self.out_dtype = np.dtype(self.out_dtype)


def map_only_step(name: str, map: MapFn, value_dtype: np.dtype) -> Step:
    """A step whose map tasks own their output: no shuffle, no reduce.

    For work where one map task already holds everything of its output (a
    slab's part of an isosurface): the map writes its files into
    ``ctx.output_dir`` (under temporary names, renamed when whole, since a
    failed task is run again) and the job's publish joins them. The batches
    the map yields (of ``value_dtype``, possibly none) are the step's output,
    one per map task in split order.
    """
    return Step(name, map, value_dtype, None, None, map_only=True)


@dataclass
class Job:
    """A chain of steps over one source.

    Parameters
    ----------
    name : str
    source : Source
        Splits of the first step.
    steps : list of Step
        Run in order; step ``i``'s reduce output is step ``i+1``'s map input.
    output : str, optional
        Final output path (file or directory). The engine gives reduce tasks a
        temporary ``output_dir`` and, when every task succeeded, calls
        ``publish(tmp_dir, output, result)`` which must make ``output`` appear
        whole (rename). The default renames ``tmp_dir`` to ``output``.
    publish : callable, optional
    collect : bool
        Return the last step's reduce output in ``JobResult.outputs``.
    output_kind : str
        What ``output`` is (``png``, ``ply``, ``soup``, ... or, for a directory,
        the job's name when empty): an existing ``output`` is replaced only when
        it is a previous output of this kind (:func:`mrviz.io.atomic.check_outputs`).
    overwrite : bool
        Replace whatever is at ``output`` (never one of the job's inputs).
    kernels : str
        The name of the recorded set of kernels this job compiles
        (:func:`mrviz.engines.kernel_cache.precompile`): on a cold numba cache the local
        engine compiles them in the workers its first tasks leave idle.
    """

    name: str
    source: Source
    steps: list[Step]
    output: str | None = None
    publish: Callable[[str, str, Any], None] | None = None
    collect: bool = False
    output_kind: str = ""
    overwrite: bool = False
    kernels: str = ""
