"""Write outputs under a temporary name and rename them when whole; never
replace what is not a previous output of the same kind.

Every job checks its outputs with :func:`check_outputs` before any work
starts: an output may not be one of the job's inputs (or a directory holding
one), two outputs may not share a path, and an existing path is replaced only
when :func:`output_kind` recognises it as a previous mrviz output of the same
kind, or the user said ``overwrite``. What identifies a previous output:

* a directory: the marker file :data:`MARKER` inside it, naming its kind
  (written by :func:`publish`);
* ``png``: a ``Software: mrviz`` text chunk (written by
  :func:`mrviz.io.image.write_png`);
* ``dzi``: the comment :data:`DZI_COMMENT` in ``NAME.dzi`` (for the
  descriptor and its ``NAME_files`` directory);
* ``ply``: the header comment ``written by mrviz``;
* ``soup``: a triangle-soup sidecar beside it; ``soup-sidecar``: the sidecar
  itself (a JSON object of the soup format);
* ``report``: a JSON job report (an object with ``job``, ``engine``, ``steps``);
* ``cdb``: a Cinema database (a directory, its marker); ``mp4``: a movie whose
  comment says ``written by mrviz`` (:mod:`mrviz.io.movie`);
* ``viewer-page``: the ``index.html`` written beside a DZI (its mrviz comment);
  ``openseadragon``: the vendored viewer directory beside it (``VENDORED.md``).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import uuid
from collections.abc import Iterable, Iterator

from mrviz.errors import InputError

#: Marker file inside every directory output: JSON ``{"kind": KIND}``.
MARKER = ".mrviz-output"

#: The ``Software`` text of the PNGs mrviz writes.
PNG_SOFTWARE = "mrviz"

#: The XML comment in the DZI descriptors mrviz writes.
DZI_COMMENT = "written by mrviz"

_HEAD = 4096  # bytes read to recognise a file output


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


# --------------------------------------------------------------------------- recognising outputs


def write_marker(directory: str, kind: str) -> None:
    """Mark ``directory`` as a mrviz output of ``kind``."""
    with open(os.path.join(directory, MARKER), "w") as f:
        json.dump({"kind": kind}, f)
        f.write("\n")


def _marker_kind(directory: str) -> str | None:
    try:
        with open(os.path.join(directory, MARKER)) as f:
            meta = json.load(f)
    except (OSError, ValueError):
        return None
    kind = meta.get("kind") if isinstance(meta, dict) else None
    return kind if isinstance(kind, str) else None


def _json_object(path: str) -> dict | None:
    try:
        if os.path.getsize(path) > 64 << 20:
            return None
        with open(path, encoding="utf-8") as f:
            meta = json.load(f)
    except (OSError, ValueError):
        return None
    return meta if isinstance(meta, dict) else None


def output_kind(path: str) -> str | None:
    """The kind of mrviz output at ``path`` (see the module docstring), or None
    when nothing is there or it is not recognisably a mrviz output."""
    from mrviz.io.soup import FORMAT as SOUP_FORMAT

    if os.path.isdir(path):
        kind = _marker_kind(path)
        stamp = os.path.join(path, "VENDORED.md")
        if kind is None and os.path.isfile(stamp):
            with open(stamp, "rb") as f:
                if f.read(64).startswith(b"# OpenSeadragon, vendored"):
                    return "openseadragon"
        if kind is None and path.rstrip(os.sep).endswith("_files"):
            dzi = path.rstrip(os.sep)[:-len("_files")] + ".dzi"
            if os.path.isfile(dzi) and output_kind(dzi) == "dzi":
                return "dzi"
        return kind
    if not os.path.isfile(path):
        return None
    try:
        with open(path, "rb") as f:
            head = f.read(_HEAD)
    except OSError:
        return None
    if head.startswith(b"\x89PNG\r\n\x1a\n"):
        return "png" if b"tEXtSoftware\x00" + PNG_SOFTWARE.encode() in head else None
    if head.startswith(b"ply") and b"comment written by mrviz" in head.split(b"end_header")[0]:
        return "ply"
    if path.lower().endswith(".dzi") and head.lstrip().startswith(b"<?xml"):
        return "dzi" if f"<!-- {DZI_COMMENT} -->".encode() in head else None
    if path.lower().endswith(".mp4"):
        from mrviz.io.movie import is_movie

        return "mp4" if is_movie(path) else None
    if head.startswith(b"<!DOCTYPE html>") and b"<!-- mrviz Deep Zoom viewer" in head:
        return "viewer-page"
    if head.lstrip().startswith(b"{"):
        meta = _json_object(path)
        if meta is not None:
            if meta.get("format") == SOUP_FORMAT:
                return "soup-sidecar"
            if {"job", "engine", "steps"} <= meta.keys():
                return "report"
    side = _json_object(path + ".json")
    if side is not None and side.get("format") == SOUP_FORMAT:
        return "soup"
    return None


# --------------------------------------------------------------------------- the output check


def _real(path: str) -> str:
    return os.path.realpath(os.path.abspath(str(path)))


def _inside(path: str, directory: str) -> bool:
    return path != directory and os.path.commonpath([path, directory]) == directory


def input_files(*inputs: object) -> list[str]:
    """The files of the inputs that are paths (``str`` or ``os.PathLike``; other
    inputs, such as arrays, are skipped), each with the sidecar beside it (soup
    or raw volume) when there is one."""
    out = []
    for inp in inputs:
        if isinstance(inp, (str, os.PathLike)):
            path = os.fspath(inp)
            out.append(path)
            if os.path.isfile(path + ".json"):
                out.append(path + ".json")
    return out


def image_outputs(path: str) -> list[tuple[str, str]]:
    """The outputs of an image: ``OUT.png``, or ``OUT.dzi``, ``OUT_files`` and
    the viewer page (``index.html``, ``openseadragon/``) beside them."""
    path = str(path)
    if path.lower().endswith(".dzi"):
        folder = os.path.dirname(os.path.abspath(path))
        return [(path, "dzi"), (os.path.splitext(path)[0] + "_files", "dzi"),
                (os.path.join(folder, "index.html"), "viewer-page"),
                (os.path.join(folder, "openseadragon"), "openseadragon")]
    return [(path, "png")]


def check_outputs(
    outputs: Iterable[tuple[str, str]],
    inputs: Iterable[str] = (),
    overwrite: bool = False,
    others: Iterable[str] = (),
) -> None:
    """Refuse, before any work starts, outputs that would destroy data.

    Parameters
    ----------
    outputs : iterable of (path, kind)
        Every path the job will create or replace, with its kind (``png``,
        ``dzi``, ``ply``, ``soup``, ``soup-sidecar``, ``report``, or a job name
        for a directory output).
    inputs : iterable of str
        The job's input files (with their sidecars, see :func:`input_files`).
    overwrite : bool
        Replace an existing path that is not a previous output of its kind
        (inputs are never replaced).
    others : iterable of str
        Further outputs of the same job, checked elsewhere: only a clash with
        ``outputs`` is refused.

    Raises
    ------
    InputError
        Naming the path and the problem.
    """
    ins = [(str(p), _real(p)) for p in inputs if p is not None]
    seen = {_real(p): str(p) for p in others if p is not None}
    for path, kind in outputs:
        if path is None:
            continue
        path = str(path)
        real = _real(path)
        if real in seen:
            raise InputError(f"{path}: named for two outputs of this job "
                             f"({seen[real]} and {path}); give each its own name")
        seen[real] = path
        for name, r in ins:
            same = r == real or (os.path.exists(path) and os.path.exists(name)
                                 and os.path.samefile(path, name))
            if same:
                raise InputError(f"{path}: is an input of this job; the output needs "
                                 "another name")
            if _inside(r, real):
                raise InputError(f"{path}: holds the input {name}; the output needs "
                                 "another name")
        check_writable_dir(path)
        if not os.path.lexists(path) or overwrite:
            continue
        if output_kind(path) == kind:
            continue
        what = "directory" if os.path.isdir(path) else "file"
        raise InputError(f"{path}: a {what} that is not a previous mrviz {kind} output is in "
                         "the way; give --overwrite to replace it, or another name")


# --------------------------------------------------------------------------- publishing


def publish(tmp: str, final: str, kind: str | None = None) -> None:
    """Rename ``tmp`` (file or directory) to ``final``, replacing an old ``final``
    (which :func:`check_outputs` has allowed). A directory gets the marker of
    ``kind`` first, unless it already has one."""
    if kind is not None and os.path.isdir(tmp) and _marker_kind(tmp) is None:
        write_marker(tmp, kind)
    old = None
    with _signals_deferred():  # never stop between the two renames
        if os.path.isdir(final) and not os.path.islink(final):
            old = temp_name(final)
            os.rename(final, old)
            os.rename(tmp, final)
        else:
            if os.path.isdir(tmp) and os.path.lexists(final):
                os.remove(final)  # a directory replaces a file (allowed by check_outputs)
            os.replace(tmp, final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


@contextlib.contextmanager
def _signals_deferred() -> Iterator[None]:
    """Hold SIGINT and SIGTERM until the block is done (they are delivered after)."""
    import signal

    held = {signal.SIGINT, signal.SIGTERM}
    before = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, before)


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
