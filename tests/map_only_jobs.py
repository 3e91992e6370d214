"""Picklable map-only jobs for tests/test_map_only.py (module level, so worker
processes and Spark executors can import them)."""

from __future__ import annotations

import os

from mrviz.io.atomic import atomic_path
from mrviz.job import Job, ListSource, Step, map_only_step

import jobs_for_tests as J


def own_output_map(split: J.RandomSplit, ctx):
    """Write this split's records to its own file in the output directory and
    yield them too (the step's output)."""
    for b in J.map_records(split, ctx):
        path = os.path.join(ctx.output_dir, f"part-{split.index:05d}-{int(b.keys[0])}.bin")
        with atomic_path(path) as tmp:
            b.values.tofile(tmp)
        ctx.count("parts", 1)
        yield b


def map_only_job(split_list, output=None) -> Job:
    step = map_only_step("own", own_output_map, J.VAL)
    return Job("own", ListSource(split_list), [step], collect=True, output=output)


def map_only_then_sum_job(key_range=500) -> Job:
    s1 = map_only_step("own", J.map_records, J.VAL)
    s2 = Step("sum", J.to_sum_map, J.VAL, J.KeyRange(key_range // 10, 2), J.sum_reduce, J.SUM,
              J.sum_combine)
    return Job("own-sum", ListSource(J.splits(4, 3000, key_range)), [s1, s2], collect=True)


def sum_then_map_only_job(key_range=500) -> Job:
    s1 = Step("sum", J.map_records, J.VAL, J.KeyRange(key_range, 3), J.sum_reduce, J.SUM,
              J.sum_combine)
    s2 = map_only_step("coarse", J.to_sum_map, J.VAL)
    return Job("sum-own", ListSource(J.splits(4, 3000, key_range)), [s1, s2], collect=True)
