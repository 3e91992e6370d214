"""Imported by the local engine's fork server before it forks workers: loads
numpy, the engine's task code and its numba kernels (from numba's disk cache),
so each worker starts with them loaded instead of paying for it in its first
task."""

from __future__ import annotations

import numpy as np

import mrviz.engines.localfs  # noqa: F401  (the task code workers run)
from mrviz.kernels.sort import argsort_keys, gather, partition_scatter


def _warm() -> None:
    keys = np.arange(5000, 0, -1, dtype=np.uint64)
    vals = np.zeros(5000, np.dtype([("a", "<u8")]))
    argsort_keys(keys)
    gather(vals, np.arange(5000))
    partition_scatter(np.zeros(5000, np.int64), 2, keys, vals)


_warm()
