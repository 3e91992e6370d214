"""Benchmark of ``mrviz volume-render`` (issue 19) against VTK's volume mappers.

mrviz is timed as a user times it: the command from the shell (``mrviz
volume-render ...``), best of ``--repeat`` after one untimed warm-up run
(numba's cache and the page cache warm), in a fresh process
(``MRVIZ_SERVER=0``) and, with ``--server both`` (the default), also through
the warm server (a private one, started by the warm-up run, stopped at the
end): what a user gets from the second command on. Its job report gives the
job's own wall time, the ray samples (grids) and the map CPU, hence samples
per second per core. VTK renders offscreen (EGL / llvmpipe) in this process
with 2 threads, timed around ``Render()`` after a warm-up render (its reading
and setup are not counted), at the same sample distance and with the same
transfer function (VTK's opacity per unit distance ``1 - exp(-sigma)`` for our
extinction ``sigma`` at every control point).

Inputs (``--inputs``, default all but ``big``):

``head`` / ``head-color``
    the real MRI ``t1_head_256.nii.gz`` (256^3 uint8) with the grey ramp of
    the issue (VTK opacity 0 -> 0.5 per unit length, given to mrviz as a TF
    file of the equivalent extinction) / the ``viridis`` preset;
``reactor``
    the real CFD mesh ``reactor_tets.vtu`` (44,832 tets, scalar Temp), given
    to mrviz as the ``.vtu`` (cells method, k-d leaves in memory);
``tets5m``
    a synthetic 5.3 M-tet mesh (the voxels of a 97^3 field, 6 tets each)
    written as a ``.vtu``;
``grid512``
    a synthetic 512^3 float32 field as ``.npy``;
``big``
    a synthetic 1024^3 uint16 raw volume (2 GiB) at 2048^2; prints the
    peak RSS of the command's process tree (VTK is not run: it needs the
    volume whole in memory, 2 GiB plus its own copies).

Every row prints the command's wall, the job's wall (for grids split into
the task's scan + table and its cast), samples per core-second, the map
task alone in this process (no command, no engine: the kernel's share; grids
on 1 and 2 threads), each VTK mapper's time and image difference (mean |RGB|
0..255), and the ratio fastest-VTK / mrviz; with ``--workers 1 2`` also 2
workers over one.

Example (the issue's table, about 10 minutes)::

    python benchmarks/bench_volume_render.py --sizes 1024 4096 --json out.json

Peers: ``pip install vtk``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
from _common import DATA, uptime

HEAD = os.path.join(DATA, "t1_head_256.nii.gz")
REACTOR = os.path.join(DATA, "reactor_tets.vtu")
INPUTS = ("head", "head-color", "reactor", "tets5m", "grid512", "big")


def field(n: int, k0: int = 0, k1: int | None = None) -> np.ndarray:
    """Planes ``k0 .. k1 - 1`` of a smooth test field on an ``n^3`` grid,
    values about -1.5 .. 1.5, float32."""
    t = np.linspace(0.0, 1.0, n, dtype=np.float32)
    z, y, x = t[k0:k1, None, None], t[None, :, None], t[None, None, :]
    return (np.sin(6 * x) * np.cos(5 * y) + 0.5 * np.sin(7 * z + 2 * x)).astype(np.float32)


def grey_tf(path: str, lo: float, hi: float, top_opacity: float = 0.5, n: int = 17) -> str:
    """A TF file: grey ramp over ``lo .. hi``, VTK opacity ``0 -> top_opacity``
    per unit length as the extinction ``-ln(1 - opacity)`` at ``n`` points."""
    pts = []
    for t in np.linspace(0.0, 1.0, n):
        pts.append([lo + t * (hi - lo), t, t, t, -math.log(1.0 - top_opacity * t)])
    with open(path, "w") as f:
        json.dump({"points": pts, "scalar": "data", "length": "world"}, f)
    return path


# --------------------------------------------------------------------------- mrviz


def mrviz_command(inp: str, out: str, size: int, workers: int, extra: list[str]) -> list[str]:
    return ["mrviz", "volume-render", inp, "-o", out, "--size", f"{size}x{size}",
            "--workers", str(workers), "--background", "black", "--no-progress",
            "--overwrite", *extra]


def time_command(cmd: list[str], repeat: int, rss: bool = False, env: dict | None = None
                 ) -> dict:
    """Best wall of ``repeat`` runs of ``cmd`` from the shell after one
    warm-up, with the best run's job report (and peak RSS of the tree).
    ``env``: the command's environment (the warm server on or off)."""
    out = cmd[cmd.index("-o") + 1]
    report = out + ".report.json"  # beside the output, its whole name + .report.json
    best = None
    for i in range(repeat + 1):
        wrap = ["/usr/bin/time", "-f", "%M"] if rss else []
        t = time.perf_counter()
        p = subprocess.run(wrap + cmd, capture_output=True, text=True, env=env)
        wall = time.perf_counter() - t
        if p.returncode != 0:
            raise SystemExit(f"{' '.join(cmd)} failed ({p.returncode}):\n{p.stderr[-2000:]}")
        if i == 0:
            continue  # the warm-up
        if best is None or wall < best["wall"]:
            with open(report) as f:
                rep = json.load(f)
            best = {"wall": wall, "report": rep}
    rep = best["report"]
    st = rep["steps"][0]
    c = rep["counters"]
    return {"wall": best["wall"], "job_wall": rep["wall"], "map_cpu": st["map"]["cpu"],
            "map_wall": st["map"]["wall"], "reduce_wall": st["reduce"]["wall"],
            "samples": int(c.get("ray_samples", 0)),
            "scan_seconds": c.get("scan_seconds"), "cast_seconds": c.get("cast_seconds"),
            "fragments": int(c.get("fragments_generated", 0)),
            "peak_rss": rep.get("peak_rss"), "method": rep["volume_render"]["method"],
            "integration": rep["volume_render"]["integration"]}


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


def vtk_volume_window(data, mapper_name: str, res, step: float | None, width: int,
                      height: int):
    """VTK's offscreen renderer of the volume ``data`` with the mapper class
    ``mapper_name`` on 2 threads and the transfer function ``res``; ``step``:
    the ray casters' sample distance (world units), fixed (no automatic
    adjustment). Returns ``(window, renderer)``."""
    import vtk

    vtk.vtkMultiThreader.SetGlobalMaximumNumberOfThreads(2)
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
    win.SetSize(width, height)
    return win, ren


def run_vtk(data, mapper_name: str, cam, res, repeat: int = 3, step: float | None = None
            ) -> tuple[float, float, np.ndarray]:
    """Best seconds of ``repeat`` ``Render()`` calls, their CPU seconds, and
    the (h, w, 3) uint8 image. ``step``: the ray casters' sample distance
    (world units), fixed (no automatic adjustment)."""
    import vtk
    from vtk.util import numpy_support as ns

    win, ren = vtk_volume_window(data, mapper_name, res, step, cam.width, cam.height)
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
    best, cpu = float("inf"), 0.0
    for _ in range(repeat):
        t, c0 = time.perf_counter(), time.process_time()
        win.Render()
        sec = time.perf_counter() - t
        if sec < best:
            best, cpu = sec, time.process_time() - c0
    w2i = vtk.vtkWindowToImageFilter()
    w2i.SetInput(win)
    w2i.ReadFrontBufferOff()
    w2i.Update()
    img = ns.vtk_to_numpy(w2i.GetOutput().GetPointData().GetScalars())
    img = img.reshape(cam.height, cam.width, -1)[::-1, :, :3]  # VTK rows go up
    win.Finalize()
    return best, cpu, img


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


def vtk_image(values: np.ndarray, spacing=(1.0, 1.0, 1.0)):
    """A vtkImageData of ``values[z, y, x]`` in its own dtype."""
    import vtk
    from vtk.util import numpy_support as ns

    nz, ny, nx = values.shape
    img = vtk.vtkImageData()
    img.SetDimensions(nx, ny, nz)
    img.SetSpacing(*spacing)
    s = ns.numpy_to_vtk(np.ascontiguousarray(values).ravel(), deep=1)
    s.SetName("s")
    img.GetPointData().SetScalars(s)
    return img


# --------------------------------------------------------------------------- kernel alone


def kernel_alone(inp: str, size: int, tmp: str, extra: list[str], threads: int,
                 repeat: int) -> dict:
    """The job's map tasks in this process (no engine, no command): best wall
    of ``repeat`` after a warm-up, with its CPU seconds and counters. Grids
    (one image-space task) on ``threads`` threads; meshes, every leaf split in
    turn on one thread."""
    from mrviz.job import TaskContext
    from mrviz.jobs.volume_render import VolumeMap, build_volume_job

    tf = extra[extra.index("--tf") + 1] if "--tf" in extra else "viridis"
    kw = {"scalar": extra[extra.index("--scalar") + 1]} if "--scalar" in extra else {}
    job, plan = build_volume_job(inp, os.path.join(tmp, "kernel.png"), size=(size, size),
                                 tf=tf, overwrite=True, workers=threads, **kw)
    fn = VolumeMap(plan)
    best = None
    for i in range(repeat + 1):
        ctx = TaskContext("volume-render", "map", 0, 1, tmp, tmp, 512 << 20)
        t, c = time.perf_counter(), time.process_time()
        for split in job.source.items:
            for _ in fn(split, ctx):
                pass
        wall, cpu = time.perf_counter() - t, time.process_time() - c
        if i and (best is None or wall < best["wall"]):
            best = {"wall": wall, "cpu": cpu, "threads": threads, "counters": ctx.counters}
    job_tmp = getattr(job, "temporary", None)
    if job_tmp:
        import shutil

        shutil.rmtree(job_tmp, ignore_errors=True)
    return best


# --------------------------------------------------------------------------- rows


def _diff(png: str, ref: np.ndarray) -> float:
    from mrviz.io.image import read_png

    return float(np.abs(read_png(png)[..., :3].astype(int) - ref.astype(int)).mean())


def bench_input(name, inp, size, workers, tmp, extra, vtk_data, mappers, repeat, step=None,
                rss=False, kernel=True, envs=None):
    """One row: the command at each worker count, then each VTK mapper on the
    same camera and transfer function (from the job's own plan)."""
    from mrviz.jobs.volume_render import build_volume_job
    from mrviz.kernels import transfer

    out = os.path.join(tmp, f"{name}_{size}.png")
    row = {"input": name, "size": size, "load": uptime()}
    wmax = max(workers)
    for w in workers:
        row[f"mrviz_w{w}"] = time_command(mrviz_command(inp, out, size, w, extra), repeat, rss,
                                          envs["no-server"] if envs else None)
    if envs and "server" in envs:  # the warm server (issue 18): from the 2nd command on
        row["mrviz_server"] = time_command(mrviz_command(inp, out, size, wmax, extra), repeat,
                                           rss, envs["server"])
    png = out
    for th in ([1, wmax] if name not in ("reactor", "tets5m") else [1]) if kernel else []:
        row[f"kernel_t{th}"] = kernel_alone(inp, size, tmp, extra, th, repeat)
    if vtk_data is not None:
        tf = extra[extra.index("--tf") + 1] if "--tf" in extra else "viridis"
        kw = {"scalar": extra[extra.index("--scalar") + 1]} if "--scalar" in extra else {}
        _, plan = build_volume_job(inp, os.path.join(tmp, "plan.png"), size=(size, size),
                                   tf=tf, overwrite=True, **kw)
        data, rng, diag = vtk_data
        res = transfer.get(tf).resolve(rng, diag)
        for mp in mappers:
            try:
                sec, cpu, img = run_vtk(data, mp, plan.camera, res, repeat,
                                        step=plan.step if step is None else step)
                row[mp] = {"seconds": sec, "cpu": cpu, "mean_abs_rgb_diff": _diff(png, img)}
            except Exception as e:  # a peer failing is reported, not fatal
                row[mp] = {"error": str(e)[:200]}
        best = min((v["seconds"] for k, v in row.items() if k.startswith("vtk")
                    and "seconds" in v), default=None)
        if best:
            row["vtk_best"] = best
            row["ratio"] = best / row[f"mrviz_w{wmax}"]["wall"]
            if "mrviz_server" in row:
                row["ratio_server"] = best / row["mrviz_server"]["wall"]
    if len(workers) > 1:
        row["w2_over_w1"] = row[f"mrviz_w{min(workers)}"]["wall"] / row[f"mrviz_w{wmax}"]["wall"]
    print_row(row, workers)
    return row


def print_row(row, workers):
    line = f"{row['input']:>10} {row['size']:>5}^2  load {row['load']}"
    runs = [(f"mrviz {w} worker(s), no server", row[f"mrviz_w{w}"]) for w in workers]
    if "mrviz_server" in row:
        runs.append((f"mrviz {max(workers)} worker(s), warm server", row["mrviz_server"]))
    for what, r in runs:
        rate = ""
        if r["samples"]:
            rate = f", {r['samples'] / 1e6:.1f} M samples, " \
                   f"{r['samples'] / max(r['map_cpu'], 1e-9) / 1e6:.1f} M samples/core-s"
        line += (f"\n    {what}: command {r['wall']:.2f} s, job {r['job_wall']:.2f} s"
                 f" (map {r['map_wall']:.2f} s wall {r['map_cpu']:.2f} s cpu, reduce "
                 f"{r['reduce_wall']:.2f} s){rate}; {r['method']}, {r['integration']}")
        if r.get("cast_seconds") is not None:
            line += (f"\n      in the task: scan+table {r['scan_seconds']:.3f} s, cast "
                     f"{r['cast_seconds']:.3f} s")
        if r.get("peak_rss"):
            line += f"; peak RSS (job report) {r['peak_rss'] / 2**20:.0f} MiB"
    for k, v in row.items():
        if k.startswith("kernel_t"):
            c = v["counters"]
            n = c.get("ray_samples", 0)
            line += (f"\n    map task in-process, {v['threads']} thread(s): {v['wall']:.3f} s wall "
                     f"{v['cpu']:.2f} s cpu")
            if n:
                line += (f" (scan+table {c.get('scan_seconds', 0):.3f} s, cast "
                         f"{c.get('cast_seconds', 0):.3f} s), "
                         f"{n / max(v['cpu'], 1e-9) / 1e6:.1f} M samples/core-s")
            else:
                line += f", {c.get('fragments_generated', 0) / 1e6:.1f} M fragments"
    for k, v in row.items():
        if k.startswith("vtk") and isinstance(v, dict):
            line += (f"\n    {k}: " + (f"{v['seconds']:.3f} s ({v['cpu']:.2f} s cpu), mean |RGB "
                                        f"diff| {v['mean_abs_rgb_diff']:.2f}/255"
                                        if "seconds" in v else v["error"]))
    if row.get("ratio"):
        line += f"\n    fastest VTK / mrviz command = {row['ratio']:.2f}x (no server)"
    if row.get("ratio_server"):
        line += f"\n    fastest VTK / mrviz command = {row['ratio_server']:.2f}x (warm server)"
    if row.get("w2_over_w1"):
        line += f"\n    {max(workers)} workers / 1 = {row['w2_over_w1']:.2f}x"
    print(line, flush=True)


# --------------------------------------------------------------------------- inputs


def write_vtu(mesh, path: str) -> None:
    import meshio

    meshio.write(path, meshio.Mesh(mesh.points, [("tetra", mesh.tets)],
                                   point_data={"s": mesh.scalar}), binary=True)


def write_big(path: str, n: int = 1024) -> None:
    """A synthetic ``n^3`` uint16 raw volume, written plane by plane."""
    from mrviz.io.volume import check_dtype

    check_dtype("<u2", path)
    with open(path + ".json", "w") as f:
        json.dump({"shape": [n, n, n], "dtype": "<u2"}, f)
    with open(path, "wb") as f:
        for k in range(0, n, 64):
            v = field(n, k, min(n, k + 64))
            f.write(((v + 1.5) * (65535 / 3.0)).clip(0, 65535).astype("<u2").tobytes())


def run_inputs(args, use_vtk: bool, tmp: str, envs: dict) -> list[dict]:
    """The rows of every input of ``args.inputs``."""
    rows = []
    grid_mappers = ("vtkFixedPointVolumeRayCastMapper", "vtkSmartVolumeMapper")
    tet_mappers = ("vtkProjectedTetrahedraMapper", "vtkUnstructuredGridVolumeRayCastMapper")
    for name in args.inputs:
        vtk_data, mappers, extra, step, sizes = None, grid_mappers, [], None, args.sizes
        if name in ("head", "head-color"):
            from mrviz.io.volume import open_volume

            vol = open_volume(HEAD)
            a = np.asarray(vol.memmap())
            rng = (float(a.min()), float(a.max()))
            tf = grey_tf(os.path.join(tmp, "grey.json"), *rng) if name == "head" \
                else "viridis"
            extra = ["--tf", tf]
            inp = HEAD
            if use_vtk:
                vtk_data = (vtk_image(a, vol.array_spacing()), rng,
                            float(np.linalg.norm(np.array(a.shape) - 1)))
        elif name == "reactor":
            from mrviz.io.tetmesh import read_tetmesh

            inp, extra, sizes = REACTOR, ["--scalar", "Temp"], [1024]
            mappers = tet_mappers
            if use_vtk:
                m = read_tetmesh(REACTOR, "Temp")
                vtk_data = (vtk_ugrid(m), (float(m.scalar.min()), float(m.scalar.max())),
                            float(np.linalg.norm(m.bounds[1] - m.bounds[0])))
        elif name == "tets5m":
            from mrviz.io.tetmesh import grid_to_tets

            m = grid_to_tets(field(97))
            inp, sizes, mappers = os.path.join(tmp, "tets5m.vtu"), [1024], tet_mappers
            write_vtu(m, inp)
            print(f"  wrote {inp}: {len(m.tets):,} tets", flush=True)
            if use_vtk:
                vtk_data = (vtk_ugrid(m), (float(m.scalar.min()), float(m.scalar.max())),
                            float(np.linalg.norm(m.bounds[1] - m.bounds[0])))
        elif name == "grid512":
            v = field(512)
            inp = os.path.join(tmp, "grid512.npy")
            np.save(inp, v)
            if use_vtk:
                vtk_data = (vtk_image(v), (float(v.min()), float(v.max())),
                            float(np.linalg.norm(np.array(v.shape) - 1)))
        else:  # big
            inp = os.path.join(tmp, "big.raw")
            t = time.perf_counter()
            write_big(inp)
            print(f"  wrote {inp} (2 GiB) in {time.perf_counter() - t:.1f} s", flush=True)
            sizes, mappers = [2048], ()
        for size in sizes:
            rows.append(bench_input(name, inp, size, args.workers, tmp, extra,
                                    vtk_data if mappers else None, mappers, args.repeat,
                                    step, rss=name == "big",
                                    kernel=not args.no_kernel and name != "big",
                                    envs=envs))
        del vtk_data
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--inputs", nargs="+", choices=INPUTS,
                    default=["head", "head-color", "reactor", "tets5m", "grid512"])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1024])
    ap.add_argument("--workers", type=int, nargs="+", default=[2])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--server", choices=("both", "off"), default="both",
                    help="time the command also through the warm server (a private one, "
                         "stopped at the end), besides a fresh process (MRVIZ_SERVER=0)")
    ap.add_argument("--no-vtk", action="store_true")
    ap.add_argument("--no-kernel", action="store_true",
                    help="skip the map task in-process (the kernel alone)")
    ap.add_argument("--tmp", default=None, help="scratch folder (default: a temporary one)")
    ap.add_argument("--json", default=None, help="append the rows as JSON here")
    args = ap.parse_args(argv)
    use_vtk = not args.no_vtk and vtk_available()
    print(f"load {uptime()}; VTK {'on' if use_vtk else 'skipped'}", flush=True)
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_volume_", dir=args.tmp) as tmp:
        srv = os.path.join(tmp, "server")
        os.mkdir(srv, 0o700)
        envs = {"no-server": dict(os.environ, MRVIZ_SERVER="0")}
        if args.server == "both":
            envs["server"] = dict(os.environ, MRVIZ_SERVER="1", MRVIZ_SERVER_DIR=srv)
        try:
            rows += run_inputs(args, use_vtk, tmp, envs)
        finally:
            if "server" in envs:
                subprocess.run(["mrviz", "server", "stop"], env=envs["server"],
                               capture_output=True)
    if args.json:
        old = []
        if os.path.exists(args.json):
            with open(args.json) as f:
                old = json.load(f)
        with open(args.json, "w") as f:
            json.dump(old + rows, f, indent=1, default=float)
        print(f"results: {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
