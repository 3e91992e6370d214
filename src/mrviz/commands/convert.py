"""``mrviz convert``: stream a PLY/OBJ/STL mesh into a triangle soup with its sidecar."""

from __future__ import annotations

import argparse

from mrviz.commands._common import require_file


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "convert", help="convert a PLY/OBJ/STL mesh into a triangle soup",
        description="Write the triangles of a mesh as a triangle soup (36-byte records, or "
                    "48 bytes with a per-vertex scalar) plus its JSON sidecar, streaming.")
    p.add_argument("input", help="mesh file (.ply, .obj, .stl)")
    p.add_argument("-o", "--output", required=True, help="soup file (sidecar: OUTPUT.json)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--scalar", dest="scalar", action="store_true", default=None,
                   help="write the per-vertex scalar (48-byte records); error if there is none")
    g.add_argument("--no-scalar", dest="scalar", action="store_false",
                   help="drop the per-vertex scalar (36-byte records)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace whatever is at OUTPUT (default: only a previous soup)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mrviz.io.atomic import check_outputs, input_files
    from mrviz.io.meshes import mesh_to_soup
    from mrviz.io.soup import sidecar_path, soup_info

    require_file(args.input)
    check_outputs([(args.output, "soup"), (sidecar_path(args.output), "soup-sidecar")],
                  input_files(args.input), args.overwrite)
    n = mesh_to_soup(args.input, args.output, scalar=args.scalar)
    info = soup_info(args.output, scan=False)
    b = info.bounds
    where = "no finite vertices" if b is None else (
        "bounds " + " .. ".join("(" + ", ".join(f"{v:.4g}" for v in c) + ")" for c in b))
    print(f"wrote {args.output}: {n:,} triangles, {info.dtype.itemsize}-byte records, {where}")
    return 0
