"""What the benchmarks share: where the real data is, the tiled-bunny soup,
the machine's load, best-of timing, peak RSS and a Dask cluster.

Run a benchmark as a script (``python benchmarks/bench_x.py``); its folder is
then on ``sys.path`` and ``from _common import ...`` finds this module.
"""

from __future__ import annotations

import contextlib
import os
import resource
import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))


def _find_data() -> str:
    """``$MRVIZ_DATA``, else ``shared/data`` beside the checkout or beside the
    folder holding it (a git worktree ``wt/NAME``), as the tests find it."""
    if os.environ.get("MRVIZ_DATA"):
        return os.path.abspath(os.environ["MRVIZ_DATA"])
    root = os.path.dirname(HERE)
    for up in (os.path.dirname(root), os.path.dirname(os.path.dirname(root))):
        d = os.path.join(up, "shared", "data")
        if os.path.isdir(d):
            return d
    return os.path.join(os.path.dirname(root), "shared", "data")


#: The real data folder (see :func:`_find_data`).
DATA = _find_data()
#: The paper's surface rendering rate: 933 M triangles in 100 s on 480 cores.
PAPER_TRI_PER_CORE_S = 933e6 / (100 * 480)


def data_file(name: str) -> str:
    """The path of a file of the real data folder (:data:`DATA`)."""
    return os.path.join(DATA, name)


def uptime() -> str:
    """The load averages over 1, 5 and 15 minutes, as ``/proc/loadavg`` says."""
    return " ".join(open("/proc/loadavg").read().split()[:3])


def best_of(fn: Callable[[], Any], repeat: int) -> tuple[float, Any]:
    """The least wall time of ``repeat`` calls of ``fn`` and the last call's result."""
    best, out = float("inf"), None
    for _ in range(max(1, repeat)):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def time_cli(args: list[str]) -> float:
    """Wall seconds of ``mrviz ARGS`` in a fresh Python process, as a user
    times the command from the shell (exits on a failure, with its stderr)."""
    import sys

    cmd = [sys.executable, "-m", "mrviz.cli", *args]
    t = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if p.returncode:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{p.stderr}")
    return wall


@contextlib.contextmanager
def commands_server(no_server: bool, directory: str) -> Iterator[str]:
    """The commands this benchmark times (and their children inherit this):
    through a warm server of this run only (its files in a temporary
    directory under ``directory``, started by ``mrviz server start`` before
    any timing, stopped after), or, with ``no_server``, each in its own
    process (``MRVIZ_SERVER=0``). Yields what to print."""
    import shutil
    import sys
    import tempfile

    old = {k: os.environ.get(k) for k in ("MRVIZ_SERVER", "MRVIZ_SERVER_DIR")}
    srv = tempfile.mkdtemp(prefix="mrviz-server-", dir=directory)
    os.environ["MRVIZ_SERVER"] = "0" if no_server else "1"
    os.environ["MRVIZ_SERVER_DIR"] = srv
    cli = [sys.executable, "-m", "mrviz.cli", "server"]
    try:
        if not no_server:
            subprocess.run([*cli, "start"], check=True, capture_output=True)
        yield ("commands in their own processes (MRVIZ_SERVER=0)" if no_server
               else "commands through a warm server (started before the timings)")
    finally:
        subprocess.run([*cli, "stop"], capture_output=True)
        shutil.rmtree(srv, ignore_errors=True)
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@contextlib.contextmanager
def dask_cluster(workers: int, directory: str, memory_limit: str = "2GiB") -> Iterator[str]:
    """A ``dask scheduler`` and ``workers`` ``dask worker`` processes of one
    thread each on 127.0.0.1, started from their command-line tools (what a
    Dask user keeps running), their files in a temporary directory under
    ``directory``; yields the scheduler file, stops them and removes it after."""
    import shutil
    import tempfile

    from distributed import Client

    directory = tempfile.mkdtemp(prefix="dask-cluster-", dir=directory)
    sfile = os.path.join(directory, "scheduler.json")
    quiet = dict(stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    procs = [subprocess.Popen(["dask", "scheduler", "--host", "127.0.0.1", "--port", "0",
                               "--no-dashboard", "--scheduler-file", sfile], **quiet)]
    try:
        while not os.path.exists(sfile):
            time.sleep(0.05)
        for k in range(workers):
            procs.append(subprocess.Popen(
                ["dask", "worker", "--scheduler-file", sfile, "--nthreads", "1",
                 "--no-dashboard", "--memory-limit", memory_limit,
                 "--local-directory", os.path.join(directory, f"dask-worker-{k}")], **quiet))
        with Client(scheduler_file=sfile, timeout=60) as client:
            client.wait_for_workers(workers, timeout=120)
        yield sfile
    finally:
        for p in reversed(procs):
            with contextlib.suppress(ProcessLookupError):
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        shutil.rmtree(directory, ignore_errors=True)


def peak_rss(children: bool = False) -> int:
    """Peak resident set size in bytes of this process (or of its waited-for children)."""
    who = resource.RUSAGE_CHILDREN if children else resource.RUSAGE_SELF
    return resource.getrusage(who).ru_maxrss * 1024


def tiled_bunny_soup(path: str, triangles: int) -> int:
    """Write (once) a soup of at least ``triangles`` triangles: ``k^3`` copies of
    the bunny range scan (``bunny_scan.ply``, 99,785 triangles) side by side;
    12.47 M triangles for ``triangles=10_000_000``. An existing soup at ``path``
    is kept only if it is such a lattice (its count a multiple of the scan's).
    Returns the triangle count."""
    from mrviz.io.meshes import read_mesh
    from mrviz.io.soup import SoupWriter, soup_info

    src = data_file("bunny_scan.ply")
    if not os.path.exists(src):
        raise SystemExit(f"{src}: the bunny scan is missing (set MRVIZ_DATA to the data folder)")
    m = read_mesh(src)
    v, f = m.vertices, m.faces
    if os.path.exists(path) and os.path.exists(path + ".json"):
        n = soup_info(path, scan=False).count
        if n >= triangles and n % len(f) == 0:
            return n
    tris = v[f]
    k = max(1, int(np.ceil((triangles / len(tris)) ** (1 / 3))))
    ext = (v.max(0) - v.min(0)) * 1.05
    with SoupWriter(path) as w:
        for i in range(k):
            for j in range(k):
                for z in range(k):
                    w.write(tris + np.array([i, j, z], np.float32) * ext)
    return w.count


def vtk_soup_polydata(tris):
    """A triangle soup ``tris`` (n, 3, 3) (or its (3n, 3) points) as an
    in-memory vtkPolyData: its points copied, triangle ``i`` the points
    ``3i, 3i + 1, 3i + 2``."""
    import numpy as np
    import vtk
    from vtk.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray

    pts = np.ascontiguousarray(np.asarray(tris).reshape(-1, 3))
    n = len(pts) // 3
    points = vtk.vtkPoints()
    points.SetData(numpy_to_vtk(pts, deep=True))
    cells = vtk.vtkCellArray()
    cells.SetData(numpy_to_vtkIdTypeArray(np.arange(0, 3 * n + 1, 3, dtype=np.int64), deep=True),
                  numpy_to_vtkIdTypeArray(np.arange(3 * n, dtype=np.int64), deep=True))
    poly = vtk.vtkPolyData()
    poly.SetPoints(points)
    poly.SetPolys(cells)
    return poly


def vtk_offscreen(tris, size: int):
    """VTK's renderer for a triangle soup ``tris`` (n, 3, 3) float32: one
    in-memory vtkPolyData (:func:`vtk_soup_polydata`) behind a mapper, an actor
    and a ``size``×``size`` offscreen render window. Returns ``(window, renderer)``."""
    import vtk

    mapper = vtk.vtkPolyDataMapper()
    mapper.SetInputData(vtk_soup_polydata(tris))
    actor = vtk.vtkActor()
    actor.SetMapper(mapper)
    ren = vtk.vtkRenderer()
    ren.AddActor(actor)
    win = vtk.vtkRenderWindow()
    win.SetOffScreenRendering(1)
    win.AddRenderer(ren)
    win.SetSize(size, size)
    return win, ren
