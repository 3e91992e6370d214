"""Cinema databases (Spec D): a ``.cdb`` directory of images and ``data.csv``.

``data.csv`` is UTF-8 CSV as RFC 4180 gives it (CRLF line ends, a field
quoted only when it holds a comma, a quote or a line end): a header of unique
column names, the parameter columns (``phi``, ``theta``, then ``isovalue``,
``tf`` or ``time`` where a job varies them), and ``FILE`` last, the image's
path relative to the database. Numbers are written as floats (``0.0``,
``33.333333333333336``: Python's shortest round-trip form), text as it is.

mrviz marks its databases (:data:`mrviz.io.atomic.MARKER` of kind ``cdb``)
and writes an ``index.html`` viewer into each (:mod:`mrviz.viewer.cinema`).
"""

from __future__ import annotations

import csv
import io
import os
from typing import Any

from mrviz.errors import InputError

CSV_NAME = "data.csv"
FILE_COLUMN = "FILE"


def _cell(v: Any) -> str:
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, (int, float)):
        return repr(float(v))
    try:
        import numpy as np

        if isinstance(v, np.generic) and np.issubdtype(type(v), np.number):
            return repr(float(v))
    except ImportError:  # pragma: no cover
        pass
    return str(v)


def csv_text(table: dict[str, list], files: list[str]) -> str:
    """``data.csv``'s text: the parameter columns of ``table`` (name -> one
    value a row) in order, then ``FILE``."""
    names = list(table)
    if FILE_COLUMN in names or len(set(names)) != len(names):
        raise ValueError(f"column names must be unique and not {FILE_COLUMN}: {names}")
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\r\n")
    w.writerow([*names, FILE_COLUMN])
    for i, f in enumerate(files):
        w.writerow([*(_cell(table[n][i]) for n in names), f])
    return out.getvalue()


def write_database(folder: str, table: dict[str, list], files: list[str],
                   meta: dict | None = None) -> None:
    """Write ``data.csv`` and the viewer ``index.html`` into ``folder`` (the
    images ``files`` are there already)."""
    from mrviz.viewer.cinema import write_viewer

    with open(os.path.join(folder, CSV_NAME), "w", encoding="utf-8", newline="") as f:
        f.write(csv_text(table, files))
    write_viewer(folder, table, files, meta or {})


def read_database(path: str) -> tuple[list[str], list[list[str]]]:
    """``(header, rows)`` of a Cinema database's ``data.csv`` (every row as
    its text cells; ``FILE`` last). :class:`InputError` when ``path`` is not a
    database."""
    if not os.path.isdir(path):
        raise InputError(f"{path}: no such Cinema database (a .cdb directory)"
                         if not os.path.exists(path) else f"{path}: not a directory")
    name = os.path.join(path, CSV_NAME)
    if not os.path.isfile(name):
        raise InputError(f"{path}: not a Cinema database (no {CSV_NAME})")
    try:
        with open(name, newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f, strict=True))
    except (UnicodeDecodeError, csv.Error) as e:
        raise InputError(f"{name}: not a UTF-8 CSV file ({e})") from None
    if not rows:
        raise InputError(f"{name}: empty (need a header and a row per image)")
    header, body = rows[0], [r for r in rows[1:] if r]
    if FILE_COLUMN not in header:
        raise InputError(f"{name}: no {FILE_COLUMN} column")
    for n, r in enumerate(body, 2):
        if len(r) != len(header):
            raise InputError(f"{name}: line {n} has {len(r)} values, the header {len(header)}")
    return header, body
