"""``mrviz volume-render``: emission-absorption rendering of tetrahedral meshes and volumes."""

from __future__ import annotations

import argparse

from mrviz.commands._common import (
    add_camera_args,
    add_engine_args,
    add_views_args,
    add_volume_args,
    camera_kwargs,
    engine_kwargs,
    prestart_engine,
    report_path,
    require_file,
    views_kwargs,
    volume_kwargs,
)
from mrviz.viewer import add_view_option, view_if_asked

TF_FORMAT = """
A transfer-function file (--tf FILE.json) lists control points; colour and
opacity are linear between them and constant beyond the first and last:

  {"points": [[s, r, g, b, opacity], ...],  one or more, s ascending
   "scalar": "data",                         s in the data's units, or "normalized":
                                             0..1 over "range" (default the data's)
   "range": [lo, hi],
   "length": "world",                        opacity per world unit, or "diagonal":
                                             per length of the bounding-box diagonal
   "name": "..."}

r, g, b are 0..1. The opacity is an extinction coefficient: a slab of
thickness L lets exp(-opacity * L) of the light through. The job report
records the function as resolved ("volume_render" -> "tf": data units,
opacity per world unit), so a picture can be made again from it."""


def register(subparsers) -> None:
    from mrviz.kernels.tf_presets import PRESETS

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
                    "paper. Many views (--orbit, --elevations, --views) and transfer "
                    "functions (--tf A,B,...) are one job writing a Cinema database (-o "
                    "OUT.cdb) or a movie (-o OUT.mp4): the input read once, each image the "
                    "single render of its view and transfer function.")
    p.add_argument("input", nargs="?", help="volume mesh (.vtu/.vtk/.msh/.tets) or volume "
                                            "(.nii[.gz]/.npy/raw)")
    p.add_argument("-o", "--output",
                   help="OUT.png or OUT.dzi; OUT.cdb (a Cinema database) or OUT.mp4 (a movie) "
                        "for many views or several transfer functions")
    p.add_argument("--list-tf", action="store_true",
                   help="describe every transfer-function preset and the JSON format, and "
                        "exit")
    p.add_argument("--scalar", default=None, help="point scalar of a mesh to render")
    p.add_argument("--tf", default="auto",
                   help=f"transfer function: a preset ({', '.join(PRESETS)}; --list-tf "
                        "describes them) or a JSON file (default auto: chosen from the data's "
                        "histogram); several, A,B,..., make one image per transfer function "
                        "and view (-o OUT.cdb, a tf column, or OUT.mp4)")
    p.add_argument("--method", choices=["faces", "cells", "bricks", "rays"], default=None,
                   help="faces (meshes; voxels as faces for volumes), cells (.tets meshes: "
                        "leaves composited in the map), rays (volumes, image space) or bricks "
                        "(volumes, sort-last); default: faces for meshes, cells for .tets, "
                        "for volumes chosen from the volume's size and --memory (the job "
                        "report says which and why)")
    p.add_argument("--exact", action="store_true",
                   help="volumes: integrate every ray segment exactly instead of the "
                        "pre-integrated table (slower; the reference)")
    # emitted light reads best on black (over white a see-through volume looks washed out)
    g = add_camera_args(p, size=(512, 512), background="black")
    g.add_argument("--step", type=float, default=None,
                   help="volumes: sampling step in world units (default half a voxel)")
    g.add_argument("--brick", type=int, default=32, help="bricks: brick side in voxels (32)")
    add_volume_args(p)
    add_views_args(p, dzi_help="with OUT.cdb: each view as a Deep Zoom pyramid")
    add_view_option(p)
    add_engine_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.list_tf:
        from mrviz.kernels.tf_presets import list_text

        print("\n".join(list_text()))
        print(TF_FORMAT)
        return 0
    if args.input is None or args.output is None:
        from mrviz.errors import InputError

        raise InputError("volume-render: give the INPUT and -o OUT.png (or --list-tf)")
    prestart_engine(args, ("mrviz.jobs.volume_render",))
    from mrviz.api import volume_render
    from mrviz.io.tets import is_tets

    if not is_tets(args.input):  # a .tets is a directory; its header is checked on open
        require_file(args.input)
    report = report_path(args, args.output)
    result = volume_render(
        args.input, args.output, scalar=args.scalar, tf=args.tf, method=args.method,
        **camera_kwargs(args), **volume_kwargs(args), step=args.step, brick=args.brick,
        exact=args.exact, **views_kwargs(args),
        **engine_kwargs(args, report))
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
    from mrviz.camera import view_line

    print(f"wrote {args.output}: {what}, {result.report.get('wall', 0):.2f} s")
    if result.report.get("views"):
        from mrviz.jobs.views import views_line

        print(views_line(result.report["views"]))
    if view_line(result.report["volume_render"].get("view")):
        print(view_line(result.report["volume_render"].get("view")))
    print(f"report: {report}")
    view_if_asked(args, args.output)
    return 0
