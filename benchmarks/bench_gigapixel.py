"""The render issue's scale run: a >= 100-million-triangle soup to a 32768 x 32768
(1 GP) Deep Zoom pyramid on the local engine, with bounded memory, and a smaller
case on Spark ``local[2]``.

The soup is the Stanford bunny scan tiled ``k x k x k`` times (as in
``bench_render.py``), written once in ``--workdir``. Each run is the whole
``mrviz.render`` job (worker start, map, shuffle, reduce, DZI tiles and the
coarser pyramid levels); the report's peak RSS is that of the whole process
tree (driver and workers). The run checks its own output: the pyramid has every
level, its top level is 1 x 1, and the coarsest full-resolution-derived level
agrees in coverage with a small PNG render of the same camera.

Usage::

    python benchmarks/bench_gigapixel.py --tile-format jpeg  # 133M triangles, 1 GP local
    python benchmarks/bench_gigapixel.py --tile-format jpeg --spark-cluster   # + standalone
    python benchmarks/bench_gigapixel.py --triangles 1000000000 --shuffle tiles \
        --tile-format jpeg --no-check --workdir DIR --delete-soup   # the paper's scale
    python benchmarks/bench_gigapixel.py --spark-size 8192   # plus Spark local[2]
    python benchmarks/bench_gigapixel.py --triangles 10000000 --size 8192   # quick
"""

from __future__ import annotations

import argparse
import glob
import math
import os
import sys
import tempfile
import time

from _common import PAPER_TRI_PER_CORE_S, tiled_bunny_soup, uptime


def run_render(soup: str, out: str, size: int, engine: str, workers: int,
               memory: int | None, tile_format: str = "png", shuffle: str = "auto",
               window_samples: int | None = None) -> dict:
    from mrviz.api import render

    t = time.perf_counter()
    res = render(soup, out, size=(size, size), azimuth=30, elevation=20, engine=engine,
                 workers=workers, memory=memory, tile_format=tile_format, shuffle=shuffle,
                 background=None if tile_format == "png" else (0, 0, 0), overwrite=True,
                 window_samples=window_samples)
    return summarize(res.report, res.counters, time.perf_counter() - t)


def summarize(report: dict, counters: dict, wall: float) -> dict:
    """The figures :func:`show` prints, from a render's job report."""
    st = report["steps"][0]
    c = counters
    return {"wall": wall, "job_wall": report["wall"],
            "fragments": c["fragments_generated"], "triangles": c.get("triangles", 0),
            "shuffled": c.get("fragments_shuffled", 0), "unit": report["render"]["shuffle"],
            "maps": st["maps"], "reducers": st["reducers"],
            "map_wall": st["map"]["wall"], "reduce_wall": st["reduce"]["wall"],
            "map_cpu": st["map"]["cpu"], "reduce_cpu": st["reduce"]["cpu"],
            "map_task_wall": float(st["map"].get("task_wall") or 0.0),
            "raster": c.get("map_raster_s", 0.0), "read": c.get("map_read_s", 0.0),
            "emit": c.get("map_emit_s", 0.0), "composite": c.get("reduce_composite_s", 0.0),
            "encode": c.get("reduce_encode_s", 0.0),
            "fetch": st["reduce"].get("fetch_time", 0.0),
            "sort": st["reduce"].get("sort_time", 0.0),
            "shuffle_bytes": st["map"]["bytes_out"],
            "publish": c.get("publish_time", 0.0),
            "sort_first_est": report["render"]["estimated_shuffle_bytes"]["sort_first"],
            "tile": report["render"]["tile"], "spark_startup": report.get("spark_startup"),
            "peak_rss": report.get("peak_rss"), "report": report}


def tree_digest(dzi: str) -> str:
    """SHA-256 over every file of a DZI (descriptor and tiles, by relative path)."""
    import hashlib

    h = hashlib.sha256()
    files = dzi[:-4] + "_files"
    h.update(open(dzi, "rb").read())
    for root, _, names in sorted(os.walk(files)):
        for name in sorted(names):
            path = os.path.join(root, name)
            h.update(os.path.relpath(path, files).encode())
            h.update(open(path, "rb").read())
    return h.hexdigest()


def run_spark_cluster(soup: str, out: str, size: int, workers: int, memory: int | None,
                      tile_format: str) -> dict:
    """The same render as the command ``mrviz render --engine spark`` on a standalone
    cluster of ``workers`` one-core workers (``mrviz spark-cluster run``)."""
    import json
    import subprocess

    report = out + ".report.json"
    cmd = [sys.executable, "-m", "mrviz.cli", "render", soup, "-o", out, "--size",
           f"{size}x{size}", "--azimuth", "30", "--elevation", "20", "--engine", "spark",
           "--workers", str(workers), "--tile-format", tile_format, "--overwrite",
           "--no-progress", "--report", report]
    if tile_format == "png":
        cmd += ["--background", "transparent"]
    if memory:
        cmd += ["--memory", str(memory)]
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "mrviz.cli", "spark-cluster", "run", "--workers",
                    str(workers), "--port", "0", "--webui-port", "0", "--", *cmd], check=True)
    wall = time.perf_counter() - t
    rep = json.load(open(report))
    r = summarize(rep, rep["counters"], wall)
    r["command_wall"] = wall
    return r


def check_pyramid(dzi: str, size: int, soup: str) -> str:
    """Every level present, top 1x1; a coarse level covers what a small PNG covers."""
    from mrviz.api import render
    from mrviz.io.image import read_png

    files = dzi[:-4] + "_files"
    levels = sorted(int(os.path.basename(d)) for d in glob.glob(os.path.join(files, "*")))
    nlev = math.ceil(math.log2(size)) + 1
    assert levels == list(range(nlev)), f"levels {levels[:3]}..{levels[-3:]}, want 0..{nlev - 1}"
    top = read_png(os.path.join(files, "0", "0_0.png"))
    assert top.shape[:2] == (1, 1), top.shape
    # level with a 1024 x 1024 image: compare coverage with a direct 1024^2 render
    lev = int(math.log2(size // 1024))
    small_level = nlev - 1 - lev
    tiles = glob.glob(os.path.join(files, str(small_level), "*.png"))
    cov = sum(int((read_png(t)[..., 3] > 0).sum()) for t in tiles)
    ref = os.path.join(os.path.dirname(dzi), "ref_1024.png")
    render(soup, ref, size=(1024, 1024), azimuth=30, elevation=20, engine="local",
           overwrite=True)
    cref = int((read_png(ref)[..., 3] > 0).sum())
    n_full = len(glob.glob(os.path.join(files, str(nlev - 1), "*.png")))
    return (f"{nlev} levels, {n_full:,} full-resolution tiles; level {small_level} "
            f"(1024^2) covers {cov:,} pixels, a direct 1024^2 render {cref:,} "
            f"({100 * (cov - cref) / max(cref, 1):+.2f} %: the pyramid's box filter "
            "keeps partly covered pixels)")


def show(name: str, r: dict, n: int, size: int, cores: int) -> None:
    rss = (f"{r['peak_rss'] / 2**20:,.0f} MiB" if r["peak_rss"]
           else "n/a (Spark executors are not tracked)")
    setup = r["job_wall"] - r["map_wall"] - r["reduce_wall"] - r["publish"]
    print(f"{name}: {size} x {size} = {size * size / 1e9:.2f} GP, {n:,} triangles")
    print(f"  wall {r['wall']:.1f} s (job {r['job_wall']:.1f} s: setup {setup:.1f} s, map "
          f"{r['map_wall']:.1f} s wall / {r['map_cpu']:.1f} s CPU, reduce {r['reduce_wall']:.1f} s"
          f" / {r['reduce_cpu']:.1f} s CPU, publish {r['publish']:.1f} s), {r['maps']} maps, "
          f"{r['reducers']} reducers, tile {r['tile']} px"
          + (f"; Spark context start {r['spark_startup']:.1f} s" if r.get("spark_startup")
             else ""))
    flush = r["map_task_wall"] - r["read"] - r["raster"] - r["emit"]
    print(f"  map, summed over tasks: read {r['read']:.1f} s, raster {r['raster']:.1f} s, "
          f"emit (tile blocks) {r['emit']:.1f} s, the rest (planning the windows, "
          f"partition and write) {flush:.1f} s")
    print(f"  reduce, summed over tasks: fetch {r['fetch']:.1f} s, sort {r['sort']:.1f} s, "
          f"composite {r['composite']:.1f} s, encode {r['encode']:.1f} s")
    print(f"  shuffle unit {r['unit']}: {r['shuffle_bytes'] / 2**30:.2f} GiB = "
          f"{r['shuffle_bytes'] / size ** 2:.2f} bytes per pixel; estimated sort-first "
          f"{r['sort_first_est'] / 2**30:.2f} GiB (from the planning sample)")
    print(f"  {n / r['wall'] / 1e6:.2f} M triangles/s, {r['fragments'] / r['wall'] / 1e6:.1f} M "
          f"fragments/s; fragments {r['fragments']:,}, samples shuffled {r['shuffled']:,}")
    print(f"  peak RSS (driver + workers) {rss}; image as RGBA would be "
          f"{size * size * 4 / 2**20:,.0f} MiB")
    per_core = n / r["wall"] / cores
    print(f"  per core: {per_core:,.0f} triangles/s = {per_core / PAPER_TRI_PER_CORE_S:,.0f}x "
          f"the paper's {PAPER_TRI_PER_CORE_S:,.0f}")


def main(argv: list[str] | None = None) -> int:
    from mrviz.commands._common import parse_size

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--triangles", type=int, default=132_800_000,
                    help="at least this many (default: the issue's 133 M, 11^3 bunny scans)")
    ap.add_argument("--size", type=int, default=32768)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--memory", type=parse_size, default=None, help="task budget (default 512M)")
    ap.add_argument("--spark-size", type=int, default=0,
                    help="also render this size on Spark local[2] (0: skip)")
    ap.add_argument("--workdir", default=os.path.join(tempfile.gettempdir(), "mrviz-bench"))
    ap.add_argument("--tile-format", choices=["png", "jpeg"], default="png")
    ap.add_argument("--shuffle", choices=["auto", "tiles", "triangles", "fragments"],
                    default="auto")
    ap.add_argument("--window-samples", type=int, default=None,
                    help="samples of a map task's window (default: a quarter of the budget)")
    ap.add_argument("--no-check", action="store_true", help="skip the pyramid check")
    ap.add_argument("--no-local", action="store_true", help="skip the local engine's run")
    ap.add_argument("--spark-cluster", action="store_true",
                    help="also run the same render as a command on a standalone Spark cluster "
                         "of --workers one-core workers (mrviz spark-cluster run) and compare "
                         "its files with the local engine's")
    ap.add_argument("--delete-soup", action="store_true", help="remove the soup at the end")
    args = ap.parse_args(argv)
    os.makedirs(args.workdir, exist_ok=True)
    print(f"load average {uptime()}")
    soup = os.path.join(args.workdir, f"bunny_tiled_{args.triangles}.soup")
    t = time.perf_counter()
    n = tiled_bunny_soup(soup, args.triangles)
    print(f"mesh: {soup}: {n:,} triangles, {os.path.getsize(soup) / 2**30:.1f} GiB "
          f"(made or found in {time.perf_counter() - t:.0f} s)")
    out = os.path.join(args.workdir, f"giga_{args.size}.dzi")
    local = None
    if not args.no_local:
        r = run_render(soup, out, args.size, "local", args.workers, args.memory,
                       args.tile_format, args.shuffle, args.window_samples)
        local = r["wall"]
        show(f"local engine, {args.workers} workers, {args.tile_format} tiles", r, n, args.size,
             args.workers)
        if not args.no_check and args.tile_format == "png":
            print("  check: " + check_pyramid(out, args.size, soup))
    if args.spark_size:
        out = os.path.join(args.workdir, f"giga_spark_{args.spark_size}.dzi")
        r = run_render(soup, out, args.spark_size, "spark", 2, args.memory)
        show("spark local[2]", r, n, args.spark_size, 2)
        print("  check: " + check_pyramid(out, args.spark_size, soup))
    if args.spark_cluster:
        sout = os.path.join(args.workdir, f"giga_cluster_{args.size}.dzi")
        r = run_spark_cluster(soup, sout, args.size, args.workers, args.memory,
                              "jpeg" if args.tile_format == "jpeg" else "png")
        show(f"spark standalone cluster, {args.workers} workers (the command, cluster start "
             "and stop included)", r, n, args.size, args.workers)
        if local is not None:
            same = tree_digest(sout) == tree_digest(out)
            print(f"  same files as the local engine: {same}; cluster command / local call "
                  f"{r['wall'] / local:.2f}x, job walls {r['job_wall']:.1f} s / "
                  f"{local:.1f} s (target within 1.5x)")
    print(f"load average {uptime()}")
    if args.delete_soup:
        for path in (soup, soup + ".json"):
            os.remove(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
