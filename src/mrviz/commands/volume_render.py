"""``mrviz volume-render``: emission-absorption rendering of tetrahedral meshes and volumes."""

from __future__ import annotations

import argparse

from mrviz.commands._common import (
    add_engine_args,
    check_report,
    engine_kwargs,
    report_path,
    require_file,
)
from mrviz.commands.render import parse_image_size, write_job_report
from mrviz.viewer import add_view_option, view_if_asked


def register(subparsers) -> None:
    from mrviz.kernels.transfer import PRESETS

    p = subparsers.add_parser(
        "volume-render", help="volume-render a tetrahedral mesh or a structured volume",
        description="Emission-absorption volume rendering as a MapReduce job. Tetrahedral "
                    "meshes (.vtu, .vtk, .msh): map = rasterise every cell face into "
                    "fragments, reduce = sort each pixel's fragments and integrate the cells "
                    "between them. Volumes (.nii, .nii.gz, .npy, raw + .json): map = cast the "
                    "rays of image tiles through the volume with a pre-integrated transfer "
                    "function, skipping empty space (rays), or ray-cast bricks into partial "
                    "images composited in depth order in the reduce (bricks, for volumes too "
                    "large for one task); --method faces renders voxels as faces, as in the "
                    "paper.")
    p.add_argument("input", help="volume mesh (.vtu/.vtk/.msh/.tets) or volume "
                                 "(.nii[.gz]/.npy/raw)")
    p.add_argument("-o", "--output", required=True, help="OUT.png or OUT.dzi")
    p.add_argument("--scalar", default=None, help="point scalar of a mesh to render")
    p.add_argument("--tf", default="viridis",
                   help=f"transfer function: a preset ({', '.join(PRESETS)}) or a JSON file "
                        "(default viridis)")
    p.add_argument("--method", choices=["faces", "cells", "bricks", "rays"], default=None,
                   help="faces (meshes; voxels as faces for volumes), cells (.tets meshes: "
                        "leaves composited in the map), rays (volumes, image space) or bricks "
                        "(volumes, sort-last); default: faces for meshes, cells for .tets, "
                        "for volumes chosen from the volume's size and --memory (the job "
                        "report says which and why)")
    p.add_argument("--exact", action="store_true",
                   help="volumes: integrate every ray segment exactly instead of the "
                        "pre-integrated table (slower; the reference)")
    g = p.add_argument_group("image and camera")
    g.add_argument("--size", type=parse_image_size, default=(512, 512),
                   help="image size WxH in pixels (default 512x512)")
    g.add_argument("--supersample", type=int, default=1, metavar="K",
                   help="render KxK samples per pixel and average them (default 1)")
    g.add_argument("--azimuth", type=float, default=0.0, help="degrees around the up axis")
    g.add_argument("--elevation", type=float, default=0.0, help="degrees above the horizon")
    g.add_argument("--zoom", type=float, default=1.0, help="magnification (default 1)")
    g.add_argument("--ortho", action="store_true", help="orthographic projection")
    g.add_argument("--up", choices=["x", "y", "z"], default="y",
                   help="world axis that points up in the image (default y)")
    g.add_argument("--background", default=None,
                   help="background colour R,G,B or #rrggbb (default transparent)")
    g.add_argument("--tile", type=int, default=None, help="tile size in pixels")
    g.add_argument("--step", type=float, default=None,
                   help="volumes: sampling step in world units (default half a voxel)")
    g.add_argument("--brick", type=int, default=32, help="bricks: brick side in voxels (32)")
    add_view_option(p)
    add_engine_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mrviz.io.atomic import image_outputs
    from mrviz.io.tets import is_tets
    from mrviz.jobs.volume_render import volume_render

    if not is_tets(args.input):  # a .tets is a directory; its header is checked on open
        require_file(args.input)
    check_report(args, report_path(args, args.output), [args.input, args.tf],
                 image_outputs(args.output))
    result = volume_render(
        args.input, args.output, scalar=args.scalar, tf=args.tf, method=args.method,
        size=args.size, supersample=args.supersample, azimuth=args.azimuth,
        elevation=args.elevation, zoom=args.zoom, ortho=args.ortho, up=args.up,
        background=args.background, tile=args.tile, step=args.step, brick=args.brick,
        exact=args.exact, **engine_kwargs(args))
    c = result.counters
    if result.report["volume_render"]["method"] == "cells":
        what = (f"{int(c.get('cells', 0)):,} cells, {int(c.get('fragments_generated', 0)):,} "
                f"fragments, {int(c.get('fragments_shuffled', 0)):,} records shuffled")
    elif result.report["volume_render"]["method"] == "faces":
        what = (f"{int(c.get('faces', 0)):,} faces, {int(c.get('fragments_generated', 0)):,} "
                "fragments")
    elif result.report["volume_render"]["method"] == "bricks":
        what = f"{int(c.get('bricks', 0)):,} bricks, {int(c.get('rays', 0)):,} rays"
    else:
        what = (f"{int(c.get('rays', 0)):,} rays, {int(c.get('ray_samples', 0)):,} samples "
                "(image space)")
    print(f"wrote {args.output}: {what}, {result.report.get('wall', 0):.2f} s")
    print(f"report: {write_job_report(result, args, args.output)}")
    view_if_asked(args, args.output)
    return 0
