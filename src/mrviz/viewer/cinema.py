"""The Cinema viewer: the ``index.html`` inside every Cinema database mrviz
writes (one template, ``cinema.html``, with the database's table in it, so the
page works from any static server or straight from the disk): a slider per
parameter, drag to turn phi and theta, the images preloaded."""

from __future__ import annotations

import html
import json
import os
from importlib import resources
from typing import Any

PAGE_MARK = "mrviz Cinema viewer"


def _value(v: Any) -> Any:
    try:
        return float(v)
    except (TypeError, ValueError):
        return str(v)


def page_html(table: dict[str, list], files: list[str], title: str) -> str:
    """The viewer page of a database of ``files`` whose parameters are ``table``."""
    params, rows = [], [[] for _ in files]
    for name, col in table.items():
        vals = [_value(v) for v in col]
        distinct = sorted(set(vals), key=lambda x: (isinstance(x, str), x))
        where = {v: i for i, v in enumerate(distinct)}
        params.append({"name": name, "values": distinct})
        for r, v in zip(rows, vals, strict=True):
            r.append(where[v])
    for r, f in zip(rows, files, strict=True):
        r.append(f)
    data = {"title": title, "params": params, "rows": rows}
    blob = json.dumps(data).replace("<", "\\u003c")
    template = resources.files("mrviz.viewer").joinpath("cinema.html").read_text("utf-8")
    return template.replace("__TITLE__", html.escape(title)).replace("__DATA__", blob)


def write_viewer(folder: str, table: dict[str, list], files: list[str], meta: dict) -> str:
    """Write ``folder/index.html``; returns its path."""
    path = os.path.join(folder, "index.html")
    title = meta.get("title") or os.path.basename(os.path.normpath(folder))
    with open(path, "w", encoding="utf-8") as f:
        f.write(page_html(table, files, str(title)))
    return path


def table_of(header: list[str], rows: list[list[str]]) -> tuple[dict[str, list], list[str]]:
    """A ``data.csv``'s ``(table, files)`` (:func:`mrviz.io.cinema.read_database`)."""
    f = header.index("FILE")
    table = {n: [_value(r[i]) for r in rows] for i, n in enumerate(header) if i != f}
    return table, [r[f] for r in rows]
