"""Benchmark of ``mrviz.volume_render`` (issue 6) against VTK's volume mappers.

Inputs

* the reactor mesh ``../shared/data/reactor_tets.vtu`` (44,832 tets, scalar Temp);
* a synthetic tetrahedral mesh: the voxels of an ``n^3``-sample grid split
  into 6 tets each (``n = 97``: 5.3M tets), with a smooth field;
* a synthetic ``512^3`` float32 grid (the same kind of field) written as ``.npy``.

Runs, in one process (VTK renders offscreen through EGL on Mesa's llvmpipe):

* tets at 1024^2 and 4096^2: mrviz ``faces`` on the local engine with 1 and 2
  workers; VTK ``vtkProjectedTetrahedraMapper`` and
  ``vtkUnstructuredGridVolumeRayCastMapper`` (timed around ``Render()``, after
  one warm-up render, so their setup is not counted);
* the grid at 1024^2: mrviz ``bricks`` and ``faces`` (voxels as faces, the
  paper's method) with 1 and 2 workers; VTK ``vtkFixedPointVolumeRayCastMapper``
  and ``vtkSmartVolumeMapper``;

and prints cells/s, fragments/s (faces), rays/s (bricks), the ratios (mrviz 1
worker against the fastest VTK mapper, bricks against faces, 2 workers against
1) and, as a second independent check, the mean absolute RGB difference
(0..255) between mrviz's image and each VTK mapper's on the same camera and
transfer function (VTK's opacity per unit distance ``1 - exp(-sigma)`` for
our extinction ``sigma``; its ray casters sample, PT approximates, so a few
levels of difference are expected). mrviz times are the whole job's wall time
(worker start, face extraction, map, shuffle, reduce, PNG).

Full scale (hours on 2 cores; the 4096^2 faces runs shuffle ~5 GB, the
512^3 voxel-faces run far more: it is the paper's slow path)::

    python benchmarks/bench_volume_render.py --out bench_volume_results.json

Quick check of the whole pipeline at a reduced size (17^3-sample synthetic
mesh, 64^3 grid, 128^2 / 256^2 images)::

    python benchmarks/bench_volume_render.py --quick

Peers: ``pip install vtk`` (skipped with a note when missing).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time

import numpy as np
from _common import DATA

HERE = os.path.dirname(os.path.abspath(__file__))
REACTOR = os.path.join(DATA, "reactor_tets.vtu")
#: Default of --vtk-max-work: cells x pixels above which the VTK tet mappers are not run.
VTK_MAX_WORK = 6e12


def field(n: int) -> np.ndarray:
    """A smooth test field on an ``n^3`` grid, values about -1.5 .. 1.5, float32."""
    t = np.linspace(0.0, 1.0, n, dtype=np.float32)
    z, y, x = t[:, None, None], t[None, :, None], t[None, None, :]
    return (np.sin(6 * x) * np.cos(5 * y) + 0.5 * np.sin(7 * z + 2 * x)).astype(np.float32)


# --------------------------------------------------------------------------- mrviz


def run_mrviz(inp, out, size, workers, **kw) -> dict:
    from mrviz.api import volume_render

    t = time.perf_counter()
    res = volume_render(inp, out, size=size, engine="local", workers=workers,
                        background="black", **kw)
    wall = time.perf_counter() - t
    c = res.counters
    st = res.report["steps"][0]
    return {"wall": wall, "job_wall": res.report.get("wall"),
            "map_wall": st["map"]["wall"], "map_cpu": st["map"]["cpu"],
            "reduce_wall": st["reduce"]["wall"], "method": res.report["volume_render"]["method"],
            "ray_samples": int(c.get("ray_samples", 0)),
            "fragments": int(c.get("fragments_generated", 0)),
            "rays": int(c.get("rays", 0)), "partials": int(c.get("partials", 0)),
            "faces": int(c.get("faces", 0)), "peak_rss": res.report.get("peak_rss")}


# --------------------------------------------------------------------------- VTK


def vtk_available() -> bool:
    try:
        import vtk  # noqa: F401
    except ImportError:
        return False
    return True


def _vtk_props(res, unit: float = 1.0):
    import vtk

    ctf = vtk.vtkColorTransferFunction()
    otf = vtk.vtkPiecewiseFunction()
    for x, c, s in zip(res.xs, res.rgb, res.sigma, strict=True):
        ctf.AddRGBPoint(float(x), *map(float, c))
        otf.AddPoint(float(x), float(1.0 - math.exp(-s * unit)))
    prop = vtk.vtkVolumeProperty()
    prop.SetColor(ctf)
    prop.SetScalarOpacity(otf)
    prop.SetScalarOpacityUnitDistance(unit)
    prop.SetInterpolationTypeToLinear()
    prop.ShadeOff()
    return prop


def run_vtk(data, mapper_name: str, cam, res, repeat: int = 2, step: float | None = None
            ) -> tuple[float, np.ndarray]:
    """Seconds per ``Render()`` and the (h, w, 3) uint8 image.

    ``step``: the ray casters' sampling distance (world units), fixed (no
    automatic adjustment), so they take the samples mrviz takes.
    """
    import vtk
    from vtk.util import numpy_support as ns

    mapper = getattr(vtk, mapper_name)()
    mapper.SetInputData(data)
    if step is not None and hasattr(mapper, "SetSampleDistance"):
        mapper.SetSampleDistance(step)
        if hasattr(mapper, "AutoAdjustSampleDistancesOff"):
            mapper.AutoAdjustSampleDistancesOff()
        if hasattr(mapper, "SetImageSampleDistance"):
            mapper.SetImageSampleDistance(1.0)
    vol = vtk.vtkVolume()
    vol.SetMapper(mapper)
    vol.SetProperty(_vtk_props(res))
    ren = vtk.vtkRenderer()
    ren.SetBackground(0, 0, 0)
    ren.AddVolume(vol)
    win = vtk.vtkRenderWindow()
    win.SetOffScreenRendering(1)
    win.AddRenderer(ren)
    win.SetSize(cam.width, cam.height)
    c = ren.GetActiveCamera()
    c.SetPosition(*cam.eye)
    c.SetFocalPoint(*cam.target)
    c.SetViewUp(*cam.up)
    c.SetViewAngle(cam.fov)
    if cam.ortho:
        c.ParallelProjectionOn()
        c.SetParallelScale(cam.ortho_height / 2)
    ren.ResetCameraClippingRange()
    win.Render()  # warm-up: uploads, sorting structures
    t = time.perf_counter()
    c = time.process_time()
    for _ in range(repeat):
        win.Render()
    sec = (time.perf_counter() - t) / repeat
    run_vtk.cpu = (time.process_time() - c) / repeat  # all of VTK's threads
    w2i = vtk.vtkWindowToImageFilter()
    w2i.SetInput(win)
    w2i.ReadFrontBufferOff()
    w2i.Update()
    img = ns.vtk_to_numpy(w2i.GetOutput().GetPointData().GetScalars())
    img = img.reshape(cam.height, cam.width, -1)[::-1, :, :3]  # VTK rows go up
    win.Finalize()
    return sec, img


def vtk_ugrid(mesh):
    import vtk
    from vtk.util import numpy_support as ns

    ug = vtk.vtkUnstructuredGrid()
    pts = vtk.vtkPoints()
    pts.SetData(ns.numpy_to_vtk(np.ascontiguousarray(mesh.points, np.float64), deep=1))
    ug.SetPoints(pts)
    t = np.ascontiguousarray(mesh.tets, np.int64)
    cells = vtk.vtkCellArray()
    offsets = np.arange(0, 4 * len(t) + 1, 4, dtype=np.int64)
    cells.SetData(ns.numpy_to_vtkIdTypeArray(offsets, deep=1),
                  ns.numpy_to_vtkIdTypeArray(t.ravel(), deep=1))
    ug.SetCells(vtk.VTK_TETRA, cells)
    s = ns.numpy_to_vtk(np.ascontiguousarray(mesh.scalar, np.float32), deep=1)
    s.SetName("s")
    ug.GetPointData().SetScalars(s)
    return ug


def vtk_image(values):
    import vtk
    from vtk.util import numpy_support as ns

    nz, ny, nx = values.shape
    img = vtk.vtkImageData()
    img.SetDimensions(nx, ny, nz)
    s = ns.numpy_to_vtk(np.ascontiguousarray(values, np.float32).ravel(), deep=1)
    s.SetName("s")
    img.GetPointData().SetScalars(s)
    return img


# --------------------------------------------------------------------------- driver


def _diff(png: str, ref: np.ndarray) -> float:
    from mrviz.io.image import read_png

    return float(np.abs(read_png(png)[..., :3].astype(int) - ref.astype(int)).mean())


def bench_tets(name, mesh, sizes, tmp, rows, use_vtk, tf, vtk_max_work=VTK_MAX_WORK,
               faces_too=False):
    """mrviz ``cells`` on the mesh converted to ``.tets`` (the conversion timed
    apart, as VTK's data loading is), beside VTK's tet mappers; ``faces`` (the
    oracle) too when asked: the mean difference to it is printed."""
    from mrviz.io.tets import write_tets
    from mrviz.jobs.volume_render import build_volume_job

    tets = os.path.join(tmp, f"{name.split()[0]}.tets")
    t = time.perf_counter()
    write_tets(mesh, tets)
    convert = time.perf_counter() - t
    print(f"  {name}: converted to .tets in {convert:.2f}s")
    ug = vtk_ugrid(mesh) if use_vtk else None
    volume_render_warm(tets, tmp, tf, methods=("cells",))
    for size in sizes:
        out = os.path.join(tmp, f"{name.split()[0]}_{size[0]}.png")
        r1 = run_mrviz(tets, out, size, 1, tf=tf)
        r2 = run_mrviz(tets, out, size, 2, tf=tf)
        row = {"input": name, "method": "cells", "cells": len(mesh.tets), "size": list(size),
               "convert_seconds": convert, "mrviz_w1": r1, "mrviz_w2": r2,
               "cells_per_s_w1": len(mesh.tets) / r1["wall"],
               "fragments_per_s_w1": r1["fragments"] / r1["wall"],
               "w2_over_w1": r1["wall"] / r2["wall"]}
        if faces_too:
            ref = os.path.join(tmp, f"{name.split()[0]}_{size[0]}_faces.png")
            rf = run_mrviz(mesh, ref, size, 2, tf=tf)
            row["faces_w2"] = rf
            row["cells_vs_faces_mean_abs_rgb_diff"] = _diff(out, _read_rgb(ref))
            print(f"  faces (the oracle) w2 {rf['wall']:.2f}s; cells vs faces mean |RGB diff| "
                  f"{row['cells_vs_faces_mean_abs_rgb_diff']:.3f}/255")
        work = len(mesh.tets) * size[0] * size[1]
        if use_vtk and work > vtk_max_work:
            row["vtk_skipped"] = (f"{len(mesh.tets):,} cells x {size[0]}^2 pixels is above "
                                  f"--vtk-max-work {vtk_max_work:.0e}")
            print(f"  VTK skipped: {row['vtk_skipped']}")
        elif use_vtk:
            _, plan = build_volume_job(tets, out, size=size, tf=tf)
            res = _resolved(tf, mesh)
            for mp in ("vtkProjectedTetrahedraMapper", "vtkUnstructuredGridVolumeRayCastMapper"):
                try:
                    sec, img = run_vtk(ug, mp, plan.camera, res)
                    row[mp] = {"seconds": sec, "cpu": run_vtk.cpu,
                               "mean_abs_rgb_diff": _diff(out, img)}
                except Exception as e:  # a peer failing is reported, not fatal
                    row[mp] = {"error": str(e)[:200]}
            best = min((v["seconds"] for k, v in row.items() if k.startswith("vtk")
                        and "seconds" in v), default=None)
            row["vtk_best_over_mrviz_w1"] = best and best / r1["wall"]
            row["vtk_best_over_mrviz_w2"] = best and best / r2["wall"]
        rows.append(row)
        _print_row(row)


def _read_rgb(png):
    from mrviz.io.image import read_png

    return read_png(png)[..., :3]


def field_block(n, k0, k1, j0, j1, i0, i1):
    """Samples ``[k0:k1, j0:j1, i0:i1]`` of :func:`field` (n) without the rest."""
    t = np.linspace(0.0, 1.0, n, dtype=np.float32)
    z, y, x = t[k0:k1, None, None], t[None, j0:j1, None], t[None, None, i0:i1]
    return (np.sin(6 * x) * np.cos(5 * y) + 0.5 * np.sin(7 * z + 2 * x)).astype(np.float32)


def write_synthetic_tets(path, n, leaf=32):
    """The voxels of an ``n^3``-sample field as 6 tets each, written to ``.tets``
    leaf by leaf (boxes of ``leaf^3`` voxels): the mesh is never whole in memory."""
    from mrviz.io.tetmesh import grid_to_tets
    from mrviz.io.tets import TetsWriter

    w = TetsWriter(path, "s", f"synthetic {n}^3")
    try:
        for k0 in range(0, n - 1, leaf):
            for j0 in range(0, n - 1, leaf):
                for i0 in range(0, n - 1, leaf):
                    k1, j1, i1 = (min(n, v + leaf + 1) for v in (k0, j0, i0))
                    sub = field_block(n, k0, k1, j0, j1, i0, i1)
                    t = grid_to_tets(sub, spacing=(1.0,) * 3, origin=(i0, j0, k0))
                    w.add_leaf(t.points, t.scalar, t.tets)
        return w.close()
    except BaseException:
        w.abort()
        raise


def bench_huge(n, size, tmp, rows, tf, workers=2, memory=None):
    """A tet mesh larger than one task's memory, written to ``.tets`` leaf by
    leaf and rendered from it; prints the whole job's peak RSS."""
    path = os.path.join(tmp, f"synthetic_{n}.tets")
    t = time.perf_counter()
    cells = write_synthetic_tets(path, n)
    gen = time.perf_counter() - t
    nbytes = sum(os.path.getsize(os.path.join(path, f)) for f in os.listdir(path))
    print(f"  synthetic {n}^3: {cells:,} tets, {nbytes / 2**30:.2f} GiB of .tets written in "
          f"{gen:.1f}s")
    out = os.path.join(tmp, f"huge_{size}.png")
    kw = {"memory": memory} if memory else {}
    r = run_mrviz(path, out, (size, size), workers, tf=tf, **kw)
    row = {"input": f"synthetic {n}^3 .tets", "method": "cells", "cells": cells,
           "tets_bytes": nbytes, "size": [size, size], "mrviz": r}
    print(f"  rendered at {size}^2 with {workers} workers: {r['wall']:.1f}s, map "
          f"{r['map_wall']:.1f}s ({r['map_cpu']:.1f}s cpu), peak RSS "
          f"{(r['peak_rss'] or 0) / 2**20:.0f} MiB (all processes), "
          f"{r['fragments']:,} fragments")
    rows.append(row)


def bench_grid(npy, values, size, tmp, rows, use_vtk, tf, faces_too=True):
    from mrviz.jobs.volume_render import build_volume_job

    walls = {}
    volume_render_warm(npy, tmp, tf)
    for method in ("rays", "bricks", "faces") if faces_too else ("rays", "bricks"):
        out = os.path.join(tmp, f"grid_{method}.png")
        r1 = run_mrviz(npy, out, size, 1, method=method, tf=tf)
        r2 = run_mrviz(npy, out, size, 2, method=method, tf=tf)
        walls[method] = r1["wall"]
        row = {"input": "grid " + "x".join(map(str, values.shape[::-1])), "method": method,
               "cells": int(np.prod(np.array(values.shape) - 1)),
               "size": list(size), "mrviz_w1": r1, "mrviz_w2": r2,
               "cells_per_s_w1": float(np.prod(np.array(values.shape) - 1)) / r1["wall"],
               "w2_over_w1": r1["wall"] / r2["wall"]}
        if method in ("bricks", "rays"):
            row["rays_per_s_w1"] = r1["rays"] / r1["wall"]
        else:
            row["fragments_per_s_w1"] = r1["fragments"] / r1["wall"]
        if use_vtk and method == "rays":
            _, plan = build_volume_job(npy, out, size=size, tf=tf)
            from mrviz.kernels import transfer as TFN

            res = TFN.get(tf).resolve((float(values.min()), float(values.max())),
                                      float(np.linalg.norm(np.array(values.shape) - 1)))
            img_data = vtk_image(values)
            for mp in ("vtkFixedPointVolumeRayCastMapper", "vtkSmartVolumeMapper"):
                try:
                    sec, img = run_vtk(img_data, mp, plan.camera, res, step=plan.step)
                    row[mp] = {"seconds": sec, "cpu": run_vtk.cpu,
                               "mean_abs_rgb_diff": _diff(out, img)}
                except Exception as e:
                    row[mp] = {"error": str(e)[:200]}
            best = min((v["seconds"] for k, v in row.items() if k.startswith("vtk")
                        and "seconds" in v), default=None)
            row["vtk_best_over_mrviz_w1"] = best and best / r1["wall"]
            row["vtk_best_over_mrviz_w2"] = best and best / r2["wall"]
        rows.append(row)
        _print_row(row)
    if "rays" in walls and "bricks" in walls:
        print(f"  rays speed-up over bricks (1 worker): {walls['bricks'] / walls['rays']:.1f}x")
    if "faces" in walls:
        print(f"  bricks speed-up over faces (1 worker): {walls['faces'] / walls['bricks']:.1f}x")
        rows.append({"bricks_over_faces": walls["faces"] / walls["bricks"]})


def volume_render_warm(inp, tmp, tf, methods=("rays", "bricks")):
    """One small untimed render per method (numba's cache and the page cache),
    as the VTK mappers get a warm-up render."""
    from mrviz.api import volume_render

    for method in methods:
        volume_render(inp, os.path.join(tmp, "warm.png"), size=(32, 32), engine="inline",
                      method=method, tf=tf)


def _resolved(tf, mesh):
    from mrviz.kernels import transfer as TFN

    b = mesh.bounds
    return TFN.get(tf).resolve((float(mesh.scalar.min()), float(mesh.scalar.max())),
                               float(np.linalg.norm(b[1] - b[0])))


def _print_row(row):
    r1, r2 = row["mrviz_w1"], row["mrviz_w2"]
    rate = (f"{row['fragments_per_s_w1'] / 1e6:.2f} Mfrag/s" if "fragments_per_s_w1" in row
            else f"{row['rays_per_s_w1'] / 1e6:.2f} Mrays/s")
    line = (f"{row['input']:>14} {row['method']:>6} {row['size'][0]:>5}^2  "
            f"w1 {r1['wall']:7.2f}s  w2 {r2['wall']:7.2f}s  w2/w1 {row['w2_over_w1']:.2f}x  "
            f"{row['cells_per_s_w1'] / 1e6:.2f} Mcells/s  {rate}")
    line += (f"\n{'':>22}mrviz w2: map {r2['map_wall']:.2f}s wall, {r2['map_cpu']:.2f}s cpu "
             f"(all tasks), reduce {r2['reduce_wall']:.2f}s wall, method {r2['method']}")
    if r2.get("ray_samples"):
        line += f", {r2['ray_samples'] / 1e6:.0f}M samples"
    for k, v in row.items():
        if k.startswith("vtk") and isinstance(v, dict):
            line += (f"\n{'':>22}{k}: " + (f"{v['seconds']:.2f}s"
                                           + (f" ({v['cpu']:.2f}s cpu)" if "cpu" in v else "")
                                           + f", mean |RGB diff| {v['mean_abs_rgb_diff']:.1f}/255"
                                           if "seconds" in v else v["error"]))
    if row.get("vtk_best_over_mrviz_w1"):
        line += f"\n{'':>22}fastest VTK / mrviz w1 = {row['vtk_best_over_mrviz_w1']:.2f}x"
    if row.get("vtk_best_over_mrviz_w2"):
        line += f"\n{'':>22}fastest VTK / mrviz w2 = {row['vtk_best_over_mrviz_w2']:.2f}x"
    print(line, flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="reduced sizes (a minute or two)")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    ap.add_argument("--tf", default="viridis")
    ap.add_argument("--no-vtk", action="store_true")
    ap.add_argument("--tet-n", type=int, default=None,
                    help="samples per side of the synthetic tet mesh (6 (n-1)^3 tets; default 97)")
    ap.add_argument("--tet-sizes", type=int, nargs="+", default=None,
                    help="image sides for the tet meshes (default 1024 4096)")
    ap.add_argument("--grid", type=int, default=None, help="grid side (default 512)")
    ap.add_argument("--no-tets", action="store_true", help="only the structured grid")
    ap.add_argument("--no-grid", action="store_true", help="skip the structured grid")
    ap.add_argument("--huge", type=int, default=None, metavar="N",
                    help="also a synthetic N^3-sample tet mesh (6 (N-1)^3 tets; 205: 50.9M) "
                         "written as .tets leaf by leaf and rendered at --huge-size")
    ap.add_argument("--huge-size", type=int, default=2048)
    ap.add_argument("--huge-memory", default=None, help="--memory of the huge render")
    ap.add_argument("--no-grid-faces", action="store_true",
                    help="skip the grid's voxels-as-faces runs (the paper's slow path)")
    ap.add_argument("--grid-only", default=None, metavar="VOLUME",
                    help="a volume file (e.g. a NIfTI MRI) instead of the synthetic grid")
    ap.add_argument("--vtk-max-work", type=float, default=VTK_MAX_WORK,
                    help="skip the VTK tet mappers above cells x pixels (default 6e12: "
                         "5.3M tets at 1024^2 runs, at 4096^2 it does not)")
    args = ap.parse_args(argv)
    from mrviz.engines.forkserver import prestart

    prestart(("mrviz.jobs.volume_render",))  # as `mrviz volume-render` does

    from mrviz.io.tetmesh import grid_to_tets, read_tetmesh

    use_vtk = not args.no_vtk and vtk_available()
    if not use_vtk:
        print("VTK peers skipped (pip install vtk)")
    tet_sizes = [(128, 128), (256, 256)] if args.quick else [(1024, 1024), (4096, 4096)]
    if args.tet_sizes:
        tet_sizes = [(t, t) for t in args.tet_sizes]
    nsyn = args.tet_n or (17 if args.quick else 97)
    ngrid = args.grid or (64 if args.quick else 512)
    gsize = (128, 128) if args.quick else (1024, 1024)
    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="bench_volume_") as tmp:
        if not args.no_tets:
            reactor = read_tetmesh(REACTOR, "Temp")
            bench_tets("reactor", reactor, tet_sizes, tmp, rows, use_vtk, args.tf,
                       args.vtk_max_work, faces_too=True)
            syn = grid_to_tets(field(nsyn))
            print(f"synthetic mesh: {len(syn.tets):,} tets")
            bench_tets(f"synthetic {nsyn}^3", syn, tet_sizes, tmp, rows, use_vtk, args.tf,
                       args.vtk_max_work)
            del syn
        if args.huge:
            from mrviz.commands._common import parse_size

            bench_huge(args.huge, args.huge_size, tmp, rows, args.tf,
                       memory=parse_size(args.huge_memory) if args.huge_memory else None)
        if args.no_grid:
            pass
        elif args.grid_only:
            from mrviz.io.volume import open_volume

            vol = open_volume(args.grid_only)
            values = vol.read_slab(0, vol.shape[0]).astype(np.float32)
            npy = os.path.join(tmp, "grid.npy")  # VTK and mrviz see the same float32 samples
            np.save(npy, values)
        else:
            values = field(ngrid)
            npy = os.path.join(tmp, "grid.npy")
            np.save(npy, values)
        if not args.no_grid:
            bench_grid(npy, values, gsize, tmp, rows, use_vtk, args.tf,
                       faces_too=not args.no_grid_faces)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rows, f, indent=1, default=float)
        print(f"results: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
