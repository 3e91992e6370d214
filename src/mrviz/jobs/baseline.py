"""The paper's baseline job (§5.1, Figure 4): what the engine itself costs.

Input: 64-byte records whose first 16 bytes are a random key. Map and reduce
pass records through; reducers write their partition sorted by the 16-byte
key. The engine key is the key's first 8 bytes (big-endian, so integer order is
byte order); a range partitioner over the whole 64-bit space makes partition
files ordered too; the rare records whose first 8 key bytes tie are ordered by
the other 8 in the reducer.

:func:`verify` checks, independently of the job's code, that nothing was lost
(record count and an order-independent checksum of input and output equal)
and that every partition is sorted and partitions are in key order.
"""

from __future__ import annotations

import glob
import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np

from mrviz.io.atomic import atomic_path
from mrviz.job import (
    Batch,
    ByteRangeSplit,
    Job,
    PlanInfo,
    RangePartitioner,
    RecordFileSource,
    Step,
    TaskContext,
    choose_reducers,
)

RECORD = np.dtype([("key_hi", ">u8"), ("key_lo", ">u8"), ("payload", "V48")])
assert RECORD.itemsize == 64

_MIX = np.array([0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9,
                 0xD6E8FEB86659FD93, 0xFF51AFD7ED558CCD, 0xC4CEB9FE1A85EC53,
                 0x2545F4914F6CDD1D, 0x94D049BB133111EB], np.uint64)


def checksum(records: np.ndarray) -> int:
    """Order-independent checksum of 64-byte records (sum of a per-record hash
    mod 2**64): equal for the same multiset of records, whatever their order.

    Parameters
    ----------
    records : numpy.ndarray, shape (n,), dtype RECORD
    """
    w = np.ascontiguousarray(records).view(np.uint64).reshape(-1, 8)
    with np.errstate(over="ignore"):
        h = (w * _MIX).sum(axis=1, dtype=np.uint64)
        h ^= h >> np.uint64(31)
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(29)
        return int(h.sum(dtype=np.uint64))


def generate(path: str, size: int, seed: int = 0, chunk: int = 64 << 20) -> int:
    """Write ``size`` bytes (rounded down to whole records) of random records.

    Returns
    -------
    int
        Records written.
    """
    n = size // RECORD.itemsize
    rng = np.random.default_rng(seed)
    per = max(1, chunk // RECORD.itemsize)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        for start in range(0, n, per):
            m = min(per, n - start)
            rng.integers(0, 2**64, (m, 8), dtype=np.uint64, endpoint=False).tofile(f)
    return n


def map_records(split: ByteRangeSplit, ctx: TaskContext):
    """Identity map: key = first 8 key bytes as a big-endian integer."""
    # one read per split when it fits a quarter of the budget: no re-buffering copy
    for chunk in split.chunks(ctx, chunk_bytes=max(16 << 20, ctx.memory // 4)):
        yield Batch(chunk["key_hi"].astype(np.uint64), chunk)


def _order_ties(values: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Order records whose 8-byte engine keys tie by the remaining key bytes."""
    tie = np.flatnonzero(keys[1:] == keys[:-1])
    if len(tie) == 0:
        return values
    values = values.copy()
    # segments of equal keys touched by a tie; each is tiny for random keys
    for lo in np.unique(np.searchsorted(keys, keys[tie], side="left")):
        hi = int(np.searchsorted(keys, keys[lo], side="right"))
        seg = values[lo:hi]
        values[lo:hi] = seg[np.argsort(seg["key_lo"], kind="stable")]
    return values


def reduce_write(chunks, ctx: TaskContext):
    """Identity reduce: write the partition, sorted by the full key, to a file."""
    path = os.path.join(ctx.output_dir, f"part-{ctx.task:05d}.bin")
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        for b in chunks:
            vals = _order_ties(b.values, b.keys)
            vals.tofile(f)
            ctx.count("output_records", len(vals))
            ctx.count("output_bytes", vals.nbytes)
    return ()


@dataclass(frozen=True)
class FullRange:
    """Partitioner factory: ranges of the whole 64-bit key space."""

    def __call__(self, plan: PlanInfo) -> RangePartitioner:
        return RangePartitioner(choose_reducers(plan))


def baseline_job(input_path: str, output: str, split_bytes: int | None = None) -> Job:
    """The baseline job over a file of 64-byte records."""
    source = RecordFileSource(input_path, RECORD, split_bytes)
    step = Step("identity", map_records, RECORD, FullRange(), reduce_write)
    return Job("baseline", source, [step], output=output)


def verify(input_path: str, output_dir: str, chunk: int = 64 << 20) -> dict[str, Any]:
    """Check the baseline output against its input, reading both again.

    Returns
    -------
    dict
        ``records_in``, ``records_out``, ``checksum_in``, ``checksum_out``,
        ``sorted`` (each partition sorted by the 16-byte key and partitions in
        key order), ``ok``.
    """
    per = max(1, chunk // RECORD.itemsize)

    def scan(path: str, state: dict) -> None:
        total = os.path.getsize(path) // RECORD.itemsize
        for start in range(0, total, per):
            c = np.fromfile(path, RECORD, min(per, total - start), offset=start * RECORD.itemsize)
            state["n"] += len(c)
            state["sum"] = (state["sum"] + checksum(c)) % (1 << 64)
            if state.get("check_order") and len(c):
                hi = c["key_hi"].astype(np.uint64)
                lo = c["key_lo"].astype(np.uint64)
                prev = state.get("last")
                if prev is not None and (int(hi[0]), int(lo[0])) < prev:
                    state["sorted"] = False
                bad = (hi[1:] < hi[:-1]) | ((hi[1:] == hi[:-1]) & (lo[1:] < lo[:-1]))
                if bad.any():
                    state["sorted"] = False
                state["last"] = (int(hi[-1]), int(lo[-1]))

    inp = {"n": 0, "sum": 0}
    scan(input_path, inp)
    out = {"n": 0, "sum": 0, "check_order": True, "sorted": True}
    for part in sorted(glob.glob(os.path.join(output_dir, "part-*.bin"))):
        scan(part, out)  # "last" carries over: partitions must follow each other in order
    ok = inp["n"] == out["n"] and inp["sum"] == out["sum"] and out["sorted"]
    return {"records_in": inp["n"], "records_out": out["n"], "checksum_in": f"{inp['sum']:016x}",
            "checksum_out": f"{out['sum']:016x}", "sorted": out["sorted"], "ok": ok}


def figure4_row(result, input_bytes: int) -> dict[str, Any]:
    """The paper's Figure 4 row from a job report.

    Map / shuffle / reduce times are mean task times as in the paper (shuffle:
    a reduce task fetching and sorting its partition; reduce: the rest of it,
    writing the output); total is the job's wall time; I/O rate counts every
    disk byte read and written (map outputs and spills included) over total.
    """
    rep = result.report
    step = rep["steps"][0]
    m, r = step["map"], step["reduce"]
    nred = max(1, r["tasks"])
    io = rep["disk_read"] + rep["disk_written"] + result.counters.get("output_bytes", 0)
    total = rep["wall"]
    return {
        "data_size": input_bytes,
        "maps": step["maps"],
        "reducers": step["reducers"],
        "map_time": m["mean_task_wall"],
        "shuffle_time": (r["fetch_time"] + r["sort_time"]) / nred,
        "reduce_time": r["reduce_time"] / nred,
        "map_phase": m["wall"],
        "reduce_phase": r["wall"],
        "total_time": total,
        "io_rate": io / total,
        "data_rate": input_bytes / total,
        "peak_rss": rep.get("peak_rss"),
    }


@contextmanager
def generated_input(size: int | None, seed: int, tmp_dir: str | None) -> Iterator[str]:
    """A generated input file of ``size`` bytes of records in ``tmp_dir``
    (default ``$MRVIZ_TMPDIR`` or the system's), removed on exit."""
    import tempfile

    from mrviz.errors import InputError

    if not size:
        raise InputError("baseline: give --input FILE or --size SIZE")
    tmp_dir = tmp_dir or os.environ.get("MRVIZ_TMPDIR") or tempfile.gettempdir()
    free = shutil.disk_usage(tmp_dir).free
    if 2 * size > free:  # the generated input, then the job's map output as large
        raise InputError(f"{tmp_dir}: {free >> 20} MiB free, but a {size >> 20} MiB "
                         f"baseline needs {2 * size >> 20} MiB there (input and map "
                         "output); set MRVIZ_TMPDIR to a larger disk")
    path = os.path.join(tmp_dir, f"mrviz-baseline-{os.getpid()}-{size}.bin")
    try:
        try:
            generate(path, size, seed)
        except OSError as e:  # the disk filled up meanwhile (atomic_path removed the rest)
            raise InputError(f"{tmp_dir}: cannot write the baseline input "
                             f"({e.strerror or e})") from None
        yield path
    finally:
        if os.path.exists(path):
            os.remove(path)
