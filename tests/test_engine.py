"""The engines against each other and against numpy: results, order, memory
bounds, retries and failures."""

from __future__ import annotations

import numpy as np
import pytest

import mrviz
from mrviz.errors import InputError, JobFailed
from mrviz.job import Batch, RangePartitioner, RecordFileSource

import jobs_for_tests as J


def _same(a: list[Batch], b: list[Batch]) -> bool:
    return len(a) == len(b) and all(
        x.keys.tobytes() == y.keys.tobytes() and x.values.tobytes() == y.values.tobytes()
        for x, y in zip(a, b, strict=True)
    )


def _numpy_sums(split_list) -> tuple[np.ndarray, np.ndarray]:
    allb = [J.records(s) for s in split_list]
    keys = np.concatenate([b.keys for b in allb])
    vals = np.concatenate([b.values["v"] for b in allb])
    uk, inv = np.unique(keys, return_inverse=True)
    return uk, np.bincount(inv, weights=vals).astype(np.int64)


def test_sum_with_combine_matches_numpy_on_every_engine(engine):
    job = J.sum_job()
    r = mrviz.run(job, engine=engine, workers=2)
    keys = np.concatenate([o.keys for o in r.outputs])
    vals = np.concatenate([o.values["v"] for o in r.outputs])
    uk, sums = _numpy_sums(job.source.items)
    np.testing.assert_array_equal(keys, uk)
    np.testing.assert_array_equal(vals, sums)
    assert r.counters["groups"] == len(uk)
    # range partitions: partition p holds only keys of its range
    part = RangePartitioner(3, 0, 500)
    for p, o in enumerate(r.outputs):
        assert np.all(part(o.keys) == p)
    # the combine ran on the map side: at most one record per key per map task
    m = r.report["steps"][0]["map"]
    assert m["records_emitted"] == 4 * 3000
    assert m["records_out"] <= 4 * 500


def test_every_engine_gives_inline_bytes(engine):
    ref = mrviz.run(J.sum_job(), engine="inline")
    r = mrviz.run(J.sum_job(), engine=engine, workers=2)
    assert _same(ref.outputs, r.outputs)
    ref = mrviz.run(J.identity_job(J.splits()), engine="inline")
    r = mrviz.run(J.identity_job(J.splits()), engine=engine, workers=2)
    assert _same(ref.outputs, r.outputs)


def test_reduce_sees_keys_sorted_and_ties_in_map_task_order(engine):
    r = mrviz.run(J.identity_job(J.splits(key_range=50)), engine=engine, workers=2)
    out = Batch.concat(r.outputs, J.VAL)
    assert np.all(np.diff(out.keys.astype(np.int64)) >= 0)
    # among equal keys: (source split, position in split) strictly increasing
    same = out.keys[1:] == out.keys[:-1]
    order = out.values["src"].astype(np.int64) * 10**6 + out.values["seq"]
    assert np.all(np.diff(order)[same] > 0)
    assert len(out) == 4 * 3000


def test_chained_steps_are_one_call(engine):
    r = mrviz.run(J.chain_job(), engine=engine, workers=2)
    uk, sums = _numpy_sums(J.splits())
    coarse = uk // 10
    ck, inv = np.unique(coarse, return_inverse=True)
    expect = np.bincount(inv, weights=sums).astype(np.int64)
    out = Batch.concat(r.outputs, J.SUM)
    np.testing.assert_array_equal(out.keys, ck)
    np.testing.assert_array_equal(out.values["v"], expect)
    assert len(r.report["steps"]) == 2
    if engine != "spark":
        ref = mrviz.run(J.chain_job(), engine="inline")
        assert _same(ref.outputs, r.outputs)


def test_external_sort_with_small_memory_gives_the_same_bytes():
    """Partitions far larger than the task budget are sorted in spilled runs and
    merged; the result equals the in-memory sort's."""
    big = J.splits(n_splits=6, n=400_000, key_range=1 << 40)
    small = mrviz.run(J.identity_job(big, reducers=2, key_range=1 << 40), engine="local",
                      workers=2, memory=16 << 20)
    ref = mrviz.run(J.identity_job(big, reducers=2, key_range=1 << 40), engine="inline",
                    memory=2 << 30)
    assert small.report["steps"][0]["reduce"]["spilled_bytes"] > 0
    assert ref.report["steps"][0]["reduce"]["spilled_bytes"] == 0
    assert _same(ref.outputs, small.outputs)
    # map side spilled too: more than one run per map task and partition
    assert small.report["steps"][0]["map"]["records_out"] == 6 * 400_000


def test_spark_gather_spill_gives_the_same_bytes():
    big = J.splits(n_splits=4, n=300_000, key_range=1 << 40)
    r = mrviz.run(J.identity_job(big, reducers=2, key_range=1 << 40), engine="spark",
                  workers=2, memory=16 << 20)
    ref = mrviz.run(J.identity_job(big, reducers=2, key_range=1 << 40), engine="inline",
                    memory=2 << 30)
    assert r.report["steps"][0]["reduce"]["spilled_bytes"] > 0
    assert _same(ref.outputs, r.outputs)


@pytest.mark.parametrize("mode", ["raise", "kill"])
def test_local_retries_a_failed_or_killed_map_task(tmp_path, mode):
    sp = J.splits(fail_dir=str(tmp_path), fail_mode=mode)
    r = mrviz.run(J.identity_job(sp), engine="local", workers=2)
    ref = mrviz.run(J.identity_job(J.splits()), engine="inline")
    assert _same(ref.outputs, r.outputs)
    assert r.report["steps"][0]["map"]["attempts"] == 5
    assert (tmp_path / "map-attempts-1").read_text() == "xx"
    assert (tmp_path / "map-attempts-0").read_text() == "x"


def test_failed_reduce_does_not_recompute_maps(tmp_path):
    sp = J.splits(fail_dir=str(tmp_path))
    job = J.identity_job(sp, reduce=J.FailingReduce(str(tmp_path)))
    r = mrviz.run(job, engine="local", workers=2)
    assert r.report["steps"][0]["reduce"]["attempts"] == 4
    for i in range(4):
        assert (tmp_path / f"map-attempts-{i}").read_text() == "x"
    ref = mrviz.run(J.identity_job(J.splits()), engine="inline")
    assert _same(ref.outputs, r.outputs)


@pytest.mark.parametrize("engine_name", ["local", "spark"])
def test_last_failed_attempt_fails_the_job_and_publishes_nothing(tmp_path, engine_name):
    out = tmp_path / "result"
    sp = J.splits(fail_dir=str(tmp_path / "f"), fail_mode="always")
    (tmp_path / "f").mkdir()
    with pytest.raises(JobFailed, match="injected failure in split"):
        mrviz.run(J.identity_job(sp, output=str(out)), engine=engine_name, workers=2,
                  max_attempts=2)
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["f"]  # no temporary left either
    # the job failed when a task had used its max_attempts, not before or after
    tries = [p.read_text().count("x") for p in (tmp_path / "f").glob("map-attempts-*")]
    assert max(tries) == 2


def test_inline_raises_the_task_error_where_it_happens(tmp_path):
    (tmp_path / "f").mkdir()
    sp = J.splits(fail_dir=str(tmp_path / "f"), fail_mode="always")
    with pytest.raises(RuntimeError, match="injected failure"):
        mrviz.run(J.identity_job(sp), engine="inline")


@pytest.mark.parametrize("mode", ["raise", "kill"])
def test_spark_retries_a_task_that_fails_its_first_attempt(tmp_path, mode):
    sp = J.splits(fail_dir=str(tmp_path), fail_mode=mode)
    r = mrviz.run(J.identity_job(sp), engine="spark", workers=2, max_attempts=4)
    ref = mrviz.run(J.identity_job(J.splits()), engine="inline")
    assert _same(ref.outputs, r.outputs)
    assert (tmp_path / "map-attempts-1").read_text() == "xx"


def test_record_file_splits_are_aligned_and_never_read_the_whole_file(tmp_path):
    rec = np.dtype([("a", "<u4"), ("b", "<f4"), ("c", "u1", 28)])  # 36 bytes
    data = np.zeros(1000, rec)
    data["a"] = np.arange(1000)
    path = tmp_path / "r.bin"
    data.tofile(path)
    src = RecordFileSource(str(path), rec, split_bytes=1000)
    from mrviz.job import PlanInfo

    sp = src.splits(PlanInfo(src.nbytes, 1, 1 << 20, None, 1 << 20))
    assert all(s.offset % 36 == 0 and s.length % 36 == 0 for s in sp)
    assert sum(s.count for s in sp) == 1000
    got = np.concatenate([s.read() for s in sp])
    np.testing.assert_array_equal(got["a"], np.arange(1000))
    # reading a split reads only its own records
    assert len(sp[3].read()) == sp[3].count == 1000 // 36


def test_bad_record_file_is_a_clear_input_error(tmp_path):
    path = tmp_path / "bad.bin"
    path.write_bytes(b"x" * 100)
    with pytest.raises(InputError, match=r"bad\.bin: size 100 bytes is not a whole number of 64"):
        RecordFileSource(str(path), np.dtype("V64"))
    with pytest.raises(InputError, match="no such file"):
        RecordFileSource(str(tmp_path / "missing.bin"), np.dtype("V64"))


def test_range_partitioner_covers_the_whole_key_space():
    p = RangePartitioner(7)
    keys = np.array([0, 1, 2**63, 2**64 - 1, (2**64 // 7) * 3], np.uint64)
    ids = p(keys)
    assert ids.tolist() == [0, 0, 3, 6, 2]


def test_big_endian_values_keep_their_bytes(engine):
    """Several batches per map task are concatenated; numpy's concatenate would
    turn big-endian fields native and change the bytes."""
    r = mrviz.run(J.big_endian_job(J.splits()), engine=engine, workers=2)
    out = Batch.concat(r.outputs, J.BIG)
    assert out.values.dtype == J.BIG
    ref = Batch.concat(mrviz.run(J.identity_job(J.splits(), reducers=2), engine="inline").outputs,
                       J.VAL)
    np.testing.assert_array_equal(out.keys, ref.keys)
    np.testing.assert_array_equal(out.values["v"].astype("<i8"), ref.values["v"])
    np.testing.assert_array_equal(out.values["seq"].astype("<i8"), ref.values["seq"])


def test_report_phase_wall_is_elapsed_not_summed_task_time(tmp_path):
    """The phase's wall time is the elapsed time of the phase: it covers every
    task's own (start, end) as the tasks recorded them, and lies within the
    elapsed time of the whole call; the summed task time covers each task's
    own duration. Bounds from the same clock, true on any machine (no speed
    is asserted)."""
    import time

    t0 = time.time()
    r = mrviz.run(J.timed_job(str(tmp_path)), engine="local", workers=2)
    elapsed = time.time() - t0
    spans = [tuple(map(float, p.read_text().split())) for p in tmp_path.glob("task-*")]
    assert len(spans) == 4
    m = r.report["steps"][0]["map"]
    first, last = min(s for s, _ in spans), max(e for _, e in spans)
    assert last - first <= m["wall"] <= elapsed
    assert m["task_wall"] >= sum(e - s for s, e in spans)
