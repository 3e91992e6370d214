"""Isosurface benchmark: mrviz (kernel alone, local engine on 1 and 2 workers)
against scikit-image and VTK's vtkFlyingEdges3D, plus the shape of Figure 7.

Inputs (made deterministically, cached in ``--work``):

* synthetic float32 fields of 256^3 and 512^3: a Rayleigh-Taylor-like mixing
  layer, ``f = (z - n/2) / (n/8) + 2.5 * noise(x, y, z)`` with two octaves of
  smooth value noise, so the isosurfaces in ``[-1.5, 1.5]`` are convoluted
  sheets inside a band of the volume;
* the real head MRI ``../shared/data/t1_head_256.nii.gz`` (uint8).

For each input and for 1 and 8 isovalues it prints voxels x isovalues per
second and the ratios to the peers (single-threaded runs in CPU time, parallel
runs in wall time; best of ``--repeat``). No peer shares work between isovalues, so
they run once per isovalue (VTK's ``SetNumberOfContours(8)`` loops internally).
Then the job's time and bytes written against 1, 2, 4, 8, 16 isovalues (paper
Figure 7) as a table and a PNG plot.

Usage::

    python benchmarks/bench_isosurface.py            # full scale (256^3, 512^3, head)
    python benchmarks/bench_isosurface.py --quick    # 64^3, 128^3, head downsampled

Peers: ``pip install scikit-image vtk`` (skipped with a note when missing).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time

import numpy as np
from numba import njit

HERE = os.path.dirname(os.path.abspath(__file__))
HEAD = os.path.join(HERE, "..", "..", "shared", "data", "t1_head_256.nii.gz")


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


def head_volume(work: str, quick: bool) -> str:
    import nibabel as nib

    if not quick:
        return HEAD
    out = os.path.join(work, "head_128.npy")
    if not os.path.exists(out):
        v = np.asarray(nib.load(HEAD).dataobj).T[::2, ::2, ::2]
        np.save(out, np.ascontiguousarray(v))
    return out


def levels_for(name: str, k: int) -> list[float]:
    if name.startswith("head"):
        return list(np.linspace(30.5, 160.5, k)) if k > 1 else [90.5]
    return list(np.linspace(-1.5, 1.5, k)) if k > 1 else [0.0]


# --------------------------------------------------------------------------- runners


#: Single-threaded runs (the kernel, scikit-image, sequential VTK) are timed in
#: process CPU time, a fair per-core figure on a shared machine; parallel runs
#: (jobs, VTK on two threads) in wall time.
CLOCK = {"cpu": time.process_time, "wall": time.perf_counter}


def best_of(fn, repeat: int, clock: str = "wall") -> tuple[float, object]:
    best, out = np.inf, None
    now = CLOCK[clock]
    for _ in range(repeat):
        t = now()
        out = fn()
        best = min(best, now() - t)
    return best, out


def run_kernel(vol, levels, repeat):
    from mrviz.kernels.marching_cubes import marching_cubes_chunks

    data = vol.read_slab(0, vol.shape[0])
    lv = np.sort(np.asarray(levels, np.float64))
    marching_cubes_chunks(data[:3], lv)  # load the compiled kernel
    t, chunks = best_of(lambda: marching_cubes_chunks(data, lv), repeat, "cpu")
    return t, sum(len(r) for _, r in chunks)


def run_skimage(vol, levels, repeat):
    try:
        from skimage.measure import marching_cubes
    except ImportError:
        return None, None
    data = vol.read_slab(0, vol.shape[0]).astype(np.float32)

    def go():
        return sum(len(marching_cubes(data, lv)[1]) for lv in levels)

    return best_of(go, repeat, "cpu")


def run_vtk(vol, levels, repeat, backend="Sequential", threads=1):
    try:
        import vtk
        from vtk.util import numpy_support
    except ImportError:
        return None, None
    smp = vtk.vtkSMPTools()
    smp.SetBackend(backend)
    if backend != "Sequential":
        smp.Initialize(threads)
    data = vol.read_slab(0, vol.shape[0]).astype(np.float32)
    img = vtk.vtkImageData()
    img.SetDimensions(data.shape[2], data.shape[1], data.shape[0])
    img.GetPointData().SetScalars(numpy_support.numpy_to_vtk(data.ravel(), deep=1))

    def go():
        fe = vtk.vtkFlyingEdges3D()
        fe.SetInputData(img)
        fe.SetNumberOfContours(len(levels))
        for i, lv in enumerate(levels):
            fe.SetValue(i, float(lv))
        fe.ComputeNormalsOff()
        fe.ComputeGradientsOff()
        fe.ComputeScalarsOff()
        fe.Update()
        return fe.GetOutput().GetNumberOfCells()

    out = best_of(go, repeat, "cpu" if backend == "Sequential" else "wall")
    smp.SetBackend("Sequential")
    return out


def run_job(path, levels, workers, work, repeat):
    import mrviz

    out = os.path.join(work, f"out_w{workers}")

    def go():
        r = mrviz.isosurface(path, levels, out, engine="local", workers=workers)
        st = r.report["steps"][0]
        return (int(r.counters["triangles"]),
                int(st["map"]["disk_written"] + st["reduce"]["disk_written"]),
                sum(os.path.getsize(os.path.join(out, f)) for f in os.listdir(out)))

    t, res = best_of(go, repeat)
    shutil.rmtree(out, ignore_errors=True)
    return t, res


# --------------------------------------------------------------------------- main


def fmt(x: float | None, nd: int = 1) -> str:
    return "-" if x is None else f"{x:.{nd}f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="small inputs, one repeat")
    ap.add_argument("--work", default=None, help="directory for inputs and outputs")
    ap.add_argument("--repeat", type=int, default=None, help="best of N runs (default 3; 1 quick)")
    ap.add_argument("--sizes", type=int, nargs="+", default=None,
                    help="sides of the synthetic fields (default 256 512; 64 128 with --quick)")
    ap.add_argument("--no-figure7", action="store_true")
    ap.add_argument("--json", default=None, help="write the results here")
    args = ap.parse_args(argv)
    repeat = args.repeat or (2 if args.quick else 3)
    work = args.work or os.path.join(tempfile.gettempdir(), "mrviz-bench-iso")
    os.makedirs(work, exist_ok=True)
    sizes = args.sizes or ((64, 128) if args.quick else (256, 512))

    from mrviz.io.volume import open_volume

    inputs = [(f"mix{n}", mixing_layer(os.path.join(work, f"mix{n}.raw"), n)) for n in sizes]
    if os.path.exists(HEAD):
        inputs.append(("head" + ("128" if args.quick else "256"), head_volume(work, args.quick)))
    rows = []
    print(f"{'input':>8} {'L':>2} {'triangles':>11} | M voxel*iso/s: {'kernel':>7} {'job w1':>7} "
          f"{'job w2':>7} {'skimage':>7} {'vtkFE1':>7} {'vtkFE2':>7} | kernel/sk kernel/FE "
          f"w2/w1 w2/FE2 | 8L/1L kernel")
    kernel_1 = {}
    for name, path in inputs:
        vol = open_volume(path)
        nvox = int(np.prod(vol.shape))
        for k in (1, 8):
            lv = levels_for(name, k)
            tk, ntri = run_kernel(vol, lv, repeat)
            ts, _ = run_skimage(vol, lv, 1 if k == 8 or args.quick else repeat)
            tv1, nv = run_vtk(vol, lv, repeat)
            tv2, _ = run_vtk(vol, lv, repeat, "STDThread", 2)
            tj1, (_, _, _) = run_job(path, lv, 1, work, repeat)
            tj2, (ntj, _, _) = run_job(path, lv, 2, work, repeat)
            rate = {key: (nvox * k / t / 1e6 if t else None) for key, t in
                    (("kernel", tk), ("job1", tj1), ("job2", tj2), ("skimage", ts),
                     ("vtk1", tv1), ("vtk2", tv2))}
            if k == 1:
                kernel_1[name] = tk
            ratio = {
                "kernel/skimage": tk and ts and ts / tk,
                "kernel/vtk1": tk and tv1 and tv1 / tk,
                "job2/job1": tj1 / tj2,
                "job2/vtk2": tv2 and tv2 / tj2,
                "8L/1L": tk / kernel_1[name] if k == 8 else None,
            }
            rows.append({"input": name, "shape": list(vol.shape), "levels": k,
                         "triangles": ntri, "vtk_triangles": nv, "job_triangles": ntj,
                         "seconds": {"kernel": tk, "job1": tj1, "job2": tj2, "skimage": ts,
                                     "vtk1": tv1, "vtk2": tv2},
                         "rate": rate, "ratio": ratio})
            print(f"{name:>8} {k:>2} {ntri:>11,} | {'':15}{fmt(rate['kernel']):>7} "
                  f"{fmt(rate['job1']):>7} {fmt(rate['job2']):>7} {fmt(rate['skimage']):>7} "
                  f"{fmt(rate['vtk1']):>7} {fmt(rate['vtk2']):>7} | "
                  f"{fmt(ratio['kernel/skimage'], 2):>9} {fmt(ratio['kernel/vtk1'], 2):>9} "
                  f"{fmt(ratio['job2/job1'], 2):>5} {fmt(ratio['job2/vtk2'], 2):>6} | "
                  f"{fmt(ratio['8L/1L'], 2):>5}", flush=True)

    fig7 = []
    if not args.no_figure7:
        name, path = [i for i in inputs if i[0].startswith("mix")][-1]  # the largest synthetic
        print(f"\nFigure 7 shape ({name}, local engine, 2 workers)")
        print(f"{'isovalues':>9} {'seconds':>8} {'triangles':>12} {'shuffle MB':>10} "
              f"{'output MB':>9}")
        for k in (1, 2, 4, 8, 16):
            t, (ntri, written, outb) = run_job(path, levels_for(name, k), 2, work, 1)
            fig7.append({"isovalues": k, "seconds": t, "triangles": ntri,
                         "written_bytes": written, "output_bytes": outb})
            print(f"{k:>9} {t:>8.2f} {ntri:>12,} {written / 1e6:>10.1f} {outb / 1e6:>9.1f}",
                  flush=True)
        try:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt

            fig, ax = plt.subplots(figsize=(5, 3.5))
            ks = [r["isovalues"] for r in fig7]
            ax.plot(ks, [r["seconds"] for r in fig7], "o-", label="time (s)")
            ax.set_xscale("log", base=2)
            ax.set_xlabel("isovalues")
            ax.set_ylabel("seconds")
            ax2 = ax.twinx()
            ax2.plot(ks, [r["written_bytes"] / 1e6 for r in fig7], "s--", color="C1",
                     label="written (MB)")
            ax2.set_ylabel("temporary data written (MB)")
            ax.set_title(f"isosurface job, {name}")
            fig.tight_layout()
            png = os.path.join(work, "figure7.png")
            fig.savefig(png, dpi=120)
            print(f"plot: {png}")
        except ImportError:
            print("(matplotlib missing: no plot)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": rows, "figure7": fig7}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
