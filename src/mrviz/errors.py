"""Errors that reach the user as one clear line.

:class:`InputError` is a user error (bad file, bad option): the CLI prints its
message and exits with status 2, without a traceback. :class:`JobFailed` is a
task that failed its last attempt: the CLI prints the task's own message and
exits with status 1.
"""

from __future__ import annotations


class MrvizError(Exception):
    """Base of mrviz's own errors."""


class InputError(MrvizError, ValueError):
    """Bad input or option; the message names the file (or option) and the problem."""


class JobFailed(MrvizError, RuntimeError):
    """A task failed on every attempt; ``message`` is the task's own error."""

    def __init__(self, message: str, *, task: str = "", attempts: int = 0):
        super().__init__(message)
        self.task = task
        self.attempts = attempts
