"""Say once, on stderr, that numba is compiling kernels (a cold cache: the
first run after an install or an upgrade), whichever process compiles first.

The CLI runs each command inside :func:`enabled`; it sets ``MRVIZ_COMPILE_NOTICE``
to a marker path that worker processes inherit (and removes both when the
command ends, so a process started afterwards is told afresh; a process says
it at most once), and every process that imports
:mod:`mrviz.kernels` listens for numba's ``numba:compile`` event (numba fires
it only when a kernel is not in its disk cache). The first listener to create
the marker file prints the line; the others stay silent.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import uuid

ENV = "MRVIZ_COMPILE_NOTICE"
MESSAGE = "mrviz: compiling kernels (first run only; numba caches them for later runs)"


@contextlib.contextmanager
def enabled():
    """Turn the notice on for this process and the workers it starts, for the
    ``with`` block (a no-op inside an outer one)."""
    if os.environ.get(ENV):
        yield
        return
    marker = os.path.join(tempfile.gettempdir(), f".mrviz-compile-{uuid.uuid4().hex[:12]}")
    os.environ[ENV] = marker
    listen()
    try:
        yield
    finally:
        os.environ.pop(ENV, None)
        _remove(marker)


def listen() -> None:
    """Register the numba listener here when the notice is on (idempotent)."""
    global _listening
    if _listening or not os.environ.get(ENV):
        return
    try:
        from numba.core import event
    except ImportError:  # pragma: no cover (numba is a dependency)
        return

    class _FirstCompile(event.Listener):
        def on_start(self, ev) -> None:
            _announce()

        def on_end(self, ev) -> None:
            pass

    event.register("numba:compile", _FirstCompile())
    _listening = True


_listening = False
_announced = False


def _announce() -> None:
    global _announced
    if _announced:
        return
    _announced = True
    try:
        fd = os.open(os.environ[ENV], os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600)
    except (OSError, KeyError):
        return  # another process said it (or the notice is off)
    os.close(fd)
    print(MESSAGE, file=sys.stderr, flush=True)


def _remove(marker: str) -> None:
    try:
        os.remove(marker)
    except OSError:
        pass
