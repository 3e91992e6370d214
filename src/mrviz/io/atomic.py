"""Write outputs under a temporary name and rename them when whole."""

from __future__ import annotations

import contextlib
import os
import shutil
import uuid
from collections.abc import Iterator

from mrviz.errors import InputError


def temp_name(final: str) -> str:
    """A unique sibling name for ``final`` (same directory, so rename is atomic)."""
    head, tail = os.path.split(os.path.abspath(final))
    return os.path.join(head, f".{tail}.tmp-{uuid.uuid4().hex[:8]}")


def check_writable_dir(path: str) -> None:
    """Raise :class:`InputError` unless the directory that will hold ``path`` is writable."""
    parent = os.path.dirname(os.path.abspath(path)) or "."
    if not os.path.isdir(parent):
        raise InputError(f"{path}: output directory {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"{path}: output directory {parent} is not writable")


def publish(tmp: str, final: str) -> None:
    """Rename ``tmp`` (file or directory) to ``final``, replacing an old ``final``."""
    if os.path.isdir(final) and not os.path.islink(final):
        old = temp_name(final)
        os.rename(final, old)
        os.rename(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)


def remove(path: str) -> None:
    """Remove a file or directory tree if it exists."""
    if os.path.isdir(path) and not os.path.islink(path):
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            os.remove(path)


@contextlib.contextmanager
def atomic_path(final: str) -> Iterator[str]:
    """Yield a temporary path to write; rename it to ``final`` on success,
    remove it on error.

    >>> with atomic_path("out.png") as tmp:   # doctest: +SKIP
    ...     image.save(tmp, format="PNG")
    """
    check_writable_dir(final)
    tmp = temp_name(final)
    try:
        yield tmp
    except BaseException:
        remove(tmp)
        raise
    publish(tmp, final)
