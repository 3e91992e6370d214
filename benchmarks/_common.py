"""What the benchmarks share: where the real data is, the tiled-bunny soup,
the machine's load, best-of timing and peak RSS.

Run a benchmark as a script (``python benchmarks/bench_x.py``); its folder is
then on ``sys.path`` and ``from _common import ...`` finds this module.
"""

from __future__ import annotations

import os
import resource
import time
from collections.abc import Callable
from typing import Any

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
#: The real data: ``$MRVIZ_DATA``, else ``shared/data`` beside the checkout's folder.
DATA = os.environ.get("MRVIZ_DATA") or os.path.normpath(
    os.path.join(HERE, "..", "..", "shared", "data"))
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


def peak_rss(children: bool = False) -> int:
    """Peak resident set size in bytes of this process (or of its waited-for children)."""
    who = resource.RUSAGE_CHILDREN if children else resource.RUSAGE_SELF
    return resource.getrusage(who).ru_maxrss * 1024


def tiled_bunny_soup(path: str, triangles: int) -> int:
    """Write (once) a soup of at least ``triangles`` triangles: ``k^3`` copies of
    the bunny range scan (``bunny_scan.ply``) side by side, or of a torus knot
    where the data folder is absent. Returns the triangle count."""
    from mrviz.io.meshes import read_mesh
    from mrviz.io.soup import SoupWriter, soup_info

    if os.path.exists(path) and os.path.exists(path + ".json"):
        n = soup_info(path, scan=False).count
        if n >= triangles:
            return n
    src = data_file("bunny_scan.ply")
    if os.path.exists(src):
        m = read_mesh(src)
        v, f = m.vertices, m.faces
    else:
        from mrviz.commands.demo import torus_knot

        v, f = torus_knot(n=2000, m=50)
    tris = v[f]
    k = max(1, int(np.ceil((triangles / len(tris)) ** (1 / 3))))
    ext = (v.max(0) - v.min(0)) * 1.05
    with SoupWriter(path) as w:
        for i in range(k):
            for j in range(k):
                for z in range(k):
                    w.write(tris + np.array([i, j, z], np.float32) * ext)
    return w.count
