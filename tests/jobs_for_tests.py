"""Small picklable jobs for the engine tests (module level so worker processes
and Spark executors can import them)."""

from __future__ import annotations

import os
import signal
from dataclasses import dataclass

import numpy as np

from mrviz.job import (
    Batch,
    Job,
    ListSource,
    RangePartitioner,
    Step,
    choose_reducers,
    segment_starts,
)

VAL = np.dtype([("v", "<i8"), ("src", "<i4"), ("seq", "<i4")])
SUM = np.dtype([("v", "<i8")])


@dataclass(frozen=True)
class RandomSplit:
    """A split that generates ``n`` records with keys in ``[0, key_range)``."""

    index: int
    n: int
    key_range: int
    fail_dir: str = ""  # marker files for fault injection
    fail_mode: str = ""  # "", "raise", "kill", "always", "input"

    @property
    def nbytes(self) -> int:
        return self.n * (8 + VAL.itemsize)


def records(split: RandomSplit) -> Batch:
    rng = np.random.default_rng(1000 + split.index)
    keys = rng.integers(0, split.key_range, split.n).astype(np.uint64)
    v = np.zeros(split.n, VAL)
    v["v"] = rng.integers(-50, 100, split.n)
    v["src"] = split.index
    v["seq"] = np.arange(split.n)
    return Batch(keys, v)


def _inject(split: RandomSplit, phase: str) -> None:
    if not split.fail_dir:
        return
    with open(os.path.join(split.fail_dir, f"{phase}-attempts-{split.index}"), "a") as f:
        f.write("x")
    if split.fail_mode == "always":
        raise RuntimeError(f"injected failure in split {split.index}")
    if split.fail_mode == "input" and split.index == 1:
        from mrviz.errors import InputError

        raise InputError(f"split {split.index}: injected bad input")
    marker = os.path.join(split.fail_dir, f"{phase}-failed-{split.index}")
    if split.index == 1 and not os.path.exists(marker):
        open(marker, "w").close()
        if split.fail_mode == "raise":
            raise RuntimeError("injected first-attempt failure")
        if split.fail_mode == "kill":
            os.kill(os.getpid(), signal.SIGKILL)


def map_records(split: RandomSplit, ctx) -> object:
    """Emit the split's records in three batches."""
    _inject(split, "map")
    b = records(split)
    for part in np.array_split(np.arange(len(b)), 3):
        yield b.take(part)
        ctx.advance(split.nbytes // 3)


def identity_reduce(chunks, ctx):
    """Pass records through in the order the engine delivers them."""
    yield from chunks


def sum_combine(b: Batch) -> Batch:
    st = segment_starts(b.keys)
    out = np.zeros(len(st), VAL)
    out["v"] = np.add.reduceat(b.values["v"], st)
    return Batch(b.keys[st], out)


def sum_reduce(chunks, ctx):
    for b in chunks:
        st = segment_starts(b.keys)
        out = np.zeros(len(st), SUM)
        out["v"] = np.add.reduceat(b.values["v"], st)
        ctx.count("groups", len(st))
        yield Batch(b.keys[st], out)


@dataclass(frozen=True)
class KeyRange:
    """Partitioner factory: ``reducers`` (or the engine's choice) ranges of [0, hi)."""

    hi: int
    reducers: int | None = None

    def __call__(self, plan):
        n = self.reducers or choose_reducers(plan, 1 << 20)
        return RangePartitioner(n, 0, self.hi)


@dataclass(frozen=True)
class FailingReduce:
    """Identity reduce whose partition 0 fails its first attempt."""

    fail_dir: str

    def __call__(self, chunks, ctx):
        marker = os.path.join(self.fail_dir, f"reduce-failed-{ctx.task}")
        if ctx.task == 0 and not os.path.exists(marker):
            open(marker, "w").close()
            raise RuntimeError("injected reduce failure")
        yield from chunks


def splits(n_splits=4, n=3000, key_range=500, **kw) -> list[RandomSplit]:
    return [RandomSplit(i, n, key_range, **kw) for i in range(n_splits)]


def sum_job(n_splits=4, n=3000, key_range=500, reducers=3, combine=True) -> Job:
    step = Step("sum", map_records, VAL, KeyRange(key_range, reducers), sum_reduce, SUM,
                sum_combine if combine else None)
    return Job("sum", ListSource(splits(n_splits, n, key_range)), [step], collect=True)


def identity_job(split_list, reducers=3, key_range=500, reduce=identity_reduce, output=None):
    step = Step("identity", map_records, VAL, KeyRange(key_range, reducers), reduce, VAL)
    return Job("identity", ListSource(split_list), [step], collect=True, output=output)


def to_sum_map(split, ctx):
    """Second step of a chain: re-key the first step's sums by key // 10."""
    for b in split.batches():
        v = np.zeros(len(b), VAL)
        v["v"] = b.values["v"]
        yield Batch(b.keys // np.uint64(10), v)


def chain_job(key_range=500) -> Job:
    s1 = Step("sum", map_records, VAL, KeyRange(key_range, 3), sum_reduce, SUM, sum_combine)
    s2 = Step("coarse", to_sum_map, VAL, KeyRange(key_range // 10, 2), sum_reduce, SUM,
              sum_combine)
    return Job("chain", ListSource(splits(4, 3000, key_range)), [s1, s2], collect=True)


BIG = np.dtype([("v", ">i8"), ("src", ">i4"), ("seq", ">u4")])


def map_big_endian(split: RandomSplit, ctx):
    """Like map_records, with big-endian value fields (bytes must survive)."""
    for b in map_records(split, ctx):
        yield Batch(b.keys, b.values.astype(BIG))


def big_endian_job(split_list, reducers=2, key_range=500):
    step = Step("be", map_big_endian, BIG, KeyRange(key_range, reducers), identity_reduce, BIG)
    return Job("be", ListSource(split_list), [step], collect=True)


@dataclass(frozen=True)
class SleepMap:
    seconds: float

    def __call__(self, split, ctx):
        import time

        time.sleep(self.seconds)
        yield from map_records(split, ctx)


def sleep_job(n_splits=4, seconds=0.5):
    step = Step("sleep", SleepMap(seconds), VAL, KeyRange(500, 2), identity_reduce, VAL)
    return Job("sleep", ListSource(splits(n_splits, 100)), [step], collect=True)


@dataclass(frozen=True)
class Hang:
    """Announces ``phase`` by creating ``flag_dir/PHASE`` (first task only) and
    then waits to be signalled; other phases pass straight through."""

    phase: str
    flag_dir: str

    def hang(self, phase: str) -> None:
        import time

        if phase != self.phase:
            return
        flag = os.path.join(self.flag_dir, phase)
        with open(flag + ".tmp", "w") as f:
            f.write(str(os.getpid()))
        os.replace(flag + ".tmp", flag)
        time.sleep(120)


@dataclass(frozen=True)
class HangMap:
    hang: Hang

    def __call__(self, split, ctx):
        if split.index == 0:
            self.hang.hang("map")
        yield from map_records(split, ctx)


@dataclass(frozen=True)
class HangReduce:
    hang: Hang

    def __call__(self, chunks, ctx):
        # write a partial output first: it must not survive the signal
        with open(os.path.join(ctx.output_dir, f"part-{ctx.task}"), "w") as f:
            f.write("partial")
        if ctx.task == 0:
            self.hang.hang("reduce")
        yield from chunks


@dataclass(frozen=True)
class HangPublish:
    hang: Hang

    def __call__(self, tmp_dir, final, result):
        from mrviz.io.atomic import publish

        self.hang.hang("publish")
        publish(tmp_dir, final)


def hang_job(phase: str, flag_dir: str, output: str) -> Job:
    """A job that stops in ``phase`` (map, reduce or publish) until signalled."""
    h = Hang(phase, flag_dir)
    step = Step("hang", HangMap(h), VAL, KeyRange(500, 2), HangReduce(h), VAL)
    return Job("hang", ListSource(splits(4, 1000)), [step], output=output,
               publish=HangPublish(h))


@dataclass(frozen=True)
class TimedMap:
    """map_records that appends ``start end`` (time.time) of each task to a file."""

    log_dir: str

    def __call__(self, split, ctx):
        import time

        t0 = time.time()
        time.sleep(0.2)
        yield from map_records(split, ctx)
        with open(os.path.join(self.log_dir, f"task-{split.index}"), "w") as f:
            f.write(f"{t0} {time.time()}")


def timed_job(log_dir: str, n_splits: int = 4) -> Job:
    step = Step("timed", TimedMap(log_dir), VAL, KeyRange(500, 2), identity_reduce, VAL)
    return Job("timed", ListSource(splits(n_splits, 100)), [step], collect=True)


@dataclass(frozen=True)
class Pause:
    """The first task to reach ``phase`` writes ``flag_dir/PHASE`` (its pid) and
    pauses ``seconds`` (time for a test to kill its process); every later
    attempt passes straight through."""

    phase: str
    flag_dir: str
    seconds: float = 20.0

    def __call__(self, phase: str) -> None:
        import time

        flag = os.path.join(self.flag_dir, phase)
        if phase != self.phase or os.path.exists(flag):
            return
        try:
            fd = os.open(flag + ".tmp", os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            return
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        os.replace(flag + ".tmp", flag)
        time.sleep(self.seconds)


@dataclass(frozen=True)
class PauseMap:
    pause: Pause

    def __call__(self, split, ctx):
        self.pause("map")
        yield from map_records(split, ctx)


@dataclass(frozen=True)
class PauseReduce:
    pause: Pause

    def __call__(self, chunks, ctx):
        self.pause("reduce")
        yield from chunks


def pause_job(phase: str, flag_dir: str, output: str | None = None, n: int = 20000) -> Job:
    """identity_job over 4 splits whose first map (or reduce) task pauses."""
    p = Pause(phase, flag_dir)
    step = Step("identity", PauseMap(p), VAL, KeyRange(500, 2), PauseReduce(p), VAL)
    return Job("identity", ListSource(splits(4, n)), [step], collect=True, output=output)


@dataclass(frozen=True)
class WhereSplit:
    """A split whose map task writes where it ran: its process id, working
    directory and ``$MRVIZ_TEST_MARK``, to ``log_dir/where-INDEX``."""

    index: int
    log_dir: str

    @property
    def nbytes(self) -> int:
        return 1


def map_where(split: WhereSplit, ctx):
    with open(os.path.join(split.log_dir, f"where-{split.index}"), "w") as f:
        f.write(f"{os.getpid()}\n{os.getcwd()}\n{os.environ.get('MRVIZ_TEST_MARK', '')}\n")
    yield Batch(np.array([split.index], np.uint64), np.zeros(1, SUM))


def where_job(log_dir: str, n_splits: int = 2) -> Job:
    step = Step("where", map_where, SUM, KeyRange(8, 1), identity_reduce, SUM)
    return Job("where", ListSource([WhereSplit(i, log_dir) for i in range(n_splits)]), [step],
               collect=True)
