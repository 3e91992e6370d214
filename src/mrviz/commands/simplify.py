"""``mrviz simplify``: quadric vertex clustering (OoCSx) as two chained MapReduce steps."""

from __future__ import annotations

import argparse

from mrviz.commands._common import (
    add_engine_args,
    engine_kwargs,
    prestart_engine,
    report_path,
    require_file,
)
from mrviz.errors import InputError


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "simplify", help="simplify a mesh by quadric vertex clustering on a regular grid",
        description="Out-of-core simplification (Lindstrom & Silva's OoCSx) as one chained "
                    "job: step 1 sums plane quadrics per grid cell, solves one vertex per "
                    "cell and keeps the triangles spanning three cells; step 2 joins them "
                    "into an indexed mesh. Memory does not grow with the input.")
    p.add_argument("input", help="triangle soup (with its .json sidecar) or .ply/.obj/.stl mesh")
    p.add_argument("-o", "--output", required=True,
                   help="OUT.ply (indexed binary PLY) or any other name for a triangle soup")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--grid", type=int, nargs="+", metavar="N",
                   help="cells per axis over the bounds: N, or NX NY NZ")
    g.add_argument("--cell", type=float, metavar="SIZE",
                   help="cubic cells of this size, aligned to multiples of SIZE")
    p.add_argument("--soup", default=None, metavar="PATH",
                   help="also write the simplified mesh as a triangle soup")
    add_engine_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    require_file(args.input)
    prestart_engine(args, ("mrviz.jobs.simplify", "mrviz.kernels.quadrics"))
    from mrviz.api import simplify

    grid = None
    if args.grid is not None:
        if len(args.grid) not in (1, 3):
            raise InputError(f"--grid: give N or NX NY NZ, got {len(args.grid)} numbers")
        grid = args.grid[0] if len(args.grid) == 1 else tuple(args.grid)
    report = report_path(args, args.output)
    result = simplify(args.input, args.output, grid=grid, cell=args.cell, soup=args.soup,
                      **engine_kwargs(args, report))
    info = result.report["simplify"]
    dims = "x".join(str(d) for d in info["grid"]["dims"])
    print(f"wrote {args.output}: {info['output_vertices']:,} vertices, "
          f"{info['output_triangles']:,} triangles from {info['input_triangles']:,} "
          f"(grid {dims}, {result.report.get('wall', 0):.2f} s)")
    if info["triangles_nonfinite"]:
        print(f"skipped {info['triangles_nonfinite']:,} triangles with non-finite coordinates")
    print(f"report: {report}")
    return 0
