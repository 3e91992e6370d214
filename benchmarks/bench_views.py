"""Many views in one pass: one ``mrviz render --orbit N`` against N separate
``mrviz render`` commands and against VTK rendering the N views offscreen
from one in-memory copy, on the same soup, cameras and image size.

The soup is the tiled bunny lattice (12.47 M triangles for ``--triangles
10000000``, written once in ``--workdir`` by :func:`_common.tiled_bunny_soup`).

Every ``mrviz`` command is timed from the shell as a user types it, through a
warm server of this run (started before the timings and stopped after,
:func:`_common.commands_server`), or with ``--no-server`` each in its own
process (``MRVIZ_SERVER=0``); the output says which.

* ``mrviz one job``: ``mrviz render SOUP -o OUT.cdb --orbit N``, as a user
  times it; the report gives how often the input was read
  (``views.bytes_read`` against the soup's size; the map's ``bytes_in``).
* ``mrviz separate``: ``mrviz render SOUP -o vK.png --azimuth PHI`` for each
  view, each its own command (``--separate K``: time K of them and scale to N,
  said so in the output).
* ``VTK``: a child process reads the soup once into a ``vtkPolyData``, then per
  view sets the camera (mrviz's, from the same plan), renders offscreen
  (OpenGL through Mesa's llvmpipe here) and writes the PNG
  (``vtkWindowToImageFilter`` + ``vtkPNGWriter``); its wall clock from the
  start of the read to the last PNG.
* the per-view cost: (one job of N views - one job of 1 view) / (N - 1)
  against the 1-view job.

``--part volume``: the same three for ``mrviz volume-render`` of the head MRI
(``t1_head_256.nii.gz``, bench_volume_render's grey ramp, VTK opacity 0 -> 0.5
per unit length): ``-o OUT.cdb --orbit N`` in one command against N separate
``mrviz volume-render --azimuth PHI`` commands, and against VTK's fastest CPU
mapper for it in bench_volume_render (``vtkFixedPointVolumeRayCastMapper``, 2
threads, the same sample distance, mrviz's cameras) rendering the N views from
one in-memory copy, a child process timed from the read to the last PNG.

Usage::

    python benchmarks/bench_views.py --views 36 --size 1024 --workers 2
    python benchmarks/bench_views.py --quick        # 1 M triangles, 8 views of 512^2
    python benchmarks/bench_views.py --part orbit --part separate --cold   # from the disk

``--cold`` drops the soup from the page cache before every timed command, as for a
mesh larger than memory (the one job's later groups of views may still find it cached).

Print with each table the load average (``/proc/loadavg``).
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
from _common import commands_server, tiled_bunny_soup, uptime, vtk_offscreen


def cameras(soup: str, views: int, size: int) -> list[dict]:
    """The cameras of ``--orbit views`` at ``size`` (mrviz's plans)."""
    from mrviz.jobs.views import build_views_job, view_list

    out = os.path.join(tempfile.mkdtemp(), "c.cdb")
    _, vplan, _ = build_views_job(soup, out, view_list(orbit=views), size=(size, size))
    return [p.camera for p in vplan.plans]


def write_png(win, path: str) -> None:
    """Write what the offscreen VTK window ``win`` shows to the PNG ``path``
    (its back buffer, as each view is rendered)."""
    import vtk

    grab = vtk.vtkWindowToImageFilter()
    grab.SetInput(win)
    grab.ReadFrontBufferOff()
    grab.Update()
    w = vtk.vtkPNGWriter()
    w.SetFileName(path)
    w.SetInputConnection(grab.GetOutputPort())
    w.Write()


def vtk_child(soup: str, cams_json: str, size: int, out_dir: str) -> None:
    """Read the soup once into VTK, then render and write each view's PNG."""
    t0 = time.perf_counter()
    import vtk  # noqa: F401  (VTK's import is timed with the load)

    from mrviz.io.soup import read_soup

    tris, _ = read_soup(soup)
    win, ren = vtk_offscreen(tris, size)
    del tris
    t_load = time.perf_counter() - t0
    cams = json.load(open(cams_json))
    first = None
    for i, cd in enumerate(cams):
        c = ren.GetActiveCamera()
        c.SetPosition(*cd["eye"])
        c.SetFocalPoint(*cd["target"])
        c.SetViewUp(*cd["up"])
        c.SetViewAngle(cd["fov"])
        c.SetClippingRange(cd["near"], cd["far"])
        win.Render()
        write_png(win, os.path.join(out_dir, f"vtk_{i:04d}.png"))
        if first is None:
            first = time.perf_counter() - t0
    win.Finalize()
    total = time.perf_counter() - t0
    print(json.dumps({"load": t_load, "first_view_done": first, "total": total,
                      "renderer": win.ReportCapabilities().splitlines()[:3]
                      if hasattr(win, "ReportCapabilities") else []}))


def run_vtk(soup: str, cams: list[dict], size: int, work: str) -> dict:
    cj = os.path.join(work, "cams.json")
    json.dump(cams, open(cj, "w"))
    out = os.path.join(work, "vtk_out")
    shutil.rmtree(out, ignore_errors=True)
    os.makedirs(out)
    t = time.perf_counter()
    p = subprocess.run([sys.executable, __file__, "--vtk-child", soup, cj, str(size), out],
                       capture_output=True, text=True)
    wall = time.perf_counter() - t
    if p.returncode:
        raise SystemExit(f"VTK child failed:\n{p.stderr[-2000:]}")
    res = json.loads(p.stdout.strip().splitlines()[-1])
    res["wall"] = wall
    shutil.rmtree(out, ignore_errors=True)
    return res


def evict(path: str) -> None:
    """Drop ``path``'s pages from the page cache (``posix_fadvise`` DONTNEED): its
    next read comes from the disk, as for data larger than memory."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)


def cli(args: list[str], env: dict | None = None) -> float:
    """Wall seconds of ``mrviz ARGS`` from the shell: a fresh ``mrviz``
    process (``MRVIZ_SERVER`` as ``env`` says, else as the caller's), exits
    on a failure with its stderr."""
    cmd = [shutil.which("mrviz") or "mrviz", *args]
    t = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, env=os.environ | (env or {}))
    wall = time.perf_counter() - t
    if p.returncode:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{p.stderr[-3000:]}")
    return wall


def one_job(soup: str, n: int, size: int, workers: int, work: str, env: dict | None = None,
            cold: bool = False) -> tuple[float, dict]:
    out = os.path.join(work, f"orbit{n}.cdb")
    if cold:
        evict(soup)
    wall = cli(["render", soup, "-o", out, "--orbit", str(n), "--size", f"{size}x{size}",
                "--workers", str(workers), "--no-progress", "--overwrite"], env)
    rep = json.load(open(out + ".report.json"))
    shutil.rmtree(out, ignore_errors=True)
    return wall, rep


def separate(soup: str, n: int, size: int, workers: int, work: str, sample: int,
             env: dict | None = None, cold: bool = False) -> tuple[float, list[float]]:
    """Seconds of ``sample`` separate commands (evenly spread over the orbit),
    scaled to ``n``; with ``cold`` each reads the soup from the disk."""
    walls = []
    for k in np.linspace(0, n - 1, sample).round().astype(int):
        phi = 360.0 * int(k) / n
        out = os.path.join(work, f"sep_{k}.png")
        if cold:
            evict(soup)
        walls.append(cli(["render", soup, "-o", out, "--azimuth", repr(phi),
                          "--size", f"{size}x{size}", "--workers", str(workers),
                          "--no-progress", "--overwrite"], env))
        os.remove(out)
        os.remove(out + ".report.json")
    return sum(walls) * n / len(walls), walls


def iso_sweep(vol: str, nlev: int, nviews: int, size: int, workers: int, work: str,
              sample: int, env: dict | None = None) -> dict:
    """``isosurface --render OUT.cdb`` of ``nlev`` isovalues x an orbit of
    ``nviews`` against ``nlev * nviews`` separate ``--render OUT.png``
    commands (``sample`` of them timed, one isovalue each in turn, scaled)."""
    levels = [repr(float(v)) for v in np.linspace(-1.5, 1.5, nlev)]
    out = os.path.join(work, "iso.cdb")
    common = ["--size", f"{size}x{size}", "--workers", str(workers), "--no-progress",
              "--overwrite"]
    t_one = cli(["isosurface", vol, "--levels", *levels, "--render", out, "--orbit",
                 str(nviews), *common], env)
    rep = json.load(open(out + ".report.json"))
    shutil.rmtree(out, ignore_errors=True)
    total = nlev * nviews
    walls = []
    for i in np.linspace(0, total - 1, sample).round().astype(int):
        lv, vi = levels[int(i) % nlev], int(i) // nlev
        png = os.path.join(work, f"iso_{i}.png")
        walls.append(cli(["isosurface", vol, "--levels", lv, "--render", png, "--azimuth",
                          repr(360.0 * vi / nviews), *common], env))
        os.remove(png)
        os.remove(png + ".report.json")
    return {"one_job": t_one, "separate": sum(walls) * total / len(walls), "walls": walls,
            "report": rep}


def movie(soup: str, frames: int, w: int, h: int, workers: int, work: str,
          env: dict | None = None, memory: str | None = None) -> tuple[float, dict]:
    out = os.path.join(work, "orbit.mp4")
    wall = cli(["render", soup, "-o", out, "--orbit", str(frames), "--size", f"{w}x{h}",
                "--workers", str(workers), "--no-progress", "--overwrite",
                *(["--memory", memory] if memory else [])], env)
    rep = json.load(open(out + ".report.json"))
    os.remove(out)
    return wall, rep


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--part", choices=["orbit", "separate", "vtk", "iso", "movie", "volume"],
                    action="append", help="what to run (default: orbit, separate, vtk); "
                    "each part is one bench invocation of a few minutes")
    ap.add_argument("--triangles", type=int, default=10_000_000)
    ap.add_argument("--soup", default=None, help="an existing lattice soup (else written)")
    ap.add_argument("--views", type=int, default=36)
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--separate", type=int, default=None, metavar="K",
                    help="time K separate commands and scale to --views (default: all)")
    ap.add_argument("--no-server", action="store_true",
                    help="MRVIZ_SERVER=0: every command a fresh process (default: through a "
                         "warm server of this run, started before the timings)")
    ap.add_argument("--cold", action="store_true",
                    help="orbit, separate: drop the soup from the page cache before each "
                         "command, so each reads it from the disk (data larger than memory)")
    ap.add_argument("--volume", default=None, help="iso: a raw float32 field (with sidecar); "
                    "default: the 512^3 mixing layer of bench_isosurface, written once")
    ap.add_argument("--levels", type=int, default=8, help="iso: isovalues (default 8)")
    ap.add_argument("--iso-views", type=int, default=12, help="iso: orbit views (default 12)")
    ap.add_argument("--iso-size", type=int, default=512, help="iso: image side (default 512)")
    ap.add_argument("--frames", type=int, default=360, help="movie: frames (default 360)")
    ap.add_argument("--movie-size", default="1920x1080")
    ap.add_argument("--memory", default=None, help="movie: --memory of the command")
    ap.add_argument("--workdir", default=os.environ.get("MRVIZ_BENCH_DIR",
                                                        tempfile.gettempdir()))
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    if a.quick:
        a.triangles, a.views, a.size = 1_000_000, 8, 512
    os.makedirs(a.workdir, exist_ok=True)
    with commands_server(a.no_server, a.workdir) as how:
        run(a, how)


def run(a: argparse.Namespace, how: str) -> None:
    """The parts asked for, every command through ``how`` (the run's own warm
    server, or fresh processes: :func:`_common.commands_server`)."""
    parts = a.part or ["orbit", "separate", "vtk"]
    env = None  # MRVIZ_SERVER as commands_server set it
    work = tempfile.mkdtemp(prefix="bench-views-", dir=a.workdir)
    soup = a.soup or os.path.join(a.workdir, f"bunny_tiled_{a.triangles}.soup")
    if set(parts) & {"orbit", "separate", "vtk", "movie"}:
        ntri = tiled_bunny_soup(soup, a.triangles)
        size_b = os.path.getsize(soup)
        print(f"soup {soup}: {ntri:,} triangles, {size_b / 2**20:,.0f} MiB; {a.views} views of "
              f"{a.size}^2 on {a.workers} workers; {how}"
              f"{'; the soup read from the disk by every command (--cold)' if a.cold else ''}; "
              f"load {uptime()}", flush=True)
        # warm numba's cache, the server and the page cache (not timed)
        cli(["render", soup, "-o", os.path.join(work, "warm.cdb"), "--orbit", "2",
             "--size", "64x64", "--workers", str(a.workers), "--no-progress", "--overwrite"],
            env)
    tn = None
    if "orbit" in parts:
        t1, _ = one_job(soup, 1, a.size, a.workers, work, env, a.cold)
        tn, rep = one_job(soup, a.views, a.size, a.workers, work, env, a.cold)
        v = rep["views"]
        bytes_in = rep["steps"][0]["map"]["bytes_in"]
        per = (tn - t1) / max(1, a.views - 1)
        print(f"mrviz one job, 1 view: {t1:.2f} s; {a.views} views: {tn:.2f} s "
              f"({tn / a.views:.3f} s a view; per extra view {per:.3f} s "
              f"= {per / t1:.2f}x the 1-view job); job wall {rep['wall']:.2f} s; "
              f"load {uptime()}", flush=True)
        print(f"  input read {v['input_reads']:.3f} times ({v['bytes_read']:,} bytes of "
              f"{size_b:,}; {v['groups']} group(s) of views); map bytes_in {bytes_in:,} = "
              f"{bytes_in / size_b:.3f}x the input (target within 5 %)", flush=True)
    if "separate" in parts:
        if tn is None:
            tn, _ = one_job(soup, a.views, a.size, a.workers, work, env, a.cold)
        k = a.separate or a.views
        sep, walls = separate(soup, a.views, a.size, a.workers, work, k, env, a.cold)
        what = "" if k == a.views else f" (scaled from {k}: {', '.join(f'{w:.2f}' for w in walls)})"
        print(f"mrviz {a.views} separate commands: {sep:.2f} s{what}, {sep / a.views:.2f} s each; "
              f"one job ({tn:.2f} s) is {sep / tn:.2f}x faster (target >= 4x); "
              f"load {uptime()}", flush=True)
    if "vtk" in parts:
        if tn is None:
            tn, _ = one_job(soup, a.views, a.size, a.workers, work, env)
        cams = cameras(soup, a.views, a.size)
        r = run_vtk(soup, cams, a.size, work)
        print(f"VTK, one in-memory copy, {a.views} views offscreen + PNG: {r['wall']:.2f} s "
              f"(load {r['load']:.2f} s, render+write {(r['total'] - r['load']):.2f} s, "
              f"{(r['total'] - r['load']) / a.views:.3f} s a view; {r['renderer']}); mrviz one "
              f"job ({tn:.2f} s) is {r['wall'] / tn:.2f}x faster (target >= 2x); "
              f"load {uptime()}", flush=True)
    if "iso" in parts:
        sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
        from bench_isosurface import mixing_layer

        vol = a.volume or mixing_layer(os.path.join(a.workdir, "mix512.raw"), 512)
        print(f"volume {vol}: {os.path.getsize(vol) / 2**20:,.0f} MiB; {a.levels} isovalues x "
              f"{a.iso_views} views of {a.iso_size}^2 on {a.workers} workers; {how}; "
              f"load {uptime()}", flush=True)
        cli(["isosurface", vol, "--levels", "0.0", "--render", os.path.join(work, "w.cdb"),
             "--orbit", "2", "--size", "64x64", "--no-progress", "--overwrite"], env)
        r = iso_sweep(vol, a.levels, a.iso_views, a.iso_size, a.workers, work,
                      a.separate or a.levels * a.iso_views, env)
        v, rep = r["report"]["views"], r["report"]
        n = a.levels * a.iso_views
        print(f"mrviz one job, {n} images: {r['one_job']:.2f} s (job wall {rep['wall']:.2f} s, "
              f"{v['groups']} group(s), volume read {v['input_reads']:.2f} times, peak RSS "
              f"{(rep.get('peak_rss') or 0) / 2**20:,.0f} MiB, "
              f"{int(rep['counters'].get('isosurface_triangles', 0)):,} isosurface triangles)",
              flush=True)
        k = len(r["walls"])
        print(f"mrviz {n} separate commands: {r['separate']:.2f} s"
              + (f" (scaled from {k}: {', '.join(f'{w:.2f}' for w in r['walls'])})"
                 if k != n else "")
              + f"; one job is {r['separate'] / r['one_job']:.2f}x faster; load {uptime()}",
              flush=True)
    if "volume" in parts:
        volume_part(a, work, env, how)
    if "movie" in parts:
        w, h = (int(x) for x in a.movie_size.split("x"))
        wall, rep = movie(soup, a.frames, w, h, a.workers, work, env, a.memory)
        v = rep["views"]
        print(f"mrviz {a.frames}-frame orbit of {w}x{h} to MP4: {wall:.1f} s "
              f"({a.frames / wall * 3600:,.0f} frames an hour; job wall {rep['wall']:.1f} s; "
              f"{v['groups']} group(s), the input read {v['input_reads']:.2f} times; peak RSS "
              f"{(rep.get('peak_rss') or 0) / 2**20:,.0f} MiB); load {uptime()}", flush=True)
    shutil.rmtree(work, ignore_errors=True)


def vtk_volume_child(tf_json: str, cams_json: str, size: int, step: float, out_dir: str
                     ) -> None:
    """Read the head MRI once into a vtkImageData, then render each view
    with vtkFixedPointVolumeRayCastMapper (2 threads) and write its PNG."""
    t0 = time.perf_counter()
    import vtk  # noqa: F401  (VTK's import is timed with the load)
    from bench_volume_render import HEAD, vtk_image, vtk_volume_window

    from mrviz.io.volume import open_volume
    from mrviz.kernels import transfer

    vol = open_volume(HEAD)
    arr = np.asarray(vol.memmap())
    rng = (float(arr.min()), float(arr.max()))
    data = vtk_image(arr, vol.array_spacing())
    del arr
    res = transfer.get(tf_json).resolve(rng, 1.0)
    win, ren = vtk_volume_window(data, "vtkFixedPointVolumeRayCastMapper", res, step, size,
                                 size)
    t_load = time.perf_counter() - t0
    for i, cd in enumerate(json.load(open(cams_json))):
        c = ren.GetActiveCamera()
        c.SetPosition(*cd["eye"])
        c.SetFocalPoint(*cd["target"])
        c.SetViewUp(*cd["up"])
        c.SetViewAngle(cd["fov"])
        ren.ResetCameraClippingRange()
        win.Render()
        write_png(win, os.path.join(out_dir, f"vtk_{i:04d}.png"))
    print(json.dumps({"load": t_load, "total": time.perf_counter() - t0,
                      "mapper": "vtkFixedPointVolumeRayCastMapper"}))


def volume_part(a: argparse.Namespace, work: str, env: dict | None, how: str) -> None:
    """The head MRI's orbit: one command, separate commands, VTK (see the
    module's docstring)."""
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from bench_volume_render import HEAD, grey_tf

    from mrviz.io.volume import open_volume
    from mrviz.jobs.views import view_list
    from mrviz.jobs.volume_views import build_volume_views_job

    arr = np.asarray(open_volume(HEAD).memmap())
    tf = grey_tf(os.path.join(work, "grey.json"), float(arr.min()), float(arr.max()))
    del arr
    n, size = a.views, a.size
    common = ["--tf", tf, "--size", f"{size}x{size}", "--workers", str(a.workers),
              "--background", "black", "--no-progress", "--overwrite"]
    print(f"volume {HEAD}: 256^3 uint8; {n} views of {size}^2 on {a.workers} workers, "
          f"grey ramp; {how}; load {uptime()}", flush=True)
    cli(["volume-render", HEAD, "-o", os.path.join(work, "w.cdb"), "--orbit", "2",
         *common[:2], "--size", "64x64", "--no-progress", "--overwrite"], env)  # warm
    walls = {}
    for k in (1, n):
        out = os.path.join(work, f"vol{k}.cdb")
        walls[k] = cli(["volume-render", HEAD, "-o", out, "--orbit", str(k), *common], env)
        rep = json.load(open(out + ".report.json"))
        shutil.copy(os.path.join(out, "image", "000000.png"), os.path.join(work, "vfirst.png"))
        shutil.rmtree(out, ignore_errors=True)
    t1, tn = walls[1], walls[n]
    v = rep["views"]
    per = (tn - t1) / max(1, n - 1)
    print(f"mrviz volume-render, one command, 1 view: {t1:.2f} s; {n} views: {tn:.2f} s "
          f"({tn / n:.3f} s a view; each extra view {per:.3f} s = {per / t1:.2f}x the 1-view "
          f"command); job wall {rep['wall']:.2f} s; method {rep['volume_render']['method']}; "
          f"the volume read {v['input_reads']:.2f} times; peak RSS "
          f"{(rep.get('peak_rss') or 0) / 2**20:,.0f} MiB; load {uptime()}", flush=True)
    k = a.separate or n
    sep = []
    for i in np.linspace(0, n - 1, k).round().astype(int):
        png = os.path.join(work, f"vsep_{i}.png")
        sep.append(cli(["volume-render", HEAD, "-o", png, "--azimuth", repr(360.0 * int(i) / n),
                        *common], env))
        os.remove(png)
        os.remove(png + ".report.json")
    total = sum(sep) * n / len(sep)
    what = "" if k == n else f" (scaled from {k}: {', '.join(f'{w:.2f}' for w in sep)})"
    print(f"mrviz {n} separate volume-render commands: {total:.2f} s{what}, {total / n:.2f} s "
          f"each; one command ({tn:.2f} s) is {total / tn:.2f}x faster; load {uptime()}",
          flush=True)
    _, vplan, images, _ = build_volume_views_job(HEAD, os.path.join(work, "c.cdb"),
                                                 view_list(orbit=n), tf=tf, size=(size, size))
    cj = os.path.join(work, "vcams.json")
    json.dump([p.camera for p in vplan.plans], open(cj, "w"))
    out = os.path.join(work, "vtk_vol")
    os.makedirs(out, exist_ok=True)
    t = time.perf_counter()
    p = subprocess.run([sys.executable, __file__, "--vtk-volume-child", tf, cj, str(size),
                        repr(images[0].plan.step), out], capture_output=True, text=True)
    wall = time.perf_counter() - t
    if p.returncode:
        raise SystemExit(f"VTK volume child failed:\n{p.stderr[-2000:]}")
    r = json.loads(p.stdout.strip().splitlines()[-1])
    from mrviz.io.image import read_png

    diff = np.abs(read_png(os.path.join(out, "vtk_0000.png"))[..., :3].astype(int)
                  - read_png(os.path.join(work, "vfirst.png"))[..., :3].astype(int)).mean()
    shutil.rmtree(out, ignore_errors=True)
    print(f"VTK {r['mapper']}, one in-memory copy, {n} views + PNG: {wall:.2f} s (load "
          f"{r['load']:.2f} s, render+write {(r['total'] - r['load']) / n:.3f} s a view; "
          f"view 0 differs from mrviz's by {diff:.2f}/255 mean |RGB|); "
          f"mrviz one command ({tn:.2f} s) is {wall / tn:.2f}x faster; load {uptime()}",
          flush=True)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--vtk-child":
        vtk_child(sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5])
    elif len(sys.argv) > 1 and sys.argv[1] == "--vtk-volume-child":
        sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
        vtk_volume_child(sys.argv[2], sys.argv[3], int(sys.argv[4]), float(sys.argv[5]),
                         sys.argv[6])
    else:
        main()
