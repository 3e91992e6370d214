"""Where the rasteriser's time goes: the flat z-buffer kernel stopped after each phase.

Phases (cumulative; ``mrviz.kernels.raster_draw.PROFILE_PHASE``):

0. load: the world coordinates of a sub-batch copied into rows (the one
   scalar loop of the vertex stage);
1. + setup: transform, snap, outcodes, box, area, culling, the one-sample
   test, edges, shading and depth planes of every triangle (vectorised);
2. + the class lists (one sample, 8-lane blocks, spans, general);
3. + drawing (the whole kernel).

Each phase runs a copy of ``kernels/raster_draw.py`` (in a temporary
directory, with its own numba cache) whose ``PROFILE_PHASE`` constant is set,
so the kernel that is measured is the real one with a constant-folded early
exit. Input: the benchmark soup of ``bench_render.py`` (first ``--triangles``
triangles), its camera; one process, best of ``--repeat`` in CPU time of the
process (``time.process_time``: the machine is shared, wall time is not the
kernel's).

Usage::

    python benchmarks/profile_raster_phases.py --sizes 1024,4096 --triangles 3000000
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import tempfile
import time

import numpy as np
from _common import tiled_bunny_soup


def load_phase(phase: int, workdir: str):
    """Import a copy of the drawing module with ``PROFILE_PHASE = phase``."""
    import mrviz.kernels.raster_draw as D

    src = open(D.__file__).read()
    assert "\nPROFILE_PHASE = 3\n" in src
    path = os.path.join(workdir, f"raster_draw_phase{phase}.py")
    text = src.replace("\nPROFILE_PHASE = 3\n", f"\nPROFILE_PHASE = {phase}\n")
    if not os.path.exists(path) or open(path).read() != text:  # keep numba's cache valid
        with open(path, "w") as f:
            f.write(text)
    if workdir not in sys.path:  # importable by name: numba's cache reloads it so
        sys.path.insert(0, workdir)
    return importlib.import_module(f"raster_draw_phase{phase}")


def main(argv: list[str] | None = None) -> int:
    from mrviz.io.soup import read_soup
    from mrviz.jobs.render import build_render_job
    from mrviz.kernels import raster as R

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="1024,4096,8192")
    ap.add_argument("--triangles", type=int, default=3_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--cull", default="none")
    ap.add_argument("--workdir", default=os.path.join(tempfile.gettempdir(), "mrviz-bench"))
    args = ap.parse_args(argv)
    os.makedirs(args.workdir, exist_ok=True)
    soup = os.path.join(args.workdir, "bunny_tiled_10000000.soup")
    tiled_bunny_soup(soup, 10_000_000)
    tris, _ = read_soup(soup)
    tris = np.ascontiguousarray(tris[:args.triangles])
    n = len(tris)
    mods = [load_phase(p, args.workdir) for p in range(4)]
    names = ["load", "+ setup", "+ class lists", "+ drawing (all)"]
    print(f"{n:,} triangles of {soup}, cull {args.cull}, best of {args.repeat}")
    real = R.D
    try:
        for size in [int(s) for s in args.sizes.split(",")]:
            _, plan = build_render_job(soup, os.path.join(args.workdir, "x.png"),
                                       size=(size, size), azimuth=30, elevation=20)
            sh = plan.shading
            sh.cull = args.cull
            zb = np.empty(size * size, np.float32)
            cb = np.zeros(size * size, np.uint32)
            best = []
            for m in mods:
                R.D = m  # the front calls this copy's kernels
                R.zbuffer_window(tris[:1000], plan.mvp, size, size, sh)  # compile / load
                t_best = np.inf
                for _ in range(args.repeat):
                    zb.fill(np.inf)
                    t = time.process_time()
                    R.zbuffer_window(tris, plan.mvp, size, size, sh, zb=zb, cb=cb)
                    t_best = min(t_best, time.process_time() - t)
                best.append(t_best)
            print(f"\n== {size} x {size}: {best[-1]:.3f} s, {n / best[-1] / 1e6:.1f} M triangles/s")
            prev = 0.0
            for name, t in zip(names, best, strict=True):
                d = max(0.0, t - prev)
                print(f"  {name:22s} {d:7.3f} s  {100 * d / best[-1]:5.1f} %  "
                      f"{d / n * 1e9:6.1f} ns/triangle")
                prev = t
    finally:
        R.D = real
    return 0


if __name__ == "__main__":
    sys.exit(main())
