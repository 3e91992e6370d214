"""``mrviz render``: rasterise a triangle mesh into a PNG or a DZI pyramid."""

from __future__ import annotations

import argparse
import re

from mrviz.commands._common import (
    add_engine_args,
    check_report,
    engine_kwargs,
    report_path,
    require_file,
)
from mrviz.errors import InputError
from mrviz.viewer import add_view_option, view_if_asked


def parse_image_size(text: str) -> tuple[int, int]:
    """``WxH`` (or a single ``N`` for a square) -> (w, h)."""
    m = re.fullmatch(r"\s*(\d+)\s*(?:[xX*]\s*(\d+))?\s*", text)
    if not m:
        raise argparse.ArgumentTypeError(f"not an image size: {text!r} (use e.g. 1024x768)")
    w = int(m.group(1))
    h = int(m.group(2)) if m.group(2) else w
    if w < 1 or h < 1:
        raise argparse.ArgumentTypeError(f"image size must be positive: {text!r}")
    return w, h


def add_view_args(p: argparse.ArgumentParser) -> None:
    """The image and camera options (shared with ``mrviz demo``)."""
    g = p.add_argument_group("image and camera")
    g.add_argument("--size", type=parse_image_size, default=(1024, 768),
                   help="image size WxH in pixels (default 1024x768)")
    g.add_argument("--supersample", type=int, default=1, metavar="K",
                   help="render KxK samples per pixel and average them (default 1)")
    g.add_argument("--effect", choices=["opaque", "glass", "colormap-glass"], default="opaque")
    g.add_argument("--opacity", type=float, default=0.3,
                   help="opacity of each surface layer for the glass effects (default 0.3)")
    g.add_argument("--kbuffer", type=int, default=None, metavar="K",
                   help="glass: blend only the K nearest layers (also cuts the shuffle)")
    g.add_argument("--colormap", default=None,
                   help="colour by the per-vertex scalar, or by depth, through this colormap "
                        "(viridis, magma, coolwarm, hot, gray)")
    g.add_argument("--azimuth", type=float, default=0.0, help="degrees around the up axis")
    g.add_argument("--elevation", type=float, default=0.0, help="degrees above the horizon")
    g.add_argument("--zoom", type=float, default=1.0, help="magnification (default 1)")
    g.add_argument("--ortho", action="store_true", help="orthographic projection")
    g.add_argument("--up", choices=["x", "y", "z"], default="y",
                   help="world axis that points up in the image (default y)")
    g.add_argument("--background", default=None,
                   help="background colour R,G,B or #rrggbb (default transparent)")
    g.add_argument("--tile", type=int, default=None,
                   help="tile size in pixels (default: chosen from the image size)")


def view_kwargs(args: argparse.Namespace) -> dict:
    return {
        "size": args.size, "supersample": args.supersample, "effect": args.effect,
        "opacity": args.opacity, "colormap": args.colormap, "azimuth": args.azimuth,
        "elevation": args.elevation, "zoom": args.zoom, "ortho": args.ortho, "up": args.up,
        "background": args.background, "kbuffer": args.kbuffer, "tile": args.tile,
    }


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "render", help="render a triangle mesh to a PNG or a Deep Zoom pyramid",
        description="Rasterise a triangle soup or a PLY/OBJ/STL mesh as a MapReduce job: "
                    "map = rasterise, combine = per-task z-buffer, reduce = per-tile "
                    "z-buffer or glass blending.")
    p.add_argument("input", help="triangle soup (with its .json sidecar) or .ply/.obj/.stl mesh")
    p.add_argument("-o", "--output", required=True, help="OUT.png or OUT.dzi")
    add_view_args(p)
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
    add_view_option(p)
    add_engine_args(p)
    p.set_defaults(func=run)


def write_job_report(result, args: argparse.Namespace, output: str) -> str:
    from mrviz.engines.report import write_report

    path = report_path(args, output)
    if getattr(args, "input", None):
        result.report.setdefault("input", args.input)  # shown by the viewer
    write_report(result.report, path)
    return path


def summary(result, output: str) -> str:
    c = result.counters
    return (f"wrote {output}: {int(c.get('triangles', 0)):,} triangles, "
            f"{int(c.get('fragments_generated', 0)):,} fragments generated, "
            f"{int(c.get('fragments_shuffled', 0)):,} shuffled, "
            f"{result.report.get('wall', 0):.2f} s")


def run(args: argparse.Namespace) -> int:
    from mrviz.io.atomic import image_outputs
    from mrviz.jobs.render import render

    require_file(args.input)
    if args.supersample < 1:
        raise InputError(f"--supersample: must be at least 1, got {args.supersample}")
    check_report(args, report_path(args, args.output), [args.input], image_outputs(args.output))
    result = render(args.input, args.output, **view_kwargs(args), shuffle=args.shuffle,
                    tile_format=args.tile_format, cull=args.cull, **engine_kwargs(args))
    skipped = int(result.counters.get("triangles_skipped", 0))
    print(summary(result, args.output))
    if skipped:
        print(f"skipped {skipped:,} triangles with non-finite coordinates")
    print(f"report: {write_job_report(result, args, args.output)}")
    view_if_asked(args, args.output)
    return 0
