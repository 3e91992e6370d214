"""``mrviz movie``: an H.264 movie of the images of a Cinema database."""

from __future__ import annotations

import argparse


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "movie", help="make an MP4 movie of a Cinema database's images",
        description="Encode the images of OUT.cdb (written by mrviz render/volume-render/"
                    "isosurface --render with many views) as an H.264 MP4, in the "
                    "database's order, or ordered by one parameter with the others at "
                    "their first value (--by phi: the orbit at the first theta). Needs "
                    "the movie extra: pip install 'mrviz[movie]'.")
    p.add_argument("database", help="a Cinema database (OUT.cdb)")
    p.add_argument("-o", "--output", required=True, help="OUT.mp4")
    p.add_argument("--by", default=None, metavar="PARAM",
                   help="one frame per value of this parameter (phi, theta, ...), the "
                        "others held at their first value")
    p.add_argument("--fps", type=float, default=24.0, help="frames a second (default 24)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace whatever is at OUT.mp4 (default: only a previous mrviz movie)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mrviz.io.movie import movie_of_database

    n = movie_of_database(args.database, args.output, by=args.by, fps=args.fps,
                          overwrite=args.overwrite)
    print(f"wrote {args.output}: {n} frames at {args.fps:g} frames a second")
    return 0
