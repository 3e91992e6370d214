"""The engine's sort kernels against numpy's stable sort."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mrviz.kernels.sort import (
    argsort_keys,
    gather,
    partition_scatter,
    partition_scatter_batches,
)


@pytest.mark.parametrize("n, lo, hi", [(0, 0, 1), (1, 0, 1), (5000, 0, 7), (100_000, 0, 2**64),
                                       (70_000, 2**63, 2**63 + 2**40), (50_000, 0, 2**20)])
def test_argsort_keys_is_numpys_stable_order(n, lo, hi):
    rng = np.random.default_rng(n)
    keys = rng.integers(lo, hi, n, dtype=np.uint64, endpoint=False) if hi <= 2**63 else (
        rng.integers(0, 2**63, n, dtype=np.uint64) * np.uint64(2) + np.uint64(lo))
    if n > 10:
        keys[::5] = keys[3]  # long runs of ties
        keys[1] = np.uint64(2**64 - 1) if hi == 2**64 else keys[1]
    sk, order = argsort_keys(keys)
    ref = np.argsort(keys, kind="stable")
    np.testing.assert_array_equal(order, ref)
    np.testing.assert_array_equal(sk, keys[ref])


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, 2**64 - 1), max_size=300), st.integers(0, 63))
def test_argsort_keys_property(values, shift):
    keys = (np.array(values, dtype=np.uint64) >> np.uint64(shift)) if values else np.zeros(
        0, np.uint64)
    sk, order = argsort_keys(keys)
    np.testing.assert_array_equal(order, np.argsort(keys, kind="stable"))


def test_gather_and_partition_scatter_match_numpy():
    rng = np.random.default_rng(0)
    dt = np.dtype([("a", ">u8"), ("b", "<f4"), ("c", "u1", 12)])  # 24 bytes, odd fields
    v = np.zeros(20_000, dt)
    v["a"] = rng.integers(0, 2**60, len(v))
    v["b"] = rng.random(len(v))
    v["c"] = rng.integers(0, 255, (len(v), 12))
    perm = rng.permutation(len(v))
    assert gather(v, perm).tobytes() == v[perm].tobytes()
    pid = rng.integers(0, 7, len(v))
    keys = rng.integers(0, 2**63, len(v)).astype(np.uint64)
    ko, vo, bounds = partition_scatter(pid, 7, keys, v)
    ref = np.argsort(pid, kind="stable")
    assert vo.tobytes() == v[ref].tobytes()
    np.testing.assert_array_equal(ko, keys[ref])
    np.testing.assert_array_equal(np.diff(bounds), np.bincount(pid, minlength=7))


def test_partition_scatter_of_batches_equals_numpy_of_their_concatenation():
    rng = np.random.default_rng(1)
    dt = np.dtype([("a", ">u8"), ("b", "<f4"), ("c", "u1", 12)])
    sizes = [0, 1, 5000, 0, 12_345, 7]
    vals, keys, pids = [], [], []
    for n in sizes:
        v = np.zeros(n, dt)
        v["a"] = rng.integers(0, 2**60, n)
        v["b"] = rng.random(n)
        v["c"] = rng.integers(0, 255, (n, 12))
        vals.append(v)
        keys.append(rng.integers(0, 2**63, n).astype(np.uint64))
        pids.append(rng.integers(0, 5, n))
    ko, vo, bounds = partition_scatter_batches(pids, 5, keys, vals)
    v = np.empty(sum(sizes), dt)  # not np.concatenate: it makes ">u8" native-endian
    np.concatenate([x.view(np.uint8).reshape(-1, dt.itemsize) for x in vals],
                   out=v.view(np.uint8).reshape(-1, dt.itemsize))
    k, pid = np.concatenate(keys), np.concatenate(pids)
    ref = np.argsort(pid, kind="stable")  # partition order, input order within one
    assert vo.tobytes() == v[ref].tobytes()
    np.testing.assert_array_equal(ko, k[ref])
    np.testing.assert_array_equal(np.diff(bounds), np.bincount(pid, minlength=5))
