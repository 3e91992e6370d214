"""Benchmark of ``mrviz simplify`` (OoCSx quadric clustering) against its peers.

Inputs are triangle soups made from the Stanford bunny (``../shared/data/bunny.obj``,
84,818 triangles) by splitting every triangle into ``n * n`` (n-fold edge
subdivision; the surface is unchanged, so every size simplifies to the same
mesh): n = 7, 11, 19 give about 4.2M, 10.3M and 30.6M triangles (``--folds``; 11 by
default). For each soup and
grid (64^3, 256^3, 1024^3) it runs

* mrviz on the local engine with 1 and 2 workers, as the ``mrviz simplify``
  command in a child process (rates from the job report's wall time, which
  covers the whole job: worker start, both steps and writing the PLY; peak RSS
  of the run's process tree; time of step 1 "cluster" = the paper's job 1 and
  step 2 "assemble" = job 2),
* VTK's vtkQuadricClustering (AutoAdjustNumberOfDivisions off, same divisions;
  single threaded; timed around ``Update()`` only) in a child process, skipped
  when its dense grid (88 bytes a cell) would not fit in half the available
  memory (at 1024^3 it needs 94 GB),
* Open3D's ``simplify_vertex_clustering`` with the same cell size, when
  installed, in a child process,

and prints the ratios (mrviz 1 worker against VTK per core; 2 workers against
1). A column "mrviz inline" runs the same job on the inline engine (one process,
no worker pool to start), which separates the per-triangle cost from the local
engine's fixed start-up cost (a worker process importing numpy/numba and
loading the compiled kernels, 1-2 s). Then it reproduces the paper's Figure 8
table (job 1 and job 2 times and output size against grid size, 8^3 .. 1024^3)
on one soup and renders Figure 9's sequence of simplified meshes with
``mrviz.render`` (``--figures``). Each mrviz run also prints its phase split
(start-up = process wall minus job wall; each step's map, shuffle bytes and
reduce; publish).

Default (10.3M triangles at 64^3, 256^3, 1024^3; ~5 minutes on 2 cores)::

    python benchmarks/bench_simplify.py

Full scale (one to two hours on 2 cores; needs ~6 GB of disk, 8 GB of RAM for VTK at
30M triangles, and the peers)::

    python benchmarks/bench_simplify.py --folds 7 11 19 --figures --out bench_simplify_results

Quick check of the whole pipeline at a reduced size (0.34M and 0.76M triangles)::

    python benchmarks/bench_simplify.py --quick
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np
from _common import data_file, peak_rss, vtk_soup_polydata

BUNNY = data_file("bunny.obj")
VTK_BYTES_PER_CELL = 88


# --------------------------------------------------------------------------- inputs


def subdivision_pattern(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Barycentric weights (p, 3) of the points of an n-fold subdivided triangle and
    the (n*n, 3) sub-triangles over them (same orientation as the parent)."""
    pts = [(i, j) for i in range(n + 1) for j in range(n + 1 - i)]
    index = {p: k for k, p in enumerate(pts)}
    tris = []
    for i in range(n):
        for j in range(n - i):
            tris.append((index[i, j], index[i + 1, j], index[i, j + 1]))
            if i + j < n - 1:
                tris.append((index[i + 1, j], index[i + 1, j + 1], index[i, j + 1]))
    ij = np.array(pts, float) / n
    w = np.stack([1 - ij[:, 0] - ij[:, 1], ij[:, 0], ij[:, 1]], axis=1)
    return w, np.array(tris)


def make_soup(path: str, n: int, source: str = BUNNY) -> int:
    """Write the n-fold subdivided mesh as a soup, streaming; returns the triangle count."""
    from mrviz.io.meshes import read_mesh
    from mrviz.io.soup import SoupWriter

    mesh = read_mesh(source)
    w, sub = subdivision_pattern(n)
    step = max(1, 2_000_000 // (n * n))
    with SoupWriter(path) as out:
        for s in range(0, len(mesh.faces), step):
            t = mesh.vertices[mesh.faces[s:s + step]].astype(np.float64)  # (f, 3, 3)
            p = np.einsum("pk,fkc->fpc", w, t)
            out.write(p[:, sub].reshape(-1, 3, 3).astype(np.float32))
    return out.count


# --------------------------------------------------------------------------- peers (child process)


def _load_soup_points(path: str) -> np.ndarray:
    from mrviz.io.soup import read_soup

    tris, _ = read_soup(path)
    return tris.reshape(-1, 3)


def peer_vtk(path: str, divisions: int) -> dict:
    import vtk

    pts = _load_soup_points(path)
    n = len(pts) // 3
    poly = vtk_soup_polydata(pts)
    del pts
    qc = vtk.vtkQuadricClustering()
    qc.SetInputData(poly)
    qc.AutoAdjustNumberOfDivisionsOff()
    qc.SetNumberOfDivisions(divisions, divisions, divisions)
    t = time.perf_counter()
    qc.Update()
    wall = time.perf_counter() - t
    out = qc.GetOutput()
    return {"wall": wall, "triangles": n, "out_vertices": out.GetNumberOfPoints(),
            "out_triangles": out.GetNumberOfPolys(), "peak_rss": peak_rss()}


def peer_open3d(path: str, divisions: int) -> dict:
    import open3d as o3d

    pts = _load_soup_points(path).astype(np.float64)
    n = len(pts) // 3
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    voxel = float((hi - lo).max() / divisions)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(pts),
                                     o3d.utility.Vector3iVector(np.arange(3 * n).reshape(-1, 3)))
    del pts
    t = time.perf_counter()
    out = mesh.simplify_vertex_clustering(
        voxel_size=voxel, contraction=o3d.geometry.SimplificationContraction.Quadric)
    wall = time.perf_counter() - t
    return {"wall": wall, "triangles": n, "out_vertices": len(out.vertices),
            "out_triangles": len(out.triangles), "peak_rss": peak_rss()}


def available_memory() -> int:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 8 << 30


def run_peer(name: str, path: str, divisions: int) -> dict:
    """Run a peer in a child process (clean peak RSS, and a crash stays there)."""
    if name == "vtk":
        need = divisions**3 * VTK_BYTES_PER_CELL
        if need > available_memory() // 2:
            return {"skipped": f"dense grid needs {need / 2**30:.0f} GiB "
                               f"(vtkQuadricClustering aborts with std::bad_alloc)"}
    try:
        __import__({"vtk": "vtk", "open3d": "open3d"}[name])
    except ImportError:
        return {"skipped": f"{name} is not installed"}
    cmd = [sys.executable, os.path.abspath(__file__), "--peer", name, path, str(divisions)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["?"])[-1]
        return {"failed": f"exit {proc.returncode}: {tail}"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------- mrviz


def run_mrviz(path: str, grid: int, workers: int, out_dir: str, engine: str = "local") -> dict:
    """Run ``mrviz simplify`` as a command in a child process (clean peak RSS: the
    process tree of that run only) and read its job report."""
    out = os.path.join(out_dir, f"simplified-{grid}.ply")
    rep = os.path.join(out_dir, f"simplified-{grid}.report.json")
    cmd = [sys.executable, "-m", "mrviz.cli", "simplify", path, "--grid", str(grid), "-o", out,
           "--engine", engine, "--workers", str(workers), "--report", rep, "--no-progress",
           "--overwrite"]
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    process_wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr}")
    with open(rep) as f:
        r = json.load(f)
    steps = {s["name"]: s["map"]["wall"] + s["reduce"]["wall"] for s in r["steps"]}
    info = r["simplify"]
    phases = {"startup": process_wall - r["wall"],
              "publish": r["counters"].get("publish_time", 0.0)}
    for st in r["steps"]:
        phases[f"{st['name']} map"] = st["map"]["wall"]
        phases[f"{st['name']} shuffle MB"] = st["map"]["disk_written"] / 1e6
        if st["reducers"]:
            phases[f"{st['name']} reduce"] = st["reduce"]["wall"]
    return {"wall": r["wall"], "process_wall": process_wall, "job1": steps["cluster"],
            "job2": steps["assemble"] + steps.get("index", 0.0), "phases": phases,
            "triangles": info["input_triangles"],
            "maps": r["steps"][0]["maps"], "reducers": r["steps"][0]["reducers"],
            "out_vertices": info["output_vertices"], "out_triangles": info["output_triangles"],
            "out_bytes": os.path.getsize(out), "peak_rss": r.get("peak_rss") or 0,
            "output": out}


# --------------------------------------------------------------------------- report


def mb(x: float) -> str:
    return f"{x / 2**20:,.0f} MB"


def fmt_size(x: float) -> str:
    return f"{x / 2**10:,.0f} KB" if x < 2**20 else f"{x / 2**20:,.1f} MB"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="reduced sizes (0.34M, 0.76M triangles)")
    ap.add_argument("--folds", type=int, nargs="+", default=None,
                    help="n-fold subdivisions of the bunny (default 7 11 19; quick: 2 3)")
    ap.add_argument("--grids", type=int, nargs="+", default=[64, 256, 1024])
    ap.add_argument("--fig-grids", type=int, nargs="+",
                    default=[8, 16, 32, 64, 128, 256, 512, 1024])
    ap.add_argument("--figures", action="store_true",
                    help="also Figure 8's table and Figure 9's renders")
    ap.add_argument("--out", default=None, help="keep results, meshes and figures here")
    ap.add_argument("--workdir", default=None, help="where the soups are written (temporary)")
    ap.add_argument("--no-server", action="store_true",
                    help="run each command in its own process (MRVIZ_SERVER=0), not in a "
                         "warm server started for this run")
    ap.add_argument("--peer", nargs=3, metavar=("NAME", "SOUP", "DIVISIONS"),
                    help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.peer:
        name, path, div = args.peer
        res = (peer_vtk if name == "vtk" else peer_open3d)(path, int(div))
        print(json.dumps(res))
        return 0

    folds = args.folds or ([2, 3] if args.quick else [11])
    work = tempfile.mkdtemp(prefix="bench-simplify-", dir=args.workdir)
    # the commands' children inherit this: a server of this run only (warmed by the first
    # command below), or none
    os.environ["MRVIZ_SERVER"] = "0" if args.no_server else "1"
    os.environ["MRVIZ_SERVER_DIR"] = os.path.join(work, "server")
    os.mkdir(os.environ["MRVIZ_SERVER_DIR"], 0o700)
    print(f"commands {'in their own processes' if args.no_server else 'through a warm server'}")
    out_dir = args.out or os.path.join(work, "results")
    os.makedirs(out_dir, exist_ok=True)
    rows = []
    try:
        soups = []
        for n in folds:
            path = os.path.join(work, f"bunny-x{n * n}.soup")
            t = time.perf_counter()
            count = make_soup(path, n)
            print(f"soup {os.path.basename(path)}: {count:,} triangles "
                  f"({time.perf_counter() - t:.1f} s to write)", flush=True)
            soups.append((path, count))
        # fill numba's cache before timing, with 1 and 2 workers (a kernel met with
        # a new argument type compiles in every worker of the first run that meets it)
        for w in (1, 2):
            run_mrviz(soups[0][0], args.grids[0], w, work)
        print(f"\nload: {open('/proc/loadavg').read().split()[:3]}")
        print("\nseconds; mrviz 1w/2w = the whole `mrviz simplify` command (process wall), job = "
              "its job report's wall; VTK = vtkQuadricClustering.Update() in memory")
        print("\n| triangles | grid | mrviz 1w | job 1w | VTK | VTK/mrviz 1w (command) | "
              "VTK/job 1w | mrviz 2w | 1w/2w (command) | peak RSS 1w / 2w | mrviz inline | "
              "Open3D | out triangles (mrviz / VTK) |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        for path, count in soups:
            for g in args.grids:
                m1 = run_mrviz(path, g, 1, work)
                m2 = run_mrviz(path, g, 2, work)
                mi = run_mrviz(path, g, 1, work, engine="inline")  # no worker pool to start
                v = run_peer("vtk", path, g)
                o = run_peer("open3d", path, g)
                row = {"soup": os.path.basename(path), "triangles": count, "grid": g,
                       "mrviz_1": m1, "mrviz_2": m2, "mrviz_inline": mi, "vtk": v, "open3d": o}
                rows.append(row)

                def sec(r):
                    return f"{r['wall']:.2f}" if "wall" in r else (
                        r.get("skipped") or r.get("failed"))

                cmd_ratio = f"{v['wall'] / m1['process_wall']:.2f}x" if "wall" in v else "-"
                job_ratio = f"{v['wall'] / m1['wall']:.2f}x" if "wall" in v else "-"
                vt = v.get("out_triangles", "-")
                print(f"| {count / 1e6:.2f}M | {g}^3 | {m1['process_wall']:.2f} | "
                      f"{m1['wall']:.2f} | {sec(v)} | {cmd_ratio} | {job_ratio} | "
                      f"{m2['process_wall']:.2f} | "
                      f"{m1['process_wall'] / m2['process_wall']:.2f}x | "
                      f"{mb(m1['peak_rss'])} / {mb(m2['peak_rss'])} | {mi['process_wall']:.2f} | "
                      f"{sec(o)} | {m1['out_triangles']:,} / {vt} |", flush=True)
                for label, m in (("1w", m1), ("2w", m2)):
                    print("|   | phases " + label + " | " + ", ".join(
                        f"{k} {x:.2f}" for k, x in m["phases"].items()) + " |", flush=True)
        if args.figures:
            figures(soups[-1], args.fig_grids, out_dir, work, rows)
        with open(os.path.join(out_dir, "bench_simplify.json"), "w") as f:
            json.dump(rows, f, indent=1, default=str)
        print(f"\nresults: {out_dir}")
    finally:
        subprocess.run([sys.executable, "-m", "mrviz.cli", "server", "stop"],
                       capture_output=True)
        if args.out is None:
            print("(temporary results removed; use --out DIR to keep them)")
        shutil.rmtree(work, ignore_errors=True)
    return 0


def figures(soup: tuple[str, int], grids: list[int], out_dir: str, work: str,
            rows: list) -> None:
    """Figure 8's table (job times, output size against grid) and Figure 9's renders."""
    import mrviz

    path, count = soup
    print(f"\nFigure 8 on {count:,} triangles (local engine, 2 workers)\n")
    print("(job 1 / job 2: the report's map + reduce 'wall' of steps cluster / assemble; "
          "total: the job's wall time)\n")
    print("| grid | job 1 (cluster) | job 2 (assemble) | total | output triangles | "
          "output size |")
    print("|---|---|---|---|---|---|")
    fig = []
    for g in grids:
        r = run_mrviz(path, g, 2, out_dir)
        fig.append({"grid": g, **r})
        print(f"| {g}^3 | {r['job1']:.2f} s | {r['job2']:.2f} s | {r['wall']:.2f} s | "
              f"{r['out_triangles']:,} | {fmt_size(r['out_bytes'])} |", flush=True)
    rows.append({"figure8": fig})
    print("\nFigure 9: renders of the simplified meshes")
    for r in fig:
        png = os.path.join(out_dir, f"figure9-{r['grid']}.png")
        mrviz.render(r["output"], png, size=(512, 512), engine="local", workers=2,
                     azimuth=-40, elevation=15, up="z", background="#ffffff")
        print(f"  {png}")


if __name__ == "__main__":
    sys.exit(main())
