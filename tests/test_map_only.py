"""Map-only steps (no shuffle, no reduce) on every engine: outputs against numpy,
files the map tasks write, chaining both ways, retries."""

from __future__ import annotations

import os

import map_only_jobs as M
import numpy as np
import pytest

import mrviz
from mrviz.job import Batch, map_only_step

import jobs_for_tests as J


def test_map_only_output_is_each_map_tasks_batches_in_split_order(engine, tmp_path):
    out = tmp_path / "out"
    split_list = J.splits(n_splits=3, n=900)
    r = mrviz.run(M.map_only_job(split_list, str(out)), engine=engine, workers=2)
    assert len(r.outputs) == 3
    for s, o in zip(split_list, r.outputs, strict=True):
        want = J.records(s)  # numpy, not the engine: emission order, untouched
        assert o.keys.tobytes() == want.keys.tobytes()
        assert o.values.tobytes() == want.values.tobytes()
    # the files the map tasks wrote were published with the output
    names = sorted(n for n in os.listdir(out) if n.startswith("part-"))
    assert len(names) == 9 and r.counters["parts"] == 9
    first = [n for n in names if n.startswith("part-00000-")]
    got = np.concatenate([np.fromfile(out / n, J.VAL) for n in first])
    want = J.records(split_list[0]).values
    np.testing.assert_array_equal(np.sort(got["seq"]), want["seq"])
    assert got["v"].sum() == want["v"].sum()
    step = r.report["steps"][0]
    assert step["reducers"] == 0 and step["reduce"]["tasks"] == 0
    assert step["map"]["records_out"] == 2700


def test_map_only_gives_the_same_bytes_on_every_engine(engine):
    ref = mrviz.run(M.map_only_job(J.splits()), engine="inline")
    r = mrviz.run(M.map_only_job(J.splits()), engine=engine, workers=2)
    assert [o.values.tobytes() for o in r.outputs] == [o.values.tobytes() for o in ref.outputs]


def _sums(key_div: int):
    allb = [J.records(s) for s in J.splits(4, 3000, 500)]
    keys = np.concatenate([b.keys for b in allb]) // np.uint64(key_div)
    vals = np.concatenate([b.values["v"] for b in allb])
    uk, inv = np.unique(keys, return_inverse=True)
    return uk, np.bincount(inv, weights=vals).astype(np.int64)


def test_map_only_step_feeds_a_shuffled_step(engine):
    r = mrviz.run(M.map_only_then_sum_job(), engine=engine, workers=2)
    uk, sums = _sums(10)
    out = Batch.concat(r.outputs, J.SUM)
    np.testing.assert_array_equal(out.keys, uk)
    np.testing.assert_array_equal(out.values["v"], sums)
    assert [s["reducers"] for s in r.report["steps"]] == [0, 2]


def test_shuffled_step_feeds_a_map_only_step(engine):
    r = mrviz.run(M.sum_then_map_only_job(), engine=engine, workers=2)
    # step 1 sums per key (3 range partitions); step 2 only re-keys each
    # partition's sums by key // 10, in place
    uk, sums = _sums(1)
    assert len(r.outputs) == 3
    out = Batch.concat(r.outputs, J.VAL)
    np.testing.assert_array_equal(out.keys, uk // np.uint64(10))
    np.testing.assert_array_equal(out.values["v"], sums)


def test_a_failed_map_only_task_is_retried(tmp_path):
    fails = tmp_path / "fails"
    fails.mkdir()
    split_list = J.splits(n_splits=3, n=300, fail_dir=str(fails), fail_mode="raise")
    r = mrviz.run(M.map_only_job(split_list, str(tmp_path / "out")), engine="local", workers=2)
    assert r.report["steps"][0]["map"]["attempts"] == 4
    assert len([n for n in os.listdir(tmp_path / "out") if n.startswith("part-")]) == 9


def test_map_only_step_needs_no_partitioner_but_others_do():
    assert map_only_step("m", J.map_records, J.VAL).out_dtype == J.VAL
    with pytest.raises(ValueError, match="partitioner"):
        mrviz.job.Step("s", J.map_records, J.VAL, None, None)
