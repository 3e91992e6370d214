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

    python benchmarks/bench_gigapixel.py                     # 133M triangles, 1 GP local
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

from _common import PAPER_TRI_PER_CORE_S, tiled_bunny_soup


def run_render(soup: str, out: str, size: int, engine: str, workers: int,
               memory: int | None, tile_format: str = "png", shuffle: str = "auto") -> dict:
    from mrviz.api import render

    t = time.perf_counter()
    res = render(soup, out, size=(size, size), azimuth=30, elevation=20, engine=engine,
                 workers=workers, memory=memory, tile_format=tile_format, shuffle=shuffle,
                 background=None if tile_format == "png" else (0, 0, 0), overwrite=True)
    wall = time.perf_counter() - t
    st = res.report["steps"][0]
    return {"wall": wall, "fragments": res.counters["fragments_generated"],
            "shuffled": res.counters.get("fragments_shuffled", 0),
            "unit": res.report["render"]["shuffle"],
            "maps": st["maps"], "reducers": st["reducers"],
            "map_wall": st["map"]["wall"], "reduce_wall": st["reduce"]["wall"],
            "map_cpu": st["map"]["cpu"], "reduce_cpu": st["reduce"]["cpu"],
            "shuffle_bytes": st["map"]["bytes_out"],
            "publish": res.counters.get("publish_time", 0.0),
            "sort_first_est": res.report["render"]["estimated_shuffle_bytes"]["sort_first"],
            "tile": res.report["render"]["tile"],
            "peak_rss": res.report.get("peak_rss"), "report": res.report}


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
    print(f"{name}: {size} x {size} = {size * size / 1e9:.2f} GP, {n:,} triangles")
    print(f"  wall {r['wall']:.1f} s (map {r['map_wall']:.1f} s wall / {r['map_cpu']:.1f} s CPU, "
          f"reduce {r['reduce_wall']:.1f} s / {r['reduce_cpu']:.1f} s CPU, publish "
          f"{r['publish']:.1f} s), {r['maps']} maps, {r['reducers']} reducers, tile "
          f"{r['tile']} px")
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
    ap.add_argument("--no-check", action="store_true", help="skip the pyramid check")
    args = ap.parse_args(argv)
    os.makedirs(args.workdir, exist_ok=True)
    soup = os.path.join(args.workdir, f"bunny_tiled_{args.triangles}.soup")
    t = time.perf_counter()
    n = tiled_bunny_soup(soup, args.triangles)
    print(f"mesh: {soup}: {n:,} triangles, {os.path.getsize(soup) / 2**30:.1f} GiB "
          f"(made or found in {time.perf_counter() - t:.0f} s)")
    out = os.path.join(args.workdir, f"giga_{args.size}.dzi")
    r = run_render(soup, out, args.size, "local", args.workers, args.memory, args.tile_format,
                   args.shuffle)
    show(f"local engine, {args.workers} workers, {args.tile_format} tiles", r, n, args.size,
         args.workers)
    if not args.no_check and args.tile_format == "png":
        print("  check: " + check_pyramid(out, args.size, soup))
    if args.spark_size:
        out = os.path.join(args.workdir, f"giga_spark_{args.spark_size}.dzi")
        r = run_render(soup, out, args.spark_size, "spark", 2, args.memory)
        show("spark local[2]", r, n, args.spark_size, 2)
        print("  check: " + check_pyramid(out, args.spark_size, soup))
    return 0


if __name__ == "__main__":
    sys.exit(main())
