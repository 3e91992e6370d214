"""Errors that reach the user as one clear line.

:class:`InputError` is a user error (bad file, bad option): the CLI prints its
message and exits with status 2, without a traceback. :class:`JobFailed` is a
task that failed its last attempt: the CLI prints the task's own message and
exits with status 1. :class:`Terminated` is SIGTERM, raised like Ctrl-C's
:class:`KeyboardInterrupt` (of which it is a kind) so that the same clean-up
runs; the CLI exits with status 143.
"""

from __future__ import annotations


class MrvizError(Exception):
    """Base of mrviz's own errors."""


class InputError(MrvizError, ValueError):
    """Bad input or option; the message names the file (or option) and the problem."""


class JobFailed(MrvizError, RuntimeError):
    """A task failed on every attempt; ``message`` is the task's own error."""

    def __init__(self, message: str, *, task: str = "", attempts: int = 0, detail: str = ""):
        super().__init__(message)
        self.task = task
        self.attempts = attempts
        self.detail = detail  # the full trace (printed with --verbose)


def describe(e: BaseException) -> str:
    """A task's exception as one line (``Type: message``); numpy's short-write
    error, which has no errno, is said for what it almost always is."""
    import re

    text = str(e).strip().splitlines()[0] if str(e).strip() else ""
    m = re.fullmatch(r"(\d+) requested and (\d+) written", text)
    if isinstance(e, OSError) and m:
        text = (f"No space left on device? only {int(m.group(2)):,} of {int(m.group(1)):,} "
                "bytes could be written")
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


class Terminated(KeyboardInterrupt):
    """The process received SIGTERM (see :func:`terminate_as_interrupt`)."""


def _raise_terminated(signum, frame):
    raise Terminated("terminated")


def terminate_as_interrupt():
    """Context manager: while inside, SIGTERM raises :class:`Terminated` in the
    main thread (as SIGINT raises KeyboardInterrupt), unless someone else
    already handles SIGTERM. Elsewhere (another thread) it does nothing."""
    import contextlib
    import signal
    import threading

    @contextlib.contextmanager
    def cm():
        if threading.current_thread() is not threading.main_thread() or \
                signal.getsignal(signal.SIGTERM) not in (signal.SIG_DFL, None):
            yield
            return
        signal.signal(signal.SIGTERM, _raise_terminated)
        try:
            yield
        finally:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)

    return cm()
