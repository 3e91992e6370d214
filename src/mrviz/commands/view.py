"""``mrviz view``: look at a PNG or a Deep Zoom pyramid in the browser."""

from __future__ import annotations

import argparse


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "view", help="serve a PNG or DZI output in a Deep Zoom viewer in the browser",
        description="Serve OUT.dzi, OUT.png or a job's output folder on 127.0.0.1 as an "
                    "OpenSeadragon viewer (navigator, zoom to full resolution, the render's "
                    "facts from its job report), print the URL and open the browser. "
                    "Ctrl-C stops it.")
    p.add_argument("path", help="OUT.dzi, OUT.png, a folder holding them, or a Cinema "
                                "database OUT.cdb (a slider per parameter, drag to turn)")
    p.add_argument("--port", type=int, default=0,
                   help="port on 127.0.0.1 (default: a free one)")
    p.add_argument("--no-browser", action="store_true",
                   help="only serve and print the URL; do not open a browser")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mrviz.viewer import serve

    return serve(args.path, port=args.port, open_browser=not args.no_browser)
