"""The Deep Zoom viewer: an OpenSeadragon page for mrviz's PNG and DZI outputs.

* :mod:`mrviz.viewer.page`: the page (one template) and the ``index.html``
  written beside every DZI;
* :mod:`mrviz.viewer.server`: the 127.0.0.1 server of ``mrviz view``;
* :mod:`mrviz.viewer.notebook`: :func:`mrviz.show` for Jupyter;
* ``openseadragon/``: OpenSeadragon, vendored from the npm registry
  (``VENDORED.md`` there gives the version and licence).

This module holds what the commands share: :func:`serve` (``mrviz view``) and
the ``--view`` option of the rendering commands.
"""

from __future__ import annotations

import argparse
import os
import sys


def serve(path: str, port: int = 0, open_browser: bool = True) -> int:
    """Serve ``path`` (a ``.dzi``, ``.png`` or a folder of them) on
    127.0.0.1 until Ctrl-C, printing the URL and opening a browser where
    there is one; returns the exit status (0)."""
    from mrviz.viewer.server import Target, ViewerServer

    try:
        server = ViewerServer(Target(path), port)
    except OSError as e:
        from mrviz.errors import InputError

        raise InputError(f"--port {port}: cannot listen on 127.0.0.1: {e.strerror}") from None
    print(f"viewer of {path} at {server.url} (Ctrl-C stops it)", flush=True)
    if open_browser:
        _open_browser(server.url)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    print("viewer stopped", flush=True)
    return 0


def _open_browser(url: str) -> None:
    """Open ``url`` in a graphical browser; say so when there is none (a text
    browser would take over the terminal the server prints to)."""
    import webbrowser

    graphical = (sys.platform in ("darwin", "win32") or os.environ.get("DISPLAY")
                 or os.environ.get("WAYLAND_DISPLAY"))
    try:
        opened = bool(graphical) and webbrowser.open(url)
    except webbrowser.Error:
        opened = False
    if not opened:
        print("no browser here: open the URL yourself", flush=True)


def add_view_option(p: argparse.ArgumentParser) -> None:
    """The ``--view`` option of the commands that write a PNG or a DZI."""
    p.add_argument("--view", action="store_true",
                   help="when the job ends, serve the output in the Deep Zoom viewer "
                        "(as `mrviz view OUTPUT`) until Ctrl-C")


def view_if_asked(args: argparse.Namespace, output: str) -> None:
    """Run the viewer on ``output`` when the command was given ``--view``."""
    if getattr(args, "view", False):
        serve(output)
