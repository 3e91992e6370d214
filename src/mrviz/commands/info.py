"""``mrviz info``: what a file holds, and what to do with it.

For every input format: its kind, sizes (grid shape or counts), bounds,
spacing, scalars and their range, a histogram in the terminal, suggested
isovalues (Otsu's threshold and the boundaries between the histogram's main
modes), the up axis the file (or the data) implies, and the commands that
take it; ``--json`` for scripts (:func:`describe` from Python).
"""

from __future__ import annotations

import argparse
import json
import math
import os
from typing import Any

import numpy as np

from mrviz.commands._common import add_volume_args, require_file
from mrviz.errors import InputError

#: Above this many bytes a volume's histogram is taken from evenly spaced slices.
SAMPLE_BYTES = 256 << 20


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "info", help="describe a file: kind, size, bounds, values, histogram, isovalues, up",
        description="Describe any file mrviz reads (meshes, soups, volume meshes, volumes, "
                    "images): its kind and sizes, bounds and spacing, its scalars and their "
                    "range, a histogram, suggested isovalues (Otsu's threshold and the "
                    "boundaries between the histogram's main modes), the up axis the file or "
                    "the data implies, and which commands take it.")
    p.add_argument("input", help="a mesh, soup, volume mesh, volume or image")
    p.add_argument("--json", action="store_true", help="print JSON for scripts")
    p.add_argument("--scalar", default=None,
                   help="volume meshes: the point scalar whose histogram to show (default: "
                        "the first)")
    add_volume_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mrviz.io.tets import is_tets

    if not is_tets(args.input):
        require_file(args.input)
    d = describe(args.input, scalar=args.scalar, spacing=args.spacing, axes=args.axes)
    if args.json:
        print(json.dumps(d, indent=1))
    else:
        print("\n".join(text_lines(d)))
    return 0


# --------------------------------------------------------------------------- describe


def describe(path: str, scalar: str | None = None, spacing=None, axes: str | None = None
             ) -> dict[str, Any]:
    """What ``path`` holds, as a JSON-able dict (the fields ``mrviz info`` prints).

    Raises
    ------
    InputError
        A file mrviz does not read (the message says what it looks like).
    """
    from mrviz.io.sniff import COMMANDS, expect

    path = os.fspath(path)
    fmt = expect(path, ("mesh", "soup", "tetmesh", "tets", "volume", "image"), "info")
    if fmt.kind != "volume" and (spacing is not None or axes is not None):
        raise InputError(f"--spacing, --axes: {path} is {fmt.what}, not a volume")
    if fmt.kind != "tetmesh" and fmt.kind != "tets" and scalar is not None:
        raise InputError(f"--scalar: {path} is {fmt.what}, not a volume mesh")
    d: dict[str, Any] = {"path": path, "format": fmt.format, "what": fmt.what,
                         "kind": fmt.kind, "commands": COMMANDS.get(fmt.kind, "")}
    if fmt.kind == "mesh":
        d.update(_mesh(path))
    elif fmt.kind == "soup":
        d.update(_soup(path))
    elif fmt.kind == "tetmesh":
        d.update(_tetmesh(path, scalar))
    elif fmt.kind == "tets":
        d.update(_tets(path, scalar))
    elif fmt.kind == "volume":
        d.update(_volume(path, spacing, axes))
    else:
        d.update(_image(path))
    return d


def _bounds(pts: np.ndarray) -> list | None:
    pts = pts[np.isfinite(pts).all(axis=1)]
    if not len(pts):
        return None
    return [pts.min(0).tolist(), pts.max(0).tolist()]


def _values(h) -> dict[str, Any]:
    """The histogram section: range, counts, Otsu, modes, isovalues."""
    from mrviz.kernels.histogram import modes, otsu, suggest_levels

    if h is None:
        return {"values": None}
    return {
        "values": {"min": h.lo, "max": h.hi, "count": h.total, "nonfinite": h.nonfinite,
                   "integer": h.integer},
        "histogram": {"counts": h.counts.tolist(), "edges": h.edges.tolist()},
        "otsu": otsu(h), "modes": modes(h), "isovalues": suggest_levels(h),
    }


def _mesh(path: str) -> dict[str, Any]:
    from mrviz.camera import infer_up
    from mrviz.io.meshes import read_mesh, weld
    from mrviz.kernels.histogram import histogram

    m = read_mesh(path)
    used = np.unique(m.faces) if len(m.faces) else np.empty(0, np.int64)
    b = _bounds(m.vertices[used])
    up, why = infer_up(m.triangles(), None if b is None else np.array(b),
                       "z" if path.lower().endswith(".stl") else "y")
    distinct = len(weld(m.vertices, m.faces)[1]) if len(m.faces) else 0
    out: dict[str, Any] = {"vertices": distinct, "triangles": int(len(m.faces)),
                           "bounds": b, "normals": m.normals is not None,
                           "scalar": None, "up": up, "up_from": why}
    if m.scalars is not None:
        out["scalar"] = "per-vertex scalar"
        out.update(_values(histogram([m.scalars[used]])))
    return out


def _soup(path: str) -> dict[str, Any]:
    from mrviz.camera import infer_up
    from mrviz.io.soup import iter_soup, soup_info, soup_source
    from mrviz.jobs.render import _sample_triangles
    from mrviz.kernels.histogram import histogram

    info = soup_info(path)
    b = None if info.bounds is None else np.asarray(info.bounds).tolist()
    sample = _sample_triangles(soup_source(path), 1 << 16)
    up, why = infer_up(sample, None if b is None else np.array(b), "y")
    out: dict[str, Any] = {"triangles": info.count, "bounds": b, "scalar": None,
                           "record_bytes": info.dtype.itemsize, "up": up, "up_from": why}
    if info.scalar:
        out["scalar"] = "per-vertex scalar"
        rng = info.scalar_range
        out.update(_values(histogram((s for _, s in iter_soup(path)), rng)))
    return out


def _point_data(path: str) -> dict[str, np.ndarray]:
    import contextlib
    import io

    import meshio

    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        mesh = meshio.read(path)
    out = {}
    for name, a in mesh.point_data.items():
        a = np.asarray(a, np.float64)
        out[name] = a if a.ndim == 1 else (a[:, 0] if a.shape[1] == 1
                                           else np.linalg.norm(a.reshape(len(a), -1), axis=1))
    return out


def _tetmesh(path: str, scalar: str | None) -> dict[str, Any]:
    from mrviz.io.tetmesh import read_tetmesh
    from mrviz.kernels.histogram import histogram

    data = _point_data(path)
    if not data:
        raise InputError(f"{path}: the mesh has no point data")
    name = scalar if scalar is not None else sorted(data)[0]
    mesh = read_tetmesh(path, name)
    scalars = {k: {"min": float(np.nanmin(v)), "max": float(np.nanmax(v))}
               for k, v in sorted(data.items()) if np.isfinite(v).any()}
    out: dict[str, Any] = {"points": int(len(mesh.points)), "tetrahedra": int(len(mesh.tets)),
                           "bounds": _bounds(np.asarray(mesh.points)), "scalars": scalars,
                           "scalar": mesh.scalar_name, "up": "z",
                           "up_from": "the convention of CFD meshes"}
    out.update(_values(histogram([mesh.scalar])))
    return out


def _tets(path: str, scalar: str | None) -> dict[str, Any]:
    from mrviz.io.tets import open_tets
    from mrviz.kernels.histogram import histogram

    t = open_tets(path)
    if scalar is not None and scalar != t.scalar_name:
        raise InputError(f"{path}: holds the point scalar {t.scalar_name!r}, not {scalar!r}")
    values = np.memmap(os.path.join(path, "scalar.f64"), "<f8", mode="r")
    out: dict[str, Any] = {"tetrahedra": int(t.cells), "leaves": len(t.leaves),
                           "bounds": np.asarray(t.bounds).tolist(), "scalar": t.scalar_name,
                           "up": "z", "up_from": "the convention of CFD meshes"}
    out.update(_values(histogram([values], t.scalar_range)))
    return out


def _volume(path: str, spacing, axes) -> dict[str, Any]:
    from mrviz.io.volume import open_volume
    from mrviz.jobs.isosurface_render import volume_bounds
    from mrviz.kernels.histogram import histogram

    v = open_volume(path, spacing=spacing, axes=axes)
    nz = v.shape[0]
    step = max(1, math.ceil(v.nbytes / SAMPLE_BYTES))
    per = max(1, (64 << 20) // max(1, v.slice_bytes))

    def slabs():
        if step == 1:
            for z in range(0, nz, per):
                yield v.read_slab(z, z + per)
        else:
            for z in range(0, nz, step):
                yield v.read_slab(z, z + 1)

    h = histogram(_Reiterable(slabs))
    sizes = {w: v.shape[v.axes.index(w)] for w in "xyz"}
    out: dict[str, Any] = {
        "shape": [sizes["x"], sizes["y"], sizes["z"]], "dtype": np.dtype(v.dtype).name,
        "byte_order": {"<": "little", ">": "big", "|": "none", "=": "native"}[
            np.dtype(v.dtype).byteorder],
        "spacing": list(v.spacing), "origin": list(v.origin),
        "bounds": volume_bounds(v).tolist(),
        "scaling": None if v.scale is None else {"slope": v.scale[0], "intercept": v.scale[1]},
        "sampled_slices": None if step == 1 else step,
        "up": v.up or "z",
        "up_from": ("the file's orientation (superior)" if v.front else "the file's \"up\"")
        if v.up else "the convention of scans (slices stacked along z)",
        "front": v.front or None,
    }
    out.update(_values(h))
    return out


class _Reiterable:
    """An iterable that calls ``make()`` anew for each pass."""

    def __init__(self, make):
        self.make = make

    def __iter__(self):
        return iter(self.make())


def _image(path: str) -> dict[str, Any]:
    from mrviz.viewer.page import find_report

    out: dict[str, Any] = {"report": find_report(path)}
    if path.lower().endswith(".png"):
        from PIL import Image

        with Image.open(path) as im:
            out.update(size=list(im.size), mode=im.mode)
    return out


# --------------------------------------------------------------------------- text


def _fmt(v: float) -> str:
    return f"{v:.6g}"


def _box(b) -> str:
    return "[" + ", ".join(_fmt(x) for x in b[0]) + "] .. [" + ", ".join(
        _fmt(x) for x in b[1]) + "]"


def text_lines(d: dict[str, Any]) -> list[str]:
    """The lines ``mrviz info`` prints for :func:`describe`'s dict."""
    from mrviz.kernels.histogram import Histogram, sparkbars

    out = [f"{d['path']}: {d['what']}"]

    def row(key: str, value: str) -> None:
        out.append(f"  {key:<10} {value}")

    k = d["kind"]
    if k == "volume":
        sx, sy, sz = d["shape"]
        row("grid", f"{sx} x {sy} x {sz} voxels (x, y, z), {d['dtype']}"
            + (f" ({d['byte_order']}-endian)" if d["byte_order"] in ("little", "big") else ""))
        row("spacing", " x ".join(_fmt(s) for s in d["spacing"])
            + "   origin " + ", ".join(_fmt(s) for s in d["origin"]))
        if d["scaling"]:
            row("scaling", f"value = {_fmt(d['scaling']['slope'])} * stored + "
                f"{_fmt(d['scaling']['intercept'])}")
    elif k == "mesh":
        row("size", f"{d['vertices']:,} distinct vertices, {d['triangles']:,} triangles"
            + (", with normals" if d["normals"] else ""))
    elif k == "soup":
        row("size", f"{d['triangles']:,} triangles ({d['record_bytes']}-byte records)")
    elif k == "tetmesh":
        row("size", f"{d['points']:,} points, {d['tetrahedra']:,} tetrahedra")
    elif k == "tets":
        row("size", f"{d['tetrahedra']:,} tetrahedra in {d['leaves']} leaves")
    elif k == "image":
        if "size" in d:
            row("size", f"{d['size'][0]} x {d['size'][1]} pixels, {d['mode']}")
        row("report", d["report"] or "none found")
    if d.get("bounds"):
        row("bounds", _box(d["bounds"]))
    if d.get("scalars"):
        row("scalars", ", ".join(f"{n} [{_fmt(r['min'])}, {_fmt(r['max'])}]"
                                 for n, r in d["scalars"].items()))
    vals = d.get("values")
    if vals:
        what = f" of {d['scalar']}" if d.get("scalar") else ""
        row("values", f"{_fmt(vals['min'])} .. {_fmt(vals['max'])}{what} ({vals['count']:,}"
            + (" voxels" if k == "volume" else " values")
            + (f", {vals['nonfinite']:,} NaN or infinite" if vals["nonfinite"] else "")
            + (f"; every {d['sampled_slices']}th slice" if d.get("sampled_slices") else "")
            + ")")
        h = Histogram(np.asarray(d["histogram"]["counts"]), np.asarray(d["histogram"]["edges"]),
                      vals["count"])
        row("histogram", "(counts on a log scale)")
        out += ["    " + line for line in sparkbars(h)]
        row("otsu", _fmt(d["otsu"]))
        row("modes", ", ".join(_fmt(m) for m in d["modes"]))
        levels = " ".join(_fmt(v) for v in d["isovalues"])
        if k == "volume":
            row("isovalues", f"{levels}   (mrviz isosurface {d['path']} --levels {levels})")
        else:
            row("isovalues", levels)
    if d.get("up"):
        row("up", f"{d['up']} ({d['up_from']})"
            + (f", front {d['front']} (anterior)" if d.get("front") else ""))
    if d.get("commands"):
        row("commands", d["commands"])
    return out
