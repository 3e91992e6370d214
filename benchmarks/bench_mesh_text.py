"""Reading text meshes: mrviz's streamed OBJ and ASCII STL readers against
meshio on the same files, each read in a fresh process (wall time and peak
RSS of that process), plus the whole ``mrviz convert`` command a user times.

Inputs (written once in ``--workdir``): the Stanford bunny (``bunny.obj`` of
the shared data) tiled k times along x, as OBJ (``%.6f`` coordinates, ``f a b
c`` faces) at about 340 thousand triangles (a motor-bike-sized case) and at
10 million, and as ASCII STL at about 340 thousand.

Usage::

    python benchmarks/bench_mesh_text.py [--big 10000000] [--meshio-max 10000000]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

from _common import DATA

HERE = os.path.dirname(os.path.abspath(__file__))
SRC = os.path.join(HERE, "..", "src")

CHILD = r"""
import json, resource, sys, time
path, reader = sys.argv[1], sys.argv[2]
walls = []
for _ in range(2):  # the first read pays the imports (numba's start and cache loads)
    t = time.perf_counter()
    if reader == "mrviz":
        from mrviz.io.meshes import read_mesh
        m = read_mesh(path)
        nv, nf = len(m.vertices), len(m.faces)
    else:
        import meshio
        m = meshio.read(path)
        nv, nf = len(m.points), sum(len(c.data) for c in m.cells)
    walls.append(time.perf_counter() - t)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    del m
    if len(walls) == 1 and reader == "meshio" and walls[0] > 60:
        break  # a slow peer is timed once
print(json.dumps({"wall": walls[0], "again": walls[-1], "rss": rss, "vertices": nv,
                  "faces": nf}))
"""


def make_tiled(kind: str, path: str, triangles: int) -> int:
    """The bunny tiled along x until it has >= ``triangles`` triangles."""
    import numpy as np

    from mrviz.io.meshes import read_mesh

    bunny = read_mesh(os.path.join(DATA, "bunny.obj"))
    k = -(-triangles // len(bunny.faces))
    if os.path.exists(path):
        return k * len(bunny.faces)
    width = float(np.ptp(bunny.vertices[:, 0])) * 1.1
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        if kind == "obj":
            f.write(f"# the Stanford bunny tiled {k} times along x\n")
            for i in range(k):
                v = bunny.vertices + np.float32([i * width, 0, 0])
                f.write("".join("v {:.6f} {:.6f} {:.6f}\n".format(*r) for r in v.tolist()))
            for i in range(k):
                fc = bunny.faces + 1 + i * len(bunny.vertices)
                f.write("".join("f {} {} {}\n".format(*r) for r in fc.tolist()))
        else:
            f.write("solid tiled\n")
            for i in range(k):
                tris = (bunny.vertices + np.float32([i * width, 0, 0]))[bunny.faces]
                facet = ("facet normal 0 0 0\n outer loop\n"
                         + "  vertex {:.6f} {:.6f} {:.6f}\n" * 3 + " endloop\nendfacet\n")
                f.write("".join(facet.format(*t) for t in tris.reshape(-1, 9).tolist()))
            f.write("endsolid tiled\n")
    os.replace(tmp, path)
    return k * len(bunny.faces)


def read_in_child(path: str, reader: str) -> dict:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([SRC, os.environ.get("PYTHONPATH", "")]))
    out = subprocess.run([sys.executable, "-c", CHILD, path, reader], env=env, check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--small", type=int, default=300_000, help="triangles of the small case")
    ap.add_argument("--big", type=int, default=10_000_000, help="triangles of the big OBJ")
    ap.add_argument("--meshio-max", type=int, default=20_000_000,
                    help="run meshio only up to this many triangles")
    ap.add_argument("--workdir", default=os.path.join(tempfile.gettempdir(), "mrviz-bench-text"))
    args = ap.parse_args(argv)
    os.makedirs(args.workdir, exist_ok=True)
    sys.path.insert(0, SRC)
    cases = [("obj", args.small), ("stl", args.small), ("obj", args.big)]
    read_in_child(os.path.join(DATA, "bunny.obj"), "mrviz")  # numba cache warm
    print(f"{'file':28s} {'MiB':>5s} {'triangles':>11s} {'reader':>7s} {'1st read s':>11s} "
          f"{'2nd read s':>11s} {'peak RSS MiB':>13s} {'meshio/mrviz 1st, 2nd':>22s}", flush=True)
    for case, (kind, n) in enumerate(cases):
        path = os.path.join(args.workdir, f"bunny_tiled_{n}.{kind}")
        t = time.perf_counter()
        n = make_tiled(kind, path, n)
        made = time.perf_counter() - t
        if made > 1:
            print(f"  (wrote {path} in {made:.0f} s)", flush=True)
        size = os.path.getsize(path) / 2**20
        rows = {"mrviz": read_in_child(path, "mrviz")}
        if n <= args.meshio_max:
            rows["meshio"] = read_in_child(path, "meshio")
        for name, r in rows.items():
            assert r["faces"] == n, (name, r)
            a, b = rows["mrviz"], rows.get("meshio")
            ratio = (f"{b['wall'] / a['wall']:10.1f}, {b['again'] / a['again']:.1f}"
                     if name == "meshio" else "")
            print(f"{os.path.basename(path):28s} {size:5.0f} {n:11,d} {name:>7s} "
                  f"{r['wall']:11.2f} {r['again']:11.2f} {r['rss'] / 2**20:13.0f} {ratio}",
                  flush=True)
        if case == len(cases) - 1:
            soup = os.path.join(args.workdir, "convert.soup")
            env = dict(os.environ,
                       PYTHONPATH=os.pathsep.join([SRC, os.environ.get("PYTHONPATH", "")]))
            t = time.perf_counter()
            subprocess.run([sys.executable, "-m", "mrviz.cli", "convert", path, "-o", soup,
                            "--overwrite"], env=env, check=True, capture_output=True)
            print(f"  mrviz convert {os.path.basename(path)} -o convert.soup (whole command): "
                  f"{time.perf_counter() - t:.2f} s", flush=True)
            for p in (soup, soup + ".json"):
                if os.path.exists(p):
                    os.remove(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
