"""Surface rendering: mrviz (local engine, 1 and 2 workers) against datashader's
``Canvas.trimesh`` (min of depth; numpy and dask) and VTK's offscreen OpenGL
render, on the same triangle soup, camera and image sizes.

The mesh is the Stanford bunny range scan (``../shared/data/bunny_scan.ply``)
tiled ``k x k x k`` times until it has at least ``--triangles`` triangles
(12.47 M by default: 5^3 scans), written once as a soup in ``--workdir``; the
bench refuses to run without the data folder.

Usage::

    python benchmarks/bench_render.py --quick            # ~1 M triangles, small images
    python benchmarks/bench_render.py                    # 10 M triangles, 1024^2 .. 16384^2

Times are wall clock of the whole call (mrviz: the full job with process
start-up, shuffle, reduce and PNG/DZI output; datashader: ``trimesh`` with the
projection and mesh precomputed, i.e. only its rasterisation; VTK: the second
``Render()`` of an already uploaded mesh, i.e. only its rasterisation).
Ratios are mrviz throughput over the peer's; the datashader ratio is per core
(mrviz 1 worker vs datashader numpy), the VTK one is mrviz 2 workers vs VTK
(llvmpipe uses both cores). The paper's renderer: 933 M triangles to 1 GP in
100 s on 480 cores, about 19,400 triangles per core-second.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np
from _common import (
    PAPER_TRI_PER_CORE_S,
    commands_server,
    dask_cluster,
    tiled_bunny_soup,
    time_cli,
    uptime,
    vtk_offscreen,
)


def camera_for(path: str, size: int):
    from mrviz.jobs.render import build_render_job

    _, plan = build_render_job(path, os.path.join(tempfile.gettempdir(), "x.png"),
                               size=(size, size), azimuth=30, elevation=20)
    from mrviz.camera import Camera

    return Camera.from_dict(plan.camera)


#: ``--engines`` names: (engine, Dask shuffle)
ENGINES = {"local": ("local", "file"), "spark": ("spark", "file"), "dask": ("dask", "file"),
           "dask-memory": ("dask", "memory")}


def bench_mrviz(path: str, size: int, workers: int, out_dir: str, engine: str = "local") -> dict:
    from mrviz.api import render
    from mrviz.io.image import read_png

    ext = ".png" if size <= 8192 else ".dzi"
    out = os.path.join(out_dir, f"mrviz_{size}_{workers}_{engine}{ext}")
    name, shuffle = ENGINES[engine]
    t = time.perf_counter()
    res = render(path, out, size=(size, size), azimuth=30, elevation=20, engine=name,
                 workers=workers, dask_shuffle=shuffle)
    wall = time.perf_counter() - t
    covered = int((read_png(out)[..., 3] > 0).sum()) if ext == ".png" else -1
    st = res.report["steps"][0]
    c = res.counters
    publish = c.get("publish_time", 0.0)
    return {"wall": wall, "fragments": c["fragments_generated"],
            "shuffled": c.get("fragments_shuffled", 0), "covered": covered,
            "unit": res.report["render"]["shuffle"],
            "cpu": st["map"]["cpu"] + st["reduce"]["cpu"], "peak_rss": res.report.get("peak_rss"),
            # where the time goes (map and reduce parts summed over their tasks)
            "phases": {"setup": wall - st["map"]["wall"] - st["reduce"]["wall"] - publish,
                       "map": st["map"]["wall"], "read": c.get("map_read_s", 0.0),
                       "raster": c.get("map_raster_s", 0.0), "emit": c.get("map_emit_s", 0.0),
                       "shuffle_bytes": st["map"]["bytes_out"],
                       "fetch_sort": st["reduce"]["fetch_time"] + st["reduce"]["sort_time"],
                       "reduce": st["reduce"]["wall"],
                       "composite": c.get("reduce_composite_s", 0.0),
                       "encode": c.get("reduce_encode_s", 0.0), "publish": publish}}


def bench_command(path: str, size: int, workers: int, out_dir: str) -> dict:
    """``mrviz render`` as a user times it: a fresh process from the shell to its
    exit (Python and numba start, the job, the PNG or DZI written)."""
    import subprocess

    ext = ".png" if size <= 8192 else ".dzi"
    out = os.path.join(out_dir, f"cmd_{size}_{workers}{ext}")
    cmd = [sys.executable, "-m", "mrviz.cli", "render", path, "-o", out, "--size",
           f"{size}x{size}", "--azimuth", "30", "--elevation", "20", "--workers", str(workers),
           "--no-progress", "--overwrite"]
    t = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return {"wall": time.perf_counter() - t}


def load_projected(path: str, cam, limit: int | None = None):
    from mrviz.io.soup import read_soup

    tris, _ = read_soup(path)
    if limit:
        tris = tris[:limit]
    pr = cam.project(tris.reshape(-1, 3))
    return tris, pr


def bench_kernel(tris: np.ndarray, soup: str, size: int, repeat: int, cull: str = "none") -> dict:
    """mrviz's rasteriser alone: one z-buffer of the whole image in memory, in
    this process (1 core), best of ``repeat``; what datashader's trimesh returns."""
    from mrviz.jobs.render import build_render_job
    from mrviz.kernels import raster as R

    _, plan = build_render_job(soup, os.path.join(tempfile.gettempdir(), "x.png"),
                               size=(size, size), azimuth=30, elevation=20)
    sh = plan.shading
    if cull != "none":
        sh.cull = cull
    R.zbuffer_window(tris[:1000], plan.mvp, size, size, sh)  # compile / load the cache
    best = np.inf
    zb = np.empty(size * size, np.float32)
    cb = np.empty(size * size, np.uint32)
    for _ in range(repeat):
        zb.fill(np.inf)
        t = time.perf_counter()
        _, _, nfrag, _ = R.zbuffer_window(tris, plan.mvp, size, size, sh, zb=zb, cb=cb)
        best = min(best, time.perf_counter() - t)
    covered = int(np.isfinite(zb).sum())
    del zb, cb
    return {"wall": best, "fragments": nfrag, "covered": covered}


def bench_datashader(pr: np.ndarray, size: int, use_dask: bool, repeat: int = 1) -> dict:
    import datashader as ds
    import datashader.utils as du
    import pandas as pd

    n = len(pr) // 3
    verts = pd.DataFrame({"x": pr[:, 0], "y": size - pr[:, 1], "z": pr[:, 2]})
    # datashader draws only the triangles wound like the first one (du.mesh orients
    # by it): give it every triangle wound one way, so it draws all of them, as
    # mrviz draws both windings
    v1, v2 = np.arange(1, 3 * n, 3), np.arange(2, 3 * n, 3)
    x, y = pr[:, 0].reshape(n, 3), (size - pr[:, 1]).reshape(n, 3)
    neg = ((x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0])
           - (y[:, 1] - y[:, 0]) * (x[:, 2] - x[:, 0])) < 0
    v1[neg], v2[neg] = v2[neg], v1[neg]
    simp = pd.DataFrame({"v0": np.arange(0, 3 * n, 3), "v1": v1, "v2": v2})
    mesh = du.mesh(verts, simp)
    cvs = ds.Canvas(plot_width=size, plot_height=size, x_range=(0, size), y_range=(0, size))
    if use_dask:
        import dask
        import dask.dataframe as dd

        mesh = dd.from_pandas(mesh, npartitions=2)
        ctx = dask.config.set(scheduler="threads", num_workers=2)
    else:
        import contextlib

        ctx = contextlib.nullcontext()
    with ctx:
        cvs.trimesh(verts, simp, mesh=mesh.head(3000) if not use_dask else mesh,
                    agg=ds.min("z"))  # compile
        wall = np.inf
        for _ in range(repeat):
            t = time.perf_counter()
            agg = cvs.trimesh(verts, simp, mesh=mesh, agg=ds.min("z"))
            if use_dask:
                agg = agg.compute() if hasattr(agg, "compute") else agg
            wall = min(wall, time.perf_counter() - t)
            covered = int(np.isfinite(np.asarray(agg.values)).sum())
            del agg
    return {"wall": wall, "covered": covered}


def bench_vtk(tris: np.ndarray, cam, size: int) -> dict:
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy

    win, ren = vtk_offscreen(tris, size)
    c = ren.GetActiveCamera()
    c.SetPosition(*cam.eye)
    c.SetFocalPoint(*cam.target)
    c.SetViewUp(*cam.up)
    c.SetViewAngle(cam.fov)
    c.SetClippingRange(cam.near, cam.far)
    win.Render()  # upload
    t = time.perf_counter()
    win.Render()
    wall = time.perf_counter() - t
    z = vtk.vtkFloatArray()
    win.GetZbufferData(0, 0, size - 1, size - 1, z)
    covered = int((vtk_to_numpy(z) < 1.0).sum())
    win.Finalize()
    return {"wall": wall, "covered": covered}


def same_bytes(size: int, workers: int, engines: list[str], out_dir: str) -> dict:
    """Whether each engine's PNG of the last runs equals the local engine's, byte for byte."""
    def png(engine: str) -> bytes:
        with open(os.path.join(out_dir, f"mrviz_{size}_{workers}_{engine}.png"), "rb") as f:
            return f.read()

    ref = png("local")
    return {e: png(e) == ref for e in engines}


def bench_cli(soup: str, size: int, workers: int, engines: list[str], out_dir: str,
              repeat: int = 1) -> dict:
    """Wall seconds (best of ``repeat``; every run printed) of ``mrviz render``
    from the shell per engine (in its own process: Spark's JVM start and the
    own LocalCluster's start included in each run; through the warm server:
    in the first run only, the server then keeps them; ``dask-own``,
    ``dask-own-memory``: the engine's own LocalCluster, the two shuffles;
    ``dask``, ``dask-memory``: on a running ``dask scheduler`` with
    ``workers`` ``dask worker`` processes)."""
    out = os.path.join(out_dir, f"cli_{size}.png")
    base = ["render", soup, "-o", out, "--size", f"{size}x{size}", "--azimuth", "30",
            "--elevation", "20", "--workers", str(workers), "--no-progress", "--overwrite"]

    def best(args: list[str]) -> float:
        walls = [time_cli(args) for _ in range(max(1, repeat))]
        print(f"    runs: {' '.join(f'{w:.2f}' for w in walls)} s", flush=True)
        return min(walls)

    row = {"local": best([*base, "--engine", "local"])}
    if "spark" in engines:
        row["spark"] = best([*base, "--engine", "spark"])
    if any(e.startswith("dask") for e in engines):
        row["dask-own"] = best([*base, "--engine", "dask"])
        row["dask-own-memory"] = best([*base, "--engine", "dask", "--dask-shuffle", "memory"])
        with dask_cluster(workers, out_dir) as sfile:
            time_cli(["render", soup, "-o", out, "--size", "256x256", "--engine", "dask",
                      "--dask-scheduler", sfile, "--overwrite"])  # workers load the kernels
            for e in ("dask", "dask-memory"):
                row[e] = best([*base, "--engine", "dask", "--dask-scheduler", sfile,
                               "--dask-shuffle", ENGINES[e][1]])
    for name, wall in row.items():
        print(f"  cli {name}: {wall:.2f} s" + ("" if name == "local" else
              f"  {wall / row['local']:.2f}x local's time" + (
                  f", {row['spark'] / wall:.2f}x spark's speed"
                  if "spark" in row and name.startswith("dask") else "")), flush=True)
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="1 M triangles, sizes 512..2048")
    ap.add_argument("--triangles", type=int, default=None)
    ap.add_argument("--sizes", default=None, help="comma-separated image sides")
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--engines", default="local",
                    help="comma-separated: local, spark, dask, dask-memory; engines other than "
                         "local run with the last --workers count (Spark's context and Dask's "
                         "LocalCluster started by the warm-up, as a running cluster)")
    ap.add_argument("--cli", action="store_true",
                    help="also time `mrviz render` per engine from the shell (the "
                         "--engines, with Dask both with its own LocalCluster and on a "
                         "running dask scheduler + workers)")
    ap.add_argument("--no-server", action="store_true",
                    help="time each command in its own process (MRVIZ_SERVER=0), not through "
                         "a warm server started for this run")
    ap.add_argument("--workdir", default=os.path.join(tempfile.gettempdir(), "mrviz-bench"))
    ap.add_argument("--repeat", type=int, default=3,
                    help="kernel-alone timings (mrviz and datashader numpy) are best of this")
    ap.add_argument("--job-repeat", type=int, default=3,
                    help="whole jobs (the call and the command, on every engine) are best "
                         "of this")
    ap.add_argument("--kernel-only", action="store_true",
                    help="only the kernels alone (mrviz's z-buffer, datashader's trimesh); "
                         "no whole jobs, no dask, no VTK")
    ap.add_argument("--cull", action="store_true",
                    help="also time the mrviz kernel with back faces culled")
    ap.add_argument("--no-jobs", action="store_true", help="skip the whole-job runs")
    ap.add_argument("--no-datashader", action="store_true")
    ap.add_argument("--no-dask", action="store_true")
    ap.add_argument("--no-vtk", action="store_true")
    ap.add_argument("--vtk-max-size", type=int, default=4096,
                    help="skip VTK above this side (here its first Render() at 8192^2 of "
                         "13M triangles had not returned after 10 minutes)")
    args = ap.parse_args(argv)
    if args.kernel_only:
        args.no_jobs = args.no_dask = args.no_vtk = True
    tri_target = args.triangles or (1_000_000 if args.quick else 10_000_000)
    sizes = [int(s) for s in (args.sizes or ("512,1024,2048" if args.quick
                                             else "1024,4096,8192,16384")).split(",")]
    workers = [] if args.no_jobs else [int(w) for w in args.workers.split(",")]
    others = [] if args.no_jobs else [e for e in args.engines.split(",") if e != "local"]
    for e in others:
        if e not in ENGINES:
            ap.error(f"--engines: unknown engine {e!r} (choose from {', '.join(ENGINES)})")
    os.makedirs(args.workdir, exist_ok=True)
    with commands_server(args.no_server, args.workdir) as how:
        print(how)
        return _run(args, tri_target, sizes, workers, others)


def _run(args, tri_target: int, sizes: list[int], workers: list[int], others: list[str]) -> int:
    soup = os.path.join(args.workdir, f"bunny_tiled_{tri_target}.soup")
    n = tiled_bunny_soup(soup, tri_target)
    print(f"mesh: {soup}: {n:,} triangles (bunny scan tiled)")
    print(f"paper: {PAPER_TRI_PER_CORE_S:,.0f} triangles per core-second")
    if workers:
        # fill numba's cache and the page cache first, as the peers get a compile
        # call and a loaded mesh before they are timed
        for e in ["local", *others]:
            bench_mrviz(soup, 256, workers[-1], args.workdir, e)
    print(f"load average {uptime()}", flush=True)
    rows = []
    for size in sizes:
        cam = camera_for(soup, size)
        row = {"size": size}
        for w in workers:
            row[f"mrviz{w}"] = min((bench_mrviz(soup, size, w, args.workdir)
                                    for _ in range(args.job_repeat)), key=lambda r: r["wall"])
            row[f"cmd{w}"] = min((bench_command(soup, size, w, args.workdir)
                                  for _ in range(args.job_repeat)), key=lambda r: r["wall"])
        for e in others:
            row[f"mrviz_{e}"] = min((bench_mrviz(soup, size, workers[-1], args.workdir, e)
                                     for _ in range(args.job_repeat)), key=lambda r: r["wall"])
        if others and size <= 8192:
            row["same_bytes"] = same_bytes(size, workers[-1], others, args.workdir)
        if args.cli and workers:
            row["cli"] = bench_cli(soup, size, workers[-1], others, args.workdir,
                                   args.job_repeat)
        use_vtk = not args.no_vtk and size <= args.vtk_max_size
        tris, pr = load_projected(soup, cam)
        row["kernel"] = bench_kernel(tris, soup, size, args.repeat)
        if args.cull:
            row["kernel_cull"] = bench_kernel(tris, soup, size, args.repeat, cull="back")
        if not args.no_datashader:
            try:
                row["ds"] = bench_datashader(pr, size, use_dask=False, repeat=args.repeat)
                if not args.no_dask:
                    row["ds_dask"] = bench_datashader(pr, size, use_dask=True)
            except (ImportError, MemoryError) as e:
                print(f"datashader at {size}: {type(e).__name__}: {e}")
        if use_vtk:
            try:
                row["vtk"] = bench_vtk(tris, cam, size)
            except ImportError as e:
                print(f"vtk: {e}")
        del tris, pr
        rows.append(row)
        _print_row(row, n, workers, others)
        sys.stdout.flush()
    _print_summary(rows)
    return 0


def _print_row(row: dict, n: int, workers: list[int], others: list[str] = ()) -> None:
    size = row["size"]
    print(f"\n== {size} x {size} ({n:,} triangles), load average {uptime()}")
    names = ([f"mrviz{w}" for w in workers] + [f"cmd{w}" for w in workers]
             + [f"mrviz_{e}" for e in others] + ["kernel", "kernel_cull", "ds", "ds_dask", "vtk"])
    for name in names:
        r = row.get(name)
        if r is None:
            continue
        extra = ""
        if "shuffled" in r:
            extra = (f"  {r['fragments'] / r['wall'] / 1e6:6.1f} M fragments/s, "
                     f"unit {r['unit']}, {r['shuffled']:,} samples shuffled, "
                     f"cpu {r['cpu']:.2f} s, "
                     f"peak RSS {(r['peak_rss'] or 0) / 2**20:.0f} MiB")
        elif "fragments" in r:
            extra = (f"  {r['fragments'] / r['wall'] / 1e6:6.1f} M fragments/s "
                     f"({r['fragments']:,})")
        print(f"  {name:11s} {r['wall']:8.3f} s  {n / r['wall'] / 1e6:7.2f} M triangles/s  "
              f"covered {r.get('covered', -1):,}{extra}")
        if "phases" in r:
            ph = r["phases"]
            print("              " + ", ".join(
                f"{k} {v / 2**20:.0f} MiB" if k == "shuffle_bytes" else f"{k} {v:.2f} s"
                for k, v in ph.items()))
    m1 = row.get(f"mrviz{workers[0]}") if workers else None
    m2 = row.get(f"mrviz{workers[-1]}") if workers else None
    if m1 and m2 and m1 is not m2:
        print(f"  scaling {workers[0]} -> {workers[-1]} workers: {m1['wall'] / m2['wall']:.2f}x")
    for e in others:
        r = row.get(f"mrviz_{e}")
        if m2 and r:
            target = "  (target <= 1.5)" if e.startswith("dask") else ""
            print(f"  {e} time / local time, {workers[-1]} workers: "
                  f"{r['wall'] / m2['wall']:.2f}{target}")
            if e.startswith("dask") and row.get("mrviz_spark"):
                print(f"  {e} speed / spark speed: {row['mrviz_spark']['wall'] / r['wall']:.2f}"
                      "  (target >= 1.0)")
    if "same_bytes" in row:
        print("  the same PNG bytes as the local engine: " + ", ".join(
            f"{e} {'yes' if ok else 'NO'}" for e, ok in row["same_bytes"].items()))
    if "ds" in row:
        ds = row["ds"]["wall"]
        print(f"  kernel alone, mrviz / datashader numpy (1 core each, both draw every "
              f"triangle): {ds / row['kernel']['wall']:.2f}x")
        if "kernel_cull" in row:
            print(f"  kernel alone, mrviz --cull back / datashader numpy (all triangles): "
                  f"{ds / row['kernel_cull']['wall']:.2f}x")
    if m1 and "ds" in row:
        c1 = row[f"cmd{workers[0]}"]["wall"]
        print(f"  mrviz {workers[0]} worker / datashader numpy (target >= 1.0): the call "
              f"{row['ds']['wall'] / m1['wall']:.2f}x, the command {row['ds']['wall'] / c1:.2f}x")
    if m1 and m2 and m1 is not m2:
        c1, c2 = row[f"cmd{workers[0]}"]["wall"], row[f"cmd{workers[-1]}"]["wall"]
        print(f"  {workers[-1]} workers / {workers[0]} (target >= 1.8): the call "
              f"{m1['wall'] / m2['wall']:.2f}x, the command {c1 / c2:.2f}x")
    if m2 and "ds_dask" in row:
        print(f"  mrviz {workers[-1]} workers / datashader dask: "
              f"{row['ds_dask']['wall'] / m2['wall']:.2f}x")
    if m2 and "vtk" in row:
        print(f"  mrviz {workers[-1]} workers / VTK offscreen: "
              f"{row['vtk']['wall'] / m2['wall']:.2f}x")
    if m1:
        per_core = n / m1["wall"]
        print(f"  mrviz per core: {per_core:,.0f} triangles/s = "
              f"{per_core / PAPER_TRI_PER_CORE_S:,.0f}x the paper's per-core rate")


def _print_summary(rows: list[dict]) -> None:
    if not any("ds" in r for r in rows):
        return
    print(f"\nkernel alone, 1 core each, best of N, every triangle drawn by both "
          f"(target: mrviz >= 2x datashader); load {uptime()}")
    print(f"  {'size':>6s} {'mrviz s':>8s} {'cull s':>8s} {'ds s':>8s} {'ratio':>6s} "
          f"{'cull ratio':>10s}")
    for r in rows:
        if "ds" not in r:
            continue
        k, ds = r["kernel"]["wall"], r["ds"]["wall"]
        kc = r.get("kernel_cull", {}).get("wall", float("nan"))
        print(f"  {r['size']:6d} {k:8.3f} {kc:8.3f} {ds:8.3f} {ds / k:6.2f} {ds / kc:10.2f}")


if __name__ == "__main__":
    sys.exit(main())
