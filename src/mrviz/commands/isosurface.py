"""``mrviz isosurface``: marching-cubes isosurfaces of a volume, many isovalues in one job."""

from __future__ import annotations

import argparse
import os
import warnings

from mrviz.commands._common import (
    add_camera_args,
    add_engine_args,
    add_surface_args,
    add_views_args,
    add_volume_args,
    camera_kwargs,
    engine_kwargs,
    positive_int,
    prestart_engine,
    report_path,
    require_file,
    surface_kwargs,
    views_kwargs,
    volume_kwargs,
)
from mrviz.errors import InputError
from mrviz.viewer import add_view_option, view_if_asked


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "isosurface", help="extract isosurfaces of a volume (marching cubes)",
        description="Marching cubes as a map-only MapReduce job: a map task takes a slab "
                    "of slices and a group of isovalues and writes its part of each surface "
                    "(an indexed PLY welded at the grid edges; triangle soups with --soup); "
                    "the parts of a surface are joined seamlessly when the job ends.")
    p.add_argument("volume", help="volume: .nii, .nii.gz, .npy, or raw data with a .json sidecar")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--levels", nargs="+", metavar="L",
                       help="isovalues (40 is the isovalue 40)")
    which.add_argument("--count", type=positive_int, metavar="N",
                       help="N isovalues evenly spaced inside the data range")
    p.add_argument("-o", "--output", default=None, metavar="OUTDIR",
                   help="output directory (iso_NNN.ply, with --soup iso_NNN.soup + .json, "
                        "isosurface.json); required unless --render is given")
    kind = p.add_mutually_exclusive_group()
    kind.add_argument("--soup", action="store_true",
                      help="also write the triangle soups (iso_NNN.soup + .json)")
    kind.add_argument("--soup-only", action="store_true",
                      help="write the triangle soups only, no PLY")
    p.add_argument("--normals", action="store_true",
                   help="per-vertex normals from the volume gradient in the PLY")
    # the spellings of the old defaults (PLY opt-in, soup opt-out) still work
    p.add_argument("--ply", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--no-soup", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--slabs", type=positive_int, default=None,
                   help="number of slabs (default: from --memory, at least one per worker)")
    p.add_argument("--render", default=None, metavar="OUT.png",
                   help="render the isosurfaces into OUT.png (or OUT.dzi) in the same job, "
                        "without writing them (several isovalues: the innermost opaque and "
                        "warm, the others glass, lighter and more see-through outwards; "
                        "--effect glass for all see-through, --effect opaque for none); "
                        "OUT.cdb (a Cinema "
                        "database) or OUT.mp4: one image per isovalue and view (--orbit, "
                        "--views), the volume read once")
    p.add_argument("--glass-outer", nargs="?", const="auto", default=None,
                   choices=["auto", "high", "low"], metavar="INNER",
                   help="with --render: which surface is the innermost, the opaque one (the "
                        "default with several isovalues in one image): the highest isovalue "
                        "(high), the lowest (low), or (auto) the one farther from the values of "
                        "the first and last slices")
    add_volume_args(p)
    add_surface_args(add_camera_args(p))
    add_views_args(p)
    add_view_option(p)
    add_engine_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    require_file(args.volume)
    prestart_engine(args, ("mrviz.jobs.isosurface", "mrviz.jobs.isosurface_parts"))
    from mrviz.jobs.isosurface import parse_count, parse_levels

    levels = parse_levels(args.levels) if args.levels is not None else None
    count = parse_count(args.count) if args.count is not None else None
    if args.output is None and args.render is None:
        raise InputError("isosurface: give -o OUTDIR for the surfaces, --render OUT.png, or both")
    if args.glass_outer and args.render is None:
        raise InputError("isosurface: --glass-outer needs --render OUT.png")
    if (args.orbit is not None or args.elevations is not None or args.views is not None) \
            and args.render is None:
        raise InputError("isosurface: --orbit, --elevations and --views need --render OUT.cdb "
                         "(or OUT.mp4)")
    if args.view and args.render is None:
        raise InputError("isosurface: --view needs --render OUT.png")
    if args.normals and args.output is None:
        raise InputError("isosurface: --normals writes normals into the PLY meshes of -o "
                         "OUTDIR; --render shades with the volume's gradient anyway "
                         "(--shading flat for facets)")
    _check_outputs(args)
    if args.output is not None:
        if args.normals and args.soup_only:
            print("mrviz: note: --normals only affects the PLY meshes; the soups hold "
                  "coordinates only")
        _extract(args, levels, count)
    if args.render is not None:
        _render(args, levels, count)
    return 0


def _report_path(args: argparse.Namespace, output: str) -> str:
    return report_path(args, output)


def _check_outputs(args: argparse.Namespace) -> None:
    """Both jobs' outputs and reports against each other and the input, before either runs."""
    from mrviz.io.atomic import check_outputs, image_outputs, input_files

    outs = []
    if args.output is not None:
        outs += [(args.output, "isosurface"), (_report_path(args, args.output), "report")]
    if args.render is not None:
        ext = os.path.splitext(args.render)[1].lower()
        outs += ([(args.render, ext[1:])] if ext in (".cdb", ".mp4") else
                 image_outputs(args.render)) + [(_report_path(args, args.render), "report")]
    check_outputs(outs, input_files(args.volume), args.overwrite)


def _warned(call):
    """``call()``, its isosurface warnings printed as ``mrviz: warning: ...``."""
    from mrviz.jobs.isosurface import IsosurfaceWarning

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", IsosurfaceWarning)
        result = call()
    for w in caught:
        if issubclass(w.category, IsosurfaceWarning):
            print(f"mrviz: warning: {w.message}")
        else:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    return result


def _extract(args: argparse.Namespace, levels, count) -> None:
    from mrviz.api import isosurface

    result = _warned(lambda: isosurface(
        args.volume, levels, args.output, ply=not args.soup_only, normals=args.normals,
        count=count, soup=args.soup or args.soup_only, slabs=args.slabs, **volume_kwargs(args),
        **engine_kwargs(args, _report_path(args, args.output))))
    summary = result.report["isosurface"]
    for row in summary["levels"]:
        iso = "nan" if row["isovalue"] is None else f"{row['isovalue']:g}"
        files = ", ".join(f for f in (row["soup"], row["ply"]) if f)
        print(f"isovalue {iso}: {row['triangles']:,} triangles -> {files}")
    total = int(result.counters.get("triangles", 0))
    rss = result.report.get("peak_rss")
    print(f"wrote {args.output}: {len(summary['levels'])} surfaces, {total:,} triangles, "
          f"{result.report.get('wall', 0):.2f} s"
          + (f", peak RSS {rss / 2**20:,.0f} MiB" if rss else ""))
    print(f"report: {_report_path(args, args.output)}")


def _render(args: argparse.Namespace, levels, count) -> None:
    from mrviz.api import render_isosurface

    view = dict(camera_kwargs(args), **surface_kwargs(args))
    view = {k: v for k, v in view.items() if v is not None}
    result = _warned(lambda: render_isosurface(
        args.volume, levels, args.render, count=count, slabs=args.slabs, **volume_kwargs(args),
        glass_outer=args.glass_outer or False, **view, **views_kwargs(args),
        **engine_kwargs(args, _report_path(args, args.render))))
    c = result.counters
    from mrviz.camera import view_line

    iso = result.report["isosurface"]
    inner = iso["unique_sorted"][iso["inner"]] if iso["inner"] is not None else None
    for row in iso["surfaces"]:
        note = "" if row["isovalue"] != inner else (
            " (innermost, opaque)" if iso["inner_opaque"] else " (innermost)")
        print(f"isovalue {row['isovalue']:g}: {row['triangles']:,} triangles{note}")

    print(f"wrote {args.render}: {int(c.get('isosurface_triangles', 0)):,} isosurface triangles "
          f"rendered, {int(c.get('fragments_generated', 0)):,} fragments, "
          f"{result.report.get('wall', 0):.2f} s")
    if result.report.get("views"):
        from mrviz.jobs.views import views_line

        print(views_line(result.report["views"]))
    if view_line(result.report["render"].get("view")):
        print(view_line(result.report["render"].get("view")))
    print(f"report: {_report_path(args, args.render)}")
    view_if_asked(args, args.render)
