"""Imported by the local engine's fork server before it forks workers: loads
numpy, the engine's task code and its numba kernels (from numba's disk cache),
so each worker starts with them loaded instead of paying for it in its first
task. (What else warms a process is in :mod:`mrviz.engines.kernel_cache`.)"""

from __future__ import annotations

import sys

import numpy as np


def _numba_without_blas_probe() -> None:
    """Load numba's array-math registry without its BLAS probe.

    When numba first compiles or loads a kernel it imports
    ``numba.np.arraymath``, whose ``_check_blas()`` imports
    ``scipy.linalg.cython_blas`` only to see whether scipy is there (about
    0.3 s of scipy import, the largest part of a worker's start-up). mrviz does
    not depend on scipy; here the probe finds it missing, exactly as on an
    install without scipy (numba then uses its own inner-product loop where it
    would call BLAS). ``np.dot`` and ``np.linalg`` in a kernel still work: numba
    imports scipy when it compiles them.
    """
    blas = "scipy.linalg.cython_blas"
    if blas in sys.modules:
        return
    sys.modules[blas] = None  # makes `import scipy.linalg.cython_blas` raise ImportError
    try:
        import numba.np.arraymath  # noqa: F401
    finally:
        del sys.modules[blas]


_numba_without_blas_probe()

import mrviz.engines.localfs  # noqa: E402,F401  (the task code workers run)
from mrviz.kernels.sort import argsort_keys, gather, partition_scatter  # noqa: E402


def _warm() -> None:
    keys = np.arange(5000, 0, -1, dtype=np.uint64)
    vals = np.zeros(5000, np.dtype([("a", "<u8")]))
    argsort_keys(keys)
    gather(vals, np.arange(5000))
    partition_scatter(np.zeros(5000, np.int64), 2, keys, vals)


_warm()
