"""Isosurface benchmark: the whole ``mrviz isosurface`` command against a VTK
script doing the same (read the volume, ``vtkFlyingEdges3D`` per isovalue,
``vtkPLYWriter`` of one binary PLY per isovalue), each a fresh child process
timed from start to exit; then the kernels alone.

Inputs (made deterministically, cached in ``--work``):

* the real head MRI ``t1_head_256.nii.gz`` (uint8, 256^3; VTK reads it with
  ``vtkNIFTIImageReader``; mrviz decompresses it into a fresh cache directory
  on every run, so both pay for the gzip stream);
* a synthetic float32 field of side 512 (raw + sidecar; VTK reads it with
  ``vtkImageReader2``): a Rayleigh-Taylor-like mixing layer,
  ``f = (z - n/2) / (n/8) + 2.5 * noise(x, y, z)`` with two octaves of smooth
  value noise, so the isosurfaces in ``[-1.5, 1.5]`` are convoluted sheets.

For 1 and 8 isovalues it prints the best-of wall time of each, the ratio
(VTK time / mrviz time: above 1 mrviz is faster), the triangle counts, mrviz's
phase split from its job report (start-up = process wall minus job wall:
interpreter, imports, worker pool; read; map; shuffle bytes; reduce; publish),
both peak RSS, and mrviz's 8-isovalue time over its 1-isovalue time. The
``uptime`` load is printed before and after. The kernel table compares
``marching_cubes_chunks`` with sequential ``vtkFlyingEdges3D`` in process CPU
time (no writing).

Usage::

    python benchmarks/bench_isosurface.py                 # head + 512^3, 2 workers
    python benchmarks/bench_isosurface.py --quick         # head + 128^3, one repeat
    python benchmarks/bench_isosurface.py --figure7       # also Figure 7 (1..16 isovalues)

Peer: ``pip install vtk`` (the VTK columns are skipped with a note when missing).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np
from _common import data_file, uptime
from numba import njit

HERE = os.path.dirname(os.path.abspath(__file__))
HEAD = data_file("t1_head_256.nii.gz")


# --------------------------------------------------------------------------- inputs


@njit(cache=True)
def _value_noise(out, z0, lattice, cell):
    """Trilinear value noise of a lattice ``(m, m, m)`` with ``cell`` voxels per
    lattice step, for slices ``z0 .. z0 + out.shape[0]`` (periodic)."""
    m = lattice.shape[0]
    nz, ny, nx = out.shape
    for k in range(nz):
        fz = (z0 + k) / cell
        iz = int(fz)
        tz = fz - iz
        tz = tz * tz * (3 - 2 * tz)
        for j in range(ny):
            fy = j / cell
            iy = int(fy)
            ty = fy - iy
            ty = ty * ty * (3 - 2 * ty)
            for i in range(nx):
                fx = i / cell
                ix = int(fx)
                tx = fx - ix
                tx = tx * tx * (3 - 2 * tx)
                a0, a1 = ix % m, (ix + 1) % m
                b0, b1 = iy % m, (iy + 1) % m
                c0, c1 = iz % m, (iz + 1) % m
                v00 = lattice[c0, b0, a0] * (1 - tx) + lattice[c0, b0, a1] * tx
                v01 = lattice[c0, b1, a0] * (1 - tx) + lattice[c0, b1, a1] * tx
                v10 = lattice[c1, b0, a0] * (1 - tx) + lattice[c1, b0, a1] * tx
                v11 = lattice[c1, b1, a0] * (1 - tx) + lattice[c1, b1, a1] * tx
                v0 = v00 * (1 - ty) + v01 * ty
                v1 = v10 * (1 - ty) + v11 * ty
                out[k, j, i] += v0 * (1 - tz) + v1 * tz


def mixing_layer(path: str, n: int, seed: int = 0) -> str:
    """Write the synthetic field of side ``n`` as raw float32 + sidecar (cached)."""
    from mrviz.io.volume import write_raw

    if os.path.exists(path) and os.path.exists(path + ".json"):
        return path
    rng = np.random.default_rng(seed)
    octaves = [(rng.uniform(-1, 1, (16, 16, 16)), n / 8.0, 1.0),
               (rng.uniform(-1, 1, (32, 32, 32)), n / 32.0, 0.35)]
    f = np.empty((n, n, n), np.float32)
    step = 32
    for z0 in range(0, n, step):
        slab = np.zeros((min(step, n - z0), n, n), np.float64)
        for lat, cell, amp in octaves:
            _value_noise(slab, z0, lat * amp, cell)
        z = np.arange(z0, z0 + len(slab), dtype=np.float64)[:, None, None]
        f[z0:z0 + len(slab)] = (z - n / 2) / (n / 8) + 2.5 * slab
    write_raw(path, f)
    return path


def levels_for(name: str, k: int) -> list[float]:
    if name.startswith("head"):
        return [float(v) for v in np.linspace(30.5, 160.5, k)] if k > 1 else [90.5]
    return [float(v) for v in np.linspace(-1.5, 1.5, k)] if k > 1 else [0.0]


# --------------------------------------------------------------------------- the VTK script


def vtk_child(path: str, out: str, threads: int, levels: list[float]) -> None:
    """What a VTK user writes: read, contour each isovalue, write a binary PLY
    per isovalue. Prints a JSON line (triangles, phase times, peak RSS)."""
    import resource

    import vtk

    t0 = time.perf_counter()
    smp = vtk.vtkSMPTools()
    smp.SetBackend("STDThread")
    smp.Initialize(threads)
    if path.endswith((".nii", ".nii.gz")):
        reader = vtk.vtkNIFTIImageReader()
        reader.SetFileName(path)
    else:
        meta = json.load(open(path + ".json"))
        nz, ny, nx = meta["shape"]
        reader = vtk.vtkImageReader2()
        reader.SetFileName(path)
        reader.SetFileDimensionality(3)
        reader.SetDataExtent(0, nx - 1, 0, ny - 1, 0, nz - 1)
        reader.SetDataScalarTypeToFloat()
        reader.SetDataByteOrderToLittleEndian()
        reader.SetHeaderSize(int(meta.get("offset", 0)))
    reader.Update()
    t_read = time.perf_counter() - t0
    tris, t_fe, t_write = 0, 0.0, 0.0
    for i, lv in enumerate(levels):
        t = time.perf_counter()
        fe = vtk.vtkFlyingEdges3D()
        fe.SetInputConnection(reader.GetOutputPort())
        fe.SetValue(0, lv)
        fe.ComputeNormalsOff()
        fe.ComputeGradientsOff()
        fe.ComputeScalarsOff()
        fe.Update()
        t_fe += time.perf_counter() - t
        t = time.perf_counter()
        w = vtk.vtkPLYWriter()
        w.SetFileName(os.path.join(out, f"iso_{i:03d}.ply"))
        w.SetFileTypeToBinary()
        w.SetInputConnection(fe.GetOutputPort())
        w.Write()
        t_write += time.perf_counter() - t
        tris += fe.GetOutput().GetNumberOfCells()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(json.dumps({"triangles": tris, "read": t_read, "contour": t_fe, "write": t_write,
                      "peak_rss": rss}))


def timed_child(cmd: list[str], **kw) -> tuple[float, float, subprocess.CompletedProcess]:
    """Wall time and CPU time (user + system of the process tree) of a child."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    p = subprocess.run(cmd, check=True, **kw)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, p


def run_vtk(path: str, levels: list[float], work: str, threads: int, repeat: int):
    try:
        import vtk  # noqa: F401
    except ImportError:
        return None, None
    out = os.path.join(work, "vtk_out")
    best, info = np.inf, None
    for _ in range(repeat):
        shutil.rmtree(out, ignore_errors=True)
        os.makedirs(out)
        dt, cpu, p = timed_child([sys.executable, __file__, "--vtk-child", path, out,
                                  str(threads), *map(str, levels)], capture_output=True,
                                 text=True)
        if dt < best:
            best, info = dt, json.loads(p.stdout.strip().splitlines()[-1])
            info["cpu"] = cpu
    shutil.rmtree(out, ignore_errors=True)
    return best, info


# --------------------------------------------------------------------------- the mrviz command


def run_mrviz(path: str, levels: list[float], work: str, workers: int, repeat: int,
              extra: tuple[str, ...] = ()):
    """Best-of wall time of ``mrviz isosurface`` in a child process, and its
    job report. A fresh volume cache each run: the NIfTI is decompressed every time."""
    out = os.path.join(work, "mrviz_out")
    report = os.path.join(work, "mrviz_report.json")
    best, rep = np.inf, None
    for _ in range(repeat):
        shutil.rmtree(out, ignore_errors=True)
        cache = tempfile.mkdtemp(prefix="cache-", dir=work)
        env = dict(os.environ, MRVIZ_CACHE=cache)
        dt, cpu, _ = timed_child([sys.executable, "-m", "mrviz.cli", "isosurface", path,
                                  "--levels", *map(str, levels), "-o", out, "--workers",
                                  str(workers), "--report", report, "--no-progress",
                                  "--overwrite", *extra], env=env, stdout=subprocess.DEVNULL,
                                 stderr=subprocess.DEVNULL)
        shutil.rmtree(cache, ignore_errors=True)
        if dt < best:
            best, rep = dt, json.load(open(report))
            rep["process_cpu"] = cpu
    shutil.rmtree(out, ignore_errors=True)
    return best, rep


def phases(total: float, rep: dict) -> dict:
    """The phase split of one run from its job report."""
    st = rep["steps"][0]
    c = rep["counters"]
    return {
        "startup": total - rep["wall"],
        "read_cpu": c.get("read_time", 0.0),
        "map": st["map"]["wall"],
        "map_cpu": st["map"]["cpu"],
        "shuffle_bytes": st["map"]["disk_written"],
        "reduce": st["reduce"]["wall"],
        "publish": c.get("publish_time", 0.0),
        "peak_rss": rep.get("peak_rss") or 0,
        "cpu": rep.get("process_cpu", 0.0),
    }


# --------------------------------------------------------------------------- kernels alone


def kernel_table(inputs, repeat: int) -> list[dict]:
    """``marching_cubes_chunks`` against sequential vtkFlyingEdges3D, process CPU time."""
    from mrviz.io.volume import open_volume
    from mrviz.kernels.marching_cubes import marching_cubes_chunks

    rows = []
    try:
        import vtk
        from vtk.util import numpy_support
    except ImportError:
        vtk = None
    print(f"\nkernels alone (CPU s, one core): {'input':>8} {'L':>2} {'mrviz':>7} {'vtkFE':>7} "
          f"{'FE/mrviz':>8}")
    for name, path in inputs:
        vol = open_volume(path)
        data = vol.read_slab(0, vol.shape[0])
        for k in (1, 8):
            lv = np.sort(np.asarray(levels_for(name, k)))
            marching_cubes_chunks(data[:3], lv)  # load the compiled kernel
            tk = np.inf
            for _ in range(repeat):
                t = time.process_time()
                marching_cubes_chunks(data, lv)
                tk = min(tk, time.process_time() - t)
            tv = None
            if vtk is not None:
                img = vtk.vtkImageData()
                img.SetDimensions(data.shape[2], data.shape[1], data.shape[0])
                img.GetPointData().SetScalars(
                    numpy_support.numpy_to_vtk(data.astype(np.float32).ravel(), deep=1))
                vtk.vtkSMPTools().SetBackend("Sequential")
                tv = np.inf
                for _ in range(repeat):
                    t = time.process_time()
                    for v in lv:  # one filter per isovalue, as the job's peer
                        fe = vtk.vtkFlyingEdges3D()
                        fe.SetInputData(img)
                        fe.SetValue(0, float(v))
                        fe.ComputeNormalsOff()
                        fe.ComputeGradientsOff()
                        fe.ComputeScalarsOff()
                        fe.Update()
                    tv = min(tv, time.process_time() - t)
            rows.append({"input": name, "levels": k, "kernel_cpu": tk, "vtk_cpu": tv})
            print(f"{'':33}{name:>8} {k:>2} {tk:7.3f} {tv if tv else 0:7.3f} "
                  f"{(tv / tk) if tv else 0:8.2f}", flush=True)
    return rows


# --------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--vtk-child":
        vtk_child(argv[1], argv[2], int(argv[3]), [float(v) for v in argv[4:]])
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="head + 128^3, one repeat")
    ap.add_argument("--work", default=None, help="directory for inputs and outputs")
    ap.add_argument("--repeat", type=int, default=None, help="best of N runs (default 3; 1 quick)")
    ap.add_argument("--sizes", type=int, nargs="+", default=None,
                    help="sides of the synthetic fields (default 512; 128 with --quick)")
    ap.add_argument("--workers", type=int, default=2, help="mrviz workers and VTK threads")
    ap.add_argument("--no-head", action="store_true", help="skip the head MRI")
    ap.add_argument("--no-kernels", action="store_true", help="skip the kernel table")
    ap.add_argument("--figure7", action="store_true",
                    help="also the job time, bytes and peak RSS against 1..32 isovalues (paper "
                         "Figure 7)")
    ap.add_argument("--json", default=None, help="write the results here")
    args = ap.parse_args(argv)
    repeat = args.repeat or (1 if args.quick else 3)
    work = args.work or os.path.join(tempfile.gettempdir(), "mrviz-bench-iso")
    os.makedirs(work, exist_ok=True)
    sizes = args.sizes or ((128,) if args.quick else (512,))
    inputs = []
    if not args.no_head and os.path.exists(HEAD):
        inputs.append(("head256", HEAD))
    inputs += [(f"mix{n}", mixing_layer(os.path.join(work, f"mix{n}.raw"), n)) for n in sizes]
    print(f"load before: {uptime()}; {args.workers} workers / VTK threads, best of {repeat}")
    print(f"{'input':>8} {'L':>2} {'mrviz s':>8} {'vtk s':>7} {'vtk/mrviz':>9} "
          f"{'cpu mrviz':>9} {'cpu vtk':>7} | "
          f"{'triangles':>11} {'vtk tris':>11} | mrviz: {'start':>5} {'read':>5} {'map':>5} "
          f"{'mapcpu':>6} {'shufMB':>6} {'reduce':>6} {'publ':>5} {'RSS MB':>6} | vtk: "
          f"{'read':>5} {'FE':>5} {'write':>5} {'RSS MB':>6}")
    rows = []
    one = {}
    for name, path in inputs:
        for k in (1, 8):
            lv = levels_for(name, k)
            tm, rep = run_mrviz(path, lv, work, args.workers, repeat)
            tv, vi = run_vtk(path, lv, work, args.workers, repeat)
            ph = phases(tm, rep)
            ntri = int(rep["counters"]["triangles"])
            ratio = tv / tm if tv else None
            if k == 1:
                one[name] = tm
            rows.append({"input": name, "levels": k, "mrviz_s": tm, "vtk_s": tv,
                         "vtk_over_mrviz": ratio, "triangles": ntri,
                         "vtk_triangles": vi and vi["triangles"], "phases": ph, "vtk": vi,
                         "eight_over_one": tm / one[name] if k == 8 else None})
            v = vi or {"read": 0, "contour": 0, "write": 0, "peak_rss": 0, "triangles": 0,
                        "cpu": 0}
            print(f"{name:>8} {k:>2} {tm:8.2f} {tv or 0:7.2f} {ratio or 0:9.2f} "
                  f"{ph['cpu']:9.2f} {v['cpu']:7.2f} | {ntri:>11,} "
                  f"{v['triangles']:>11,} | {'':7}{ph['startup']:5.2f} {ph['read_cpu']:5.2f} "
                  f"{ph['map']:5.2f} {ph['map_cpu']:6.2f} {ph['shuffle_bytes'] / 1e6:6.0f} "
                  f"{ph['reduce']:6.2f} {ph['publish']:5.2f} {ph['peak_rss'] / 1e6:6.0f} | "
                  f"{'':5}{v['read']:5.2f} {v['contour']:5.2f} {v['write']:5.2f} "
                  f"{v['peak_rss'] / 1e6:6.0f}", flush=True)
        print(f"{'':8} 8 isovalues / 1 isovalue, mrviz: {rows[-1]['eight_over_one']:.2f}",
              flush=True)
    kernels = [] if args.no_kernels else kernel_table(inputs, repeat)
    fig7 = []
    if args.figure7:
        name, path = [i for i in inputs if i[0].startswith("mix")][-1]
        print(f"\nFigure 7 shape ({name}, local engine, {args.workers} workers)")
        print(f"{'isovalues':>9} {'seconds':>8} {'triangles':>12} {'written MB':>10} "
              f"{'peak RSS MB':>11}")
        for k in (1, 2, 4, 8, 16, 32):
            t, rep = run_mrviz(path, levels_for(name, k), work, args.workers, 1)
            fig7.append({"isovalues": k, "seconds": t,
                         "triangles": int(rep["counters"]["triangles"]),
                         "written_bytes": int(rep["disk_written"]),
                         "peak_rss": rep.get("peak_rss") or 0})
            print(f"{k:>9} {t:>8.2f} {fig7[-1]['triangles']:>12,} "
                  f"{fig7[-1]['written_bytes'] / 1e6:>10.1f} "
                  f"{fig7[-1]['peak_rss'] / 1e6:>11.0f}", flush=True)
    print(f"load after: {uptime()}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": rows, "kernels": kernels, "figure7": fig7}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
