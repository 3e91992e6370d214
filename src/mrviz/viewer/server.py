"""A small HTTP server for the viewer, on 127.0.0.1 only.

It answers ``GET``/``HEAD`` for:

* ``/`` and ``/index.html``: the viewer page (:mod:`mrviz.viewer.page`) of the
  target's images;
* ``/openseadragon/...``: the vendored OpenSeadragon from the package;
* the target's own files, and nothing else: each image (``.dzi`` or ``.png``),
  its job report and, for a DZI, the tiles under ``NAME_files/``.

A path with ``..`` or ``.`` segments gets 403, anything outside the target
(symbolic links resolved) 403, anything else 404; a request whose ``Host`` is
not this server's loopback address (DNS rebinding) gets 403.
"""

from __future__ import annotations

import mimetypes
import os
import threading
import urllib.parse
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from mrviz.errors import InputError
from mrviz.viewer.page import OSD_DIR, images_in, osd_files, page_html

HOST = "127.0.0.1"

_TYPES = {".dzi": "application/xml", ".json": "application/json", ".png": "image/png",
          ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".webp": "image/webp",
          ".js": "text/javascript", ".html": "text/html; charset=utf-8", ".md": "text/plain"}


class Target:
    """What one viewer serves: a folder and the images in it.

    Parameters
    ----------
    path : str
        A ``.dzi``, a ``.png``, or a folder holding them (a job's output folder),
        or a Cinema database (a folder with ``data.csv``: its slider page).
    """

    def __init__(self, path: str):
        p = os.path.abspath(path)
        if os.path.isdir(p) and os.path.isfile(os.path.join(p, "data.csv")):
            self._cinema(p)
            return
        if os.path.isdir(p):
            self.root = os.path.realpath(p)
            self.images = images_in(self.root)
            if not self.images:
                raise InputError(f"{path}: no .dzi or .png image in this folder")
            self.title = os.path.basename(self.root) or self.root
        elif os.path.isfile(p):
            low = p.lower()
            if not low.endswith((".dzi", ".png")):
                raise InputError(f"{path}: not a .dzi or .png image (nor a folder of them)")
            if low.endswith(".dzi") and not os.path.isdir(os.path.splitext(p)[0] + "_files"):
                raise InputError(f"{path}: its tile folder {os.path.splitext(p)[0]}_files "
                                 "is missing")
            self.root = os.path.realpath(os.path.dirname(p))
            self.images = images_in(self.root, first=p)[:1]
            self.title = os.path.basename(p)
        else:
            raise InputError(f"{path}: no such file or folder")
        self.page = page_html(self.images, self.title).encode("utf-8")
        self._files = set()
        self._trees = []
        for im in self.images:
            self._files.add(im.url)
            if im.report:
                self._files.add(im.report)
            if im.kind == "dzi":
                self._trees.append(os.path.splitext(im.url)[0] + "_files/")

    def _cinema(self, path: str) -> None:
        """A Cinema database: its viewer page (made from its data.csv) and its images."""
        from mrviz.io.cinema import read_database
        from mrviz.viewer.cinema import page_html as cinema_page
        from mrviz.viewer.cinema import table_of

        self.root = os.path.realpath(path)
        self.images = []
        self.title = os.path.basename(self.root)
        table, files = table_of(*read_database(path))
        self.page = cinema_page(table, files, self.title).encode("utf-8")
        self._files = set(files)
        self._trees = [os.path.splitext(f)[0] + "_files/" for f in files
                       if f.lower().endswith(".dzi")]

    def allows(self, rel: str) -> bool:
        """Whether the page may fetch ``rel`` (a '/'-separated path under the root)."""
        return rel in self._files or any(rel.startswith(t) for t in self._trees)


class ViewerServer(ThreadingHTTPServer):
    """Serves one :class:`Target` on 127.0.0.1 (port 0: a free one)."""

    daemon_threads = True

    def __init__(self, target: Target, port: int = 0):
        self.target = target
        super().__init__((HOST, port), _Handler)

    @property
    def url(self) -> str:
        return f"http://{HOST}:{self.server_address[1]}/"


class _Handler(BaseHTTPRequestHandler):
    server: ViewerServer
    server_version = "mrviz-view"

    def do_HEAD(self) -> None:  # noqa: N802 (http.server's naming)
        self._answer(body=False)

    def do_GET(self) -> None:  # noqa: N802
        self._answer(body=True)

    def log_message(self, format, *args) -> None:  # noqa: A002
        pass  # a quiet server: one line per tile would drown the terminal

    def _answer(self, body: bool) -> None:
        port = self.server.server_address[1]
        if self.headers.get("Host", "") not in (f"{HOST}:{port}", f"localhost:{port}"):
            return self._fail(HTTPStatus.FORBIDDEN)
        path = urllib.parse.unquote(urllib.parse.urlsplit(self.path).path)
        if not path.startswith("/") or "\x00" in path or "\\" in path:
            return self._fail(HTTPStatus.BAD_REQUEST)
        parts = path[1:].split("/")
        if any(p in ("..", ".") for p in parts):
            return self._fail(HTTPStatus.FORBIDDEN)
        target = self.server.target
        if path in ("/", "/index.html"):
            return self._send(target.page, _TYPES[".html"], body)
        if parts[0] == OSD_DIR and len(parts) > 1 and all(parts[1:]):
            f = osd_files().joinpath(*parts[1:])
            if f.is_file():
                return self._send(f.read_bytes(), _type(parts[-1]), body)
            return self._fail(HTTPStatus.NOT_FOUND)
        rel = path[1:]
        if not rel or not all(parts) or not target.allows(rel):
            return self._fail(HTTPStatus.NOT_FOUND)
        full = os.path.realpath(os.path.join(target.root, *parts))
        if os.path.commonpath([full, target.root]) != target.root:
            return self._fail(HTTPStatus.FORBIDDEN)
        try:
            with open(full, "rb") as f:
                data = f.read()
        except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
            return self._fail(HTTPStatus.NOT_FOUND)
        self._send(data, _type(full), body)

    def _send(self, data: bytes, ctype: str, body: bool) -> None:
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(data)))
        self.send_header("Cache-Control", "no-cache")
        self.end_headers()
        if body:
            self.wfile.write(data)

    def _fail(self, status: HTTPStatus) -> None:
        self.send_error(status)


def _type(name: str) -> str:
    ext = os.path.splitext(name)[1].lower()
    return _TYPES.get(ext) or mimetypes.guess_type(name)[0] or "application/octet-stream"


def start(path: str, port: int = 0) -> ViewerServer:
    """Serve ``path`` in a background thread; ``server.shutdown()`` stops it.

    Returns
    -------
    ViewerServer
        Its ``url`` is the viewer page.
    """
    server = ViewerServer(Target(path), port)
    threading.Thread(target=server.serve_forever, name="mrviz-view", daemon=True).start()
    return server
