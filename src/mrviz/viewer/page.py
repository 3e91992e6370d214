"""The viewer page: one HTML template for ``mrviz view`` and for the
``index.html`` written beside every DZI.

The page (``page.html``) loads OpenSeadragon from ``openseadragon/`` beside
it and the images and job reports by relative URLs, so a folder holding
``NAME.dzi``, ``NAME_files/``, ``NAME.dzi.report.json``, ``index.html`` and
``openseadragon/`` opens from any static web server.
"""

from __future__ import annotations

import html
import json
import os
import shutil
from dataclasses import dataclass
from importlib import resources

OSD_VERSION = "6.1.1"
OSD_DIR = "openseadragon"  # the vendored OpenSeadragon, beside the page
PAGE_MARK = "mrviz Deep Zoom viewer"  # in page.html's first comment: the page is ours


@dataclass(frozen=True)
class ViewImage:
    """One image the page can show, by URLs relative to the page.

    Attributes
    ----------
    name : str
        File name shown to the user.
    kind : str
        ``"dzi"`` (a Deep Zoom descriptor) or ``"png"``.
    url : str
        The ``.dzi`` or ``.png``.
    report : str or None
        The job report (``NAME.report.json``) when it exists.
    """

    name: str
    kind: str
    url: str
    report: str | None


REPORT_SUFFIX = ".report.json"


def report_of(output: str) -> str:
    """Where the job report of ``output`` goes: its whole name +
    ``.report.json`` (``out.png`` -> ``out.png.report.json``)."""
    return os.path.normpath(str(output)) + REPORT_SUFFIX


def find_report(output: str) -> str | None:
    """The job report of ``output``: :func:`report_of`, or the name reports
    had before (``out.report.json`` beside ``out.png``) when it is not someone
    else's: it names this output, or names none and no other output shares
    the stem."""
    path = os.path.normpath(str(output))
    if os.path.isfile(report_of(path)):
        return report_of(path)
    stem = os.path.splitext(path)[0]
    old = stem + REPORT_SUFFIX
    if stem == path or not os.path.isfile(old):
        return None
    try:
        with open(old) as f:
            named = json.load(f).get("output")
    except (OSError, ValueError, AttributeError):
        return None
    if named is not None:
        return old if named == os.path.basename(path) else None
    folder = os.path.dirname(os.path.abspath(path))
    base = os.path.basename(stem)
    others = [n for n in os.listdir(folder) if n != os.path.basename(path)
              and os.path.splitext(n)[0] == base and n.lower().endswith((".png", ".dzi"))]
    return None if others else old


def image_of(path: str, folder: str, report_to_come: bool = False) -> ViewImage:
    """The :class:`ViewImage` of the output ``path`` as seen from ``folder``.

    Its report is :func:`find_report`'s, or always :func:`report_of` with
    ``report_to_come`` (the command writes it after the job has published)."""
    rel = os.path.relpath(os.path.abspath(path), os.path.abspath(folder)).replace(os.sep, "/")
    kind = "dzi" if path.lower().endswith(".dzi") else "png"
    report = report_of(path) if report_to_come else find_report(path)
    url = None
    if report is not None:
        url = os.path.relpath(os.path.abspath(report), os.path.abspath(folder)).replace(
            os.sep, "/")
    return ViewImage(os.path.basename(path), kind, rel, url)


def images_in(folder: str, first: str | None = None, report_to_come: bool = False
              ) -> list[ViewImage]:
    """Every ``.dzi`` (with its ``_files``) and ``.png`` directly in ``folder``;
    ``first`` (a path) leads, then DZIs, then PNGs, each by name."""
    found = []
    for name in sorted(os.listdir(folder)):
        p = os.path.join(folder, name)
        low = name.lower()
        if name.startswith(".") or not os.path.isfile(p):
            continue
        if low.endswith(".dzi") and os.path.isdir(os.path.splitext(p)[0] + "_files"):
            found.append((0, p))
        elif low.endswith(".png"):
            found.append((1, p))
    found.sort()
    paths = [p for _, p in found]
    if first is not None:
        first = os.path.join(folder, os.path.basename(first))
        paths = [first] + [p for p in paths if os.path.basename(p) != os.path.basename(first)]
    return [image_of(p, folder, report_to_come and p == first) for p in paths]


def page_html(images: list[ViewImage], title: str) -> str:
    """The viewer page for ``images`` (the first is shown first)."""
    template = resources.files("mrviz.viewer").joinpath("page.html").read_text("utf-8")
    config = {"osd": OSD_DIR + "/", "images": [vars(i) for i in images]}
    # '<' escaped so no "</script>" in a file name can end the JSON block
    blob = json.dumps(config).replace("<", "\\u003c")
    return (template.replace("__TITLE__", html.escape(title))
            .replace("__OSD__", OSD_DIR + "/").replace("__CONFIG__", blob))


def osd_files() -> resources.abc.Traversable:
    """The vendored OpenSeadragon folder inside the installed package."""
    return resources.files("mrviz.viewer").joinpath(OSD_DIR)


def copy_openseadragon(folder: str) -> None:
    """Put the vendored OpenSeadragon in ``folder/openseadragon`` unless this
    version is there already (written under a temporary name, then renamed)."""
    from mrviz.io.atomic import publish, remove, temp_name

    dest = os.path.join(folder, OSD_DIR)
    stamp = os.path.join(dest, "VENDORED.md")
    if os.path.isfile(stamp) and f"`openseadragon` {OSD_VERSION} " in _read(stamp):
        return
    tmp = temp_name(dest)
    try:
        with resources.as_file(osd_files()) as src:
            shutil.copytree(src, tmp)
        publish(tmp, dest)
    except BaseException:
        remove(tmp)
        raise


def write_index(dzi_path: str) -> str | None:
    """Write ``index.html`` (and ``openseadragon/``) beside a published DZI so
    its folder opens from any static web server; returns the page's path, or
    None when an ``index.html`` or ``openseadragon/`` there is not mrviz's.

    The page lists every image of the folder, ``dzi_path`` first."""
    from mrviz.io.atomic import atomic_path

    folder = os.path.dirname(os.path.abspath(dzi_path))
    path = os.path.join(folder, "index.html")
    if not _ours(path, PAGE_MARK) or not _ours(os.path.join(folder, OSD_DIR, "VENDORED.md"),
                                               "mrviz's Deep Zoom viewer"):
        return None  # someone else's index.html or openseadragon/: leave them be
    copy_openseadragon(folder)
    images = images_in(folder, first=dzi_path, report_to_come=True)
    page = page_html(images, os.path.basename(dzi_path))
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8") as f:
        f.write(page)
    return path


def _ours(path: str, mark: str) -> bool:
    """Whether ``path`` is absent or a file mrviz wrote (it holds ``mark``)."""
    if not os.path.lexists(path):
        return True
    try:
        return os.path.isfile(path) and mark in _read(path)
    except (OSError, UnicodeDecodeError):
        return False


def _read(path: str) -> str:
    with open(path, encoding="utf-8") as f:
        return f.read()
