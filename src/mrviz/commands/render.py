"""``mrviz render``: rasterise a triangle mesh into a PNG or a DZI pyramid."""

from __future__ import annotations

import argparse

from mrviz.commands._common import (
    add_camera_args,
    add_engine_args,
    add_surface_args,
    add_views_args,
    camera_kwargs,
    engine_kwargs,
    prestart_engine,
    render_line,
    report_path,
    require_file,
    surface_kwargs,
    views_kwargs,
)
from mrviz.viewer import add_view_option, view_if_asked


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "render", help="render a triangle mesh to a PNG or a Deep Zoom pyramid",
        description="Rasterise a triangle soup or a PLY/OBJ/STL mesh as a MapReduce job: "
                    "map = rasterise, combine = per-task z-buffer, reduce = per-tile "
                    "z-buffer or glass blending.")
    p.add_argument("input", nargs="+",
                   help="triangle soup (with its .json sidecar) or .ply/.obj/.stl mesh; several "
                        "(or a directory of them) are time steps, one image per input and view "
                        "in the order given (-o OUT.cdb or OUT.mp4)")
    p.add_argument("-o", "--output", required=True,
                   help="OUT.png or OUT.dzi; OUT.cdb (a Cinema database) or OUT.mp4 (a movie) "
                        "for many views")
    add_surface_args(add_camera_args(p))
    g = p.add_argument_group("shuffle and output")
    g.add_argument("--shuffle", choices=["auto", "tiles", "triangles", "fragments"],
                   default="auto",
                   help="unit through the shuffle: tiles (a sparse block of samples per tile "
                        "and map task, sort-last), triangles (each tile's triangles, "
                        "rasterised by the reducers: sort-first), fragments (the paper's "
                        "record per covered sample); auto (default): tiles or triangles, "
                        "whichever the planning sample says is smaller (the report says which)")
    g.add_argument("--cull", choices=["none", "back", "front"], default="none",
                   help="skip triangles facing away (back: wound clockwise on screen; for "
                        "closed opaque meshes) or towards the camera (default none)")
    g.add_argument("--tile-format", choices=["png", "jpeg"], default="png",
                   help="DZI tile files (default png; jpeg tiles are drawn over the "
                        "background, black unless --background is given)")
    add_views_args(p)
    add_view_option(p)
    add_engine_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    prestart_engine(args, ("mrviz.jobs.render",))
    import os

    from mrviz.api import render

    for path in args.input:
        if not os.path.isdir(path):  # a directory: its files are time steps
            require_file(path)
    report = report_path(args, args.output)
    inp = args.input[0] if len(args.input) == 1 and not os.path.isdir(args.input[0]) \
        else args.input
    result = render(inp, args.output, **camera_kwargs(args), **surface_kwargs(args),
                    shuffle=args.shuffle, tile_format=args.tile_format, cull=args.cull,
                    **views_kwargs(args), **engine_kwargs(args, report))
    from mrviz.camera import view_line

    skipped = int(result.counters.get("triangles_skipped", 0))
    print(render_line(result, args.output))
    if result.report.get("views"):
        from mrviz.jobs.views import views_line

        print(views_line(result.report["views"]))
    if view_line(result.report["render"].get("view")):
        print(view_line(result.report["render"].get("view")))
    if skipped:
        print(f"skipped {skipped:,} triangles with non-finite coordinates")
    print(f"report: {report}")
    view_if_asked(args, args.output)
    return 0
