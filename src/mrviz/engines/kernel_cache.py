"""numba's disk cache of mrviz's kernels, seen from the engines: load every
kernel cached for this machine into a warm process (the warm server) without
compiling, and, on a cold cache, compile a job's recorded kernels in the
workers its first tasks leave idle (the local engine's precompile).

Importing this module runs nothing (unlike :mod:`mrviz.engines.warm`, the fork
server's preload).
"""

from __future__ import annotations

import importlib
import os
import pickle
import pkgutil
import sys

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
    """Whether numba's disk cache lacks most kernels of job kind ``name``
    (their index files are missing or older than their source: a first run
    after an install or an upgrade), read from file times alone: no numba
    target is started. A few missing ones are not a cold cache: a kind's
    record holds kernels that some inputs never call (crease normals of an
    in-memory mesh), and an edited module leaves its unused kernels stale."""
    kernels = recorded(name)
    stale = 0
    for module, fn, _ in kernels:
        d = _dispatcher(module, fn)
        cache = getattr(d, "_cache", None)
        index = getattr(getattr(cache, "_cache_file", None), "_index_path", None)
        if index is None:
            continue
        try:
            if os.stat(index).st_mtime < os.stat(d.py_func.__code__.co_filename).st_mtime:
                stale += 1
        except OSError:
            stale += 1
    return bool(kernels) and 2 * stale >= len(kernels)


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
