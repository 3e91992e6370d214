"""Warm processes: what the local engine's fork server preloads (importing
this module loads numpy, the engine's task code and its sort kernels from
numba's disk cache, so each worker starts with them loaded instead of paying
for it in its first task), and, for the warm server, :func:`import_everything`
and :func:`load_cached` (every kernel numba has cached for this machine)."""

from __future__ import annotations

import importlib
import os
import pickle
import pkgutil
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


#: Modules a warm process never imports ahead: the server itself, and what
#: needs an optional extra or starts something when imported.
_SKIP = ("mrviz.server", "mrviz.viewer.notebook", "mrviz.engines.spark", "mrviz.engines.dask")


def import_everything() -> int:
    """Import every module of mrviz (but :data:`_SKIP`); a module whose
    optional dependency is missing is left out. Returns how many were imported."""
    import mrviz

    n = 0
    for info in pkgutil.walk_packages(mrviz.__path__, "mrviz."):
        if info.name.startswith(_SKIP):
            continue
        try:
            importlib.import_module(info.name)
            n += 1
        except ImportError:
            pass
    return n


def load_cached() -> int:
    """Load, into the dispatchers of every imported mrviz module, each
    specialisation numba has cached on disk for this machine and this code
    (numba's index key: signature, CPU name and features, bytecode hash),
    without compiling anything. Returns how many were loaded.

    A cache written on another CPU, or for other code, has another key and is
    never loaded (numba would compile afresh when the kernel is called).
    """
    from numba.core.caching import NullCache
    from numba.core.registry import CPUDispatcher

    n = 0
    for name, module in list(sys.modules.items()):
        if not name.startswith("mrviz.") or module is None:
            continue
        for obj in list(vars(module).values()):
            if not isinstance(obj, CPUDispatcher) or obj.__module__ != name:
                continue
            cache = obj._cache
            if isinstance(cache, NullCache):
                continue
            try:
                index = cache._cache_file._load_index()
            except Exception:  # noqa: BLE001 - an index being rewritten: skip it
                continue
            codegen = obj.targetctx.codegen()
            for key in index:
                sig = key[0]
                if tuple(sig) in obj.overloads or key != cache._index_key(sig, codegen):
                    continue
                cres = cache.load_overload(sig, obj.targetctx)
                if cres is None:
                    continue
                obj.targetctx.insert_user_function(cres.entry_point, cres.fndesc,
                                                   [cres.library])
                obj.add_overload(cres)
                n += 1
    return n


#: Signatures of the kernels each kind of job compiles, recorded by
#: ``tools/record_kernels.py`` (numba types, pickled; numba's version beside).
SIGNATURES = os.path.join(os.path.dirname(os.path.abspath(__file__)), "kernel_signatures.pkl")
_profiles: dict | None = None


def recorded(name: str) -> list[tuple[str, str, tuple]]:
    """The recorded kernels ``(module, name, argument types)`` of the job kind
    ``name`` in the order a run compiled them; [] when none were recorded, or
    they were recorded with another numba."""
    global _profiles
    if _profiles is None:
        _profiles = {}
        try:
            import numba

            with open(SIGNATURES, "rb") as f:
                data = pickle.load(f)
            if data.get("numba") == numba.__version__:
                _profiles = data["profiles"]
        except Exception:  # noqa: BLE001 - missing or unreadable: nothing to precompile
            pass
    return _profiles.get(name, [])


def _dispatcher(module: str, name: str):
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError):
        return None


def cache_is_cold(name: str) -> bool:
    """Whether numba's disk cache lacks a kernel of job kind ``name`` (its
    index file is missing or older than its source), read from file times
    alone: no numba target is started."""
    for module, fn, _ in recorded(name):
        d = _dispatcher(module, fn)
        cache = getattr(d, "_cache", None)
        index = getattr(getattr(cache, "_cache_file", None), "_index_path", None)
        if index is None:
            continue
        try:
            if os.stat(index).st_mtime < os.stat(d.py_func.__code__.co_filename).st_mtime:
                return True
        except OSError:
            return True
    return False


def precompile(name: str, part: int = 0, parts: int = 1) -> int:
    """Compile (or load from the cache) share ``part`` of ``parts`` of job kind
    ``name``'s recorded kernels but the first, taken from the end of the job
    backwards: the worker running the first task compiles from the start
    meanwhile. Returns
    how many kernels this call compiled or loaded; a kernel whose recorded
    signature no longer fits is skipped (its job compiles it when it runs)."""
    n = 0
    for module, fn, args in recorded(name)[1:][::-1][part::parts]:
        d = _dispatcher(module, fn)
        if d is None or tuple(args) in getattr(d, "overloads", {}):
            continue
        try:
            d.compile(tuple(args))
            n += 1
        except Exception:  # noqa: BLE001 - a stale record: the job compiles it itself
            pass
    return n
