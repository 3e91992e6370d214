"""The local engine's fork server: the process its workers are forked from.

It imports numpy, numba, the engine's task code and numba's compiled kernels
once (:mod:`mrviz.engines.warm`), so that each worker starts with them loaded.
This module imports only the standard library, so a command can call
:func:`prestart` first thing, before it imports numpy and the job, and the
fork server loads (about 0.5 s of CPU) while the command opens its input and
plans its job.
"""

from __future__ import annotations

import multiprocessing as mp

_PRELOAD = "mrviz.engines.warm"
_fork = False


def use_fork() -> None:
    """Workers are forked from this process itself from now on: it is a warm
    process (the warm server's child for one command) with everything loaded."""
    global _fork
    _fork = True


def context(modules: tuple[str, ...] = ()):
    """The ``forkserver`` multiprocessing context, preloading the engine (and
    ``modules``) if its server is not running yet; ``fork`` after
    :func:`use_fork`."""
    if _fork:
        return mp.get_context("fork")
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload([_PRELOAD, *modules])
    return ctx


def prestart(modules: tuple[str, ...] = ()) -> None:
    """Start the fork server now, preloading ``modules`` too (the job's, so that
    workers do not import them when they unpickle the steps). A no-op when it
    already runs."""
    from multiprocessing import forkserver

    if _fork:
        return
    context(modules)
    forkserver.ensure_running()
