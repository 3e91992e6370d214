"""``mrviz convert``: stream a PLY/OBJ/STL mesh into a triangle soup with its sidecar."""

from __future__ import annotations

import argparse
import os

from mrviz.commands._common import add_engine_args, engine_kwargs
from mrviz.errors import InputError


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "convert", help="convert a PLY/OBJ/STL mesh into a triangle soup",
        description="Write the triangles of a mesh as a triangle soup (36-byte records, or "
                    "48 bytes with a per-vertex scalar) plus its JSON sidecar, streaming. "
                    "With --order, sort a mesh or a soup along a space-filling curve of the "
                    "triangle centroids (an out-of-core MapReduce sort on the chosen engine), "
                    "so each split of the soup covers a compact part of the screen.")
    p.add_argument("input", help="mesh file (.ply, .obj, .stl), or a soup with --order; a "
                                 "volume mesh (.vtu, .vtk, .msh) with -o MESH.tets")
    p.add_argument("-o", "--output", required=True, help="soup file (sidecar: OUTPUT.json)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--scalar", dest="scalar", action="store_true", default=None,
                   help="write the per-vertex scalar (48-byte records); error if there is none")
    g.add_argument("--no-scalar", dest="scalar", action="store_false",
                   help="drop the per-vertex scalar (36-byte records)")
    p.add_argument("--order", choices=["morton"], default=None,
                   help="sort the triangles by the Morton code of their centroids")
    t = p.add_argument_group("volume meshes (-o MESH.tets)")
    t.add_argument("--point-scalar", dest="tets_scalar", default=None, metavar="NAME",
                   help="point scalar to keep (may be omitted when there is one)")
    t.add_argument("--leaf-cells", type=int, default=1 << 17, metavar="N",
                   help="most cells in one k-d leaf, the unit a map task reads (131072)")
    add_engine_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mrviz.io.atomic import check_outputs, input_files
    from mrviz.io.meshes import mesh_to_soup
    from mrviz.io.sniff import expect
    from mrviz.io.soup import sidecar_path, soup_info

    if args.order:
        return _reorder(args)
    if args.output.rstrip("/").lower().endswith(".tets"):  # volume meshes (issue 10)
        expect(args.input, ("tetmesh",), "convert -o MESH.tets")
        return _tets(args)
    kind = expect(args.input, ("mesh", "soup", "tetmesh"), "convert").kind
    if kind == "soup":
        raise InputError(f"{args.input}: already a triangle soup (--order morton sorts its "
                         "triangles along the Morton curve)")
    if kind == "tetmesh":
        raise InputError(f"{args.input}: a volume mesh converts to the .tets format "
                         f"(-o {os.path.splitext(os.path.basename(args.input))[0]}.tets), not "
                         "to a triangle soup")
    check_outputs([(args.output, "soup"), (sidecar_path(args.output), "soup-sidecar")],
                  input_files(args.input), args.overwrite)
    n = mesh_to_soup(args.input, args.output, scalar=args.scalar)
    info = soup_info(args.output, scan=False)
    b = info.bounds
    where = "no finite vertices" if b is None else (
        "bounds " + " .. ".join("(" + ", ".join(f"{v:.4g}" for v in c) + ")" for c in b))
    print(f"wrote {args.output}: {n:,} triangles, {info.dtype.itemsize}-byte records, {where}")
    return 0


def _tets(args: argparse.Namespace) -> int:
    """A volume mesh (.vtu/.vtk/.msh) into the splittable .tets format."""
    from mrviz.io.atomic import check_outputs, input_files
    from mrviz.io.tets import convert_mesh

    check_outputs([(args.output, "tets")], input_files(args.input), args.overwrite)
    n = convert_mesh(args.input, args.output, args.tets_scalar, args.leaf_cells)
    print(f"wrote {args.output}: {n:,} tetrahedra in k-d leaves of at most "
          f"{args.leaf_cells:,} cells")
    return 0


def _reorder(args: argparse.Namespace) -> int:
    from mrviz.api import reorder
    from mrviz.commands._common import report_path

    report = report_path(args, args.output)
    result = reorder(args.input, args.output, args.order, scalar=args.scalar,
                     **engine_kwargs(args, report))
    print(f"wrote {args.output}: {int(result.counters.get('triangles', 0)):,} triangles in "
          f"{args.order} order, {result.report.get('wall', 0):.2f} s; report: {report}")
    return 0
