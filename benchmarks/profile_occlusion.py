"""How much occlusion culling can save, by the size of the unit sorted front to back.

The z-buffer kernel on the benchmark lattice (``bench_render.py``'s soup) in one
process: every triangle drawn (``raster.zbuffer_window``) against the culled draw
(``raster.zbuffer_groups``) over :class:`~mrviz.kernels.raster.SpatialGroups` of
consecutive runs of ``--chunk`` triangles, as a map task of the many-view job sorts
each chunk it reads (699,050 at the default 512 MiB budget); ``--chunk 0`` sorts the
whole input at once (the bound of a task holding all of it). Prints the share of the
triangles culled, the kernel times (CPU of the process, best of ``--repeat``), and
checks that the bytes are the same. The sort is timed apart (once per chunk, shared by
every view of a group).

Usage::

    python benchmarks/profile_occlusion.py --azimuths 30,120 --chunk 699050
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np
from _common import tiled_bunny_soup


def _best(fn, repeat):
    best, out = np.inf, None
    for _ in range(repeat):
        t = time.process_time()
        out = fn()
        best = min(best, time.process_time() - t)
    return best, out


def main(argv: list[str] | None = None) -> int:
    from mrviz.io.soup import read_soup
    from mrviz.jobs.render import build_render_job
    from mrviz.kernels import raster as R

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--azimuths", default="30,120")
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--chunk", type=int, default=699_050, help="0: the whole input")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--workdir", default=os.path.join(tempfile.gettempdir(), "mrviz-bench"))
    args = ap.parse_args(argv)
    os.makedirs(args.workdir, exist_ok=True)
    soup = os.path.join(args.workdir, "bunny_tiled_10000000.soup")
    tiled_bunny_soup(soup, 10_000_000)
    tris, _ = read_soup(soup)
    n, size = len(tris), args.size
    chunk = args.chunk or n
    t_sort, groups = _best(lambda: [R.SpatialGroups(tris[a:a + chunk])
                                    for a in range(0, n, chunk)], 1)
    print(f"{n:,} triangles of {soup}, {size}^2, chunks of {chunk:,}: spatial sort "
          f"{t_sort:.3f} s ({t_sort / n * 1e9:.0f} ns a triangle, once for all views)")
    for az in [float(a) for a in args.azimuths.split(",")]:
        _, plan = build_render_job(soup, os.path.join(args.workdir, "x.png"), size=(size, size),
                                   azimuth=az, elevation=20)
        t_plain, (zr, cr, _, _) = _best(
            lambda p=plan: R.zbuffer_window(tris, p.mvp, size, size, p.shading), args.repeat)

        def culled(p=plan):
            zb = np.full(size * size, np.inf, np.float32)
            cb = np.zeros(size * size, np.uint32)
            k = 0
            for g in groups:
                k += R.zbuffer_groups(g, p.mvp, size, size, p.shading, zb=zb, cb=cb)[4]
            return zb, cb, k

        t_cull, (zb, cb, k) = _best(culled, args.repeat)
        same = zb.tobytes() == zr.tobytes() and cb.tobytes() == cr.tobytes()
        print(f"azimuth {az:g}: every triangle {t_plain:.3f} s, culled {t_cull:.3f} s "
              f"({t_plain / t_cull:.2f}x); {k / n:.1%} of the triangles culled; "
              f"the same bytes: {same}")
        if not same:
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
