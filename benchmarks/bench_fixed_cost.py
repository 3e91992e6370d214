"""Fixed cost: what a user waits for a tiny job, from the shell prompt to the
exit, with and without the warm server, beside the job's own wall (its
report), and the peers' start-up in the same run.

Rows (each a fresh process started with ``subprocess``, best of ``--repeat``
after one warm-up run, numba's cache warm):

* ``mrviz render`` of a 1,000-triangle soup to 64x64: local engine, inline;
* ``mrviz volume-render`` of a 32³ NIfTI to 64x64;
* the second tiny render on Spark ``local[2]`` (the first starts Spark);
* in one Python process (a notebook, a script): the second ``mrviz.render``
  call of the tiny soup;
* ``python -c "import vtk"``, ``python -c "import datashader"``, and
  datashader's whole script for the same soup at 64x64 (read, mesh, trimesh,
  shade, save a PNG).

Targets (issue 18): tiny job ≤ 0.5 s local and ≤ 0.4 s inline from the shell;
second in-process call ≤ 0.15 s; second tiny Spark command ≤ 1.5 s.

Usage::

    python benchmarks/bench_fixed_cost.py [--repeat 5] [--no-spark] [--no-peers]
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time

import numpy as np
from _common import uptime

HERE = os.path.dirname(os.path.abspath(__file__))
SRC = os.path.join(os.path.dirname(HERE), "src")

TARGETS = {"render local": 0.5, "render inline": 0.4, "volume-render local": 0.5,
           "render spark (2nd)": 1.5, "2nd call in one process": 0.15}


def make_inputs(d: str) -> dict[str, str]:
    from mrviz.io.soup import write_soup

    rng = np.random.default_rng(0)
    c = rng.random((1000, 1, 3)).astype(np.float32)
    tris = c + 0.05 * rng.standard_normal((1000, 3, 3)).astype(np.float32)
    soup = os.path.join(d, "tiny.soup")
    write_soup(soup, tris)
    import nibabel as nib

    x = np.linspace(-1, 1, 32)
    vol = np.exp(-4 * (x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2))
    nii = os.path.join(d, "tiny.nii.gz")
    nib.save(nib.Nifti1Image((vol * 200).astype(np.uint8), np.eye(4)), nii)
    return {"soup": soup, "nii": nii}


def shell(argv: list[str], env: dict, cwd: str) -> tuple[float, float | None]:
    """Wall of a fresh process, and the job's own wall from its report (when
    the command writes ``out*.report.json`` in ``cwd``)."""
    for old in glob.glob(os.path.join(cwd, "out*.report.json")):
        os.remove(old)
    t = time.perf_counter()
    r = subprocess.run(argv, env=env, cwd=cwd, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if r.returncode != 0:
        raise RuntimeError(f"{argv}: exit {r.returncode}: {r.stderr.strip()[-500:]}")
    reports = glob.glob(os.path.join(cwd, "out*.report.json"))
    job = json.load(open(reports[0]))["wall"] if reports else None
    return wall, job


def best(argv, env, cwd, repeat: int) -> tuple[float, float | None]:
    shell(argv, env, cwd)  # warm-up (starts the server, fills caches)
    runs = [shell(argv, env, cwd) for _ in range(repeat)]
    return min(runs, key=lambda r: r[0])


DATASHADER = textwrap.dedent("""
    import sys, numpy as np, pandas as pd, datashader as ds, datashader.transfer_functions as tf
    from mrviz.io.soup import read_soup
    tris, _ = read_soup(sys.argv[1])
    v = tris.reshape(-1, 3)
    verts = pd.DataFrame({"x": v[:, 0], "y": v[:, 1], "z": v[:, 2]})
    faces = pd.DataFrame(np.arange(len(v)).reshape(-1, 3), columns=["v0", "v1", "v2"])
    cvs = ds.Canvas(plot_width=64, plot_height=64)
    agg = cvs.trimesh(verts, faces, mesh=ds.utils.mesh(verts, faces), agg=ds.mean("z"))
    tf.shade(agg).to_pil().save(sys.argv[2])
""")

SECOND_CALL = textwrap.dedent("""
    import sys, time, mrviz
    soup, out, engine = sys.argv[1:4]
    mrviz.render(soup, out, size=(64, 64), engine=engine, overwrite=True)
    best = 1e9
    for _ in range(int(sys.argv[4])):
        t = time.perf_counter()
        mrviz.render(soup, out, size=(64, 64), engine=engine, overwrite=True)
        best = min(best, time.perf_counter() - t)
    print(best)
""")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--no-spark", action="store_true")
    ap.add_argument("--no-peers", action="store_true")
    args = ap.parse_args(argv)
    d = tempfile.mkdtemp(prefix="mrviz-fixed-")
    srv = os.path.join(d, "server")
    os.mkdir(srv, 0o700)
    inp = make_inputs(d)
    base = dict(os.environ, PYTHONPATH=os.pathsep.join([SRC, os.environ.get("PYTHONPATH", "")]),
                MRVIZ_SERVER_DIR=srv)
    modes = {"server": dict(base, MRVIZ_SERVER="1"), "no server": dict(base, MRVIZ_SERVER="0")}
    mrviz = [sys.executable, "-m", "mrviz.cli"]
    common = ["-o", "out.png", "--size", "64x64", "--overwrite", "--no-progress"]
    rows = {
        "render local": [*mrviz, "render", inp["soup"], *common],
        "render inline": [*mrviz, "render", inp["soup"], *common, "--engine", "inline"],
        "volume-render local": [*mrviz, "volume-render", inp["nii"], *common],
    }
    if not args.no_spark:
        rows["render spark (2nd)"] = [*mrviz, "render", inp["soup"], *common, "--engine",
                                      "spark", "--workers", "2"]
    print(f"# fixed cost, best of {args.repeat} after a warm-up; load {uptime()}")
    print("| command | with server | job (report) | without server | job (report) | "
          "target | server / target |")
    print("|---|---|---|---|---|---|---|")
    for name, cmd in rows.items():
        got = {m: best(cmd, env, d, args.repeat) for m, env in modes.items()}
        (ws, js), (wn, jn) = got["server"], got["no server"]
        t = TARGETS[name]
        print(f"| {name} | {ws:.2f} s | {js or 0:.2f} s | {wn:.2f} s | {jn or 0:.2f} s | "
              f"≤ {t} s | {ws / t:.2f}× |", flush=True)
    for engine in ("local", "inline"):
        r = subprocess.run([sys.executable, "-c", SECOND_CALL, inp["soup"],
                            os.path.join(d, "nb.png"), engine, str(args.repeat)],
                           env=modes["no server"], capture_output=True, text=True, check=True)
        s = float(r.stdout.split()[-1])
        t = TARGETS["2nd call in one process"]
        print(f"| 2nd mrviz.render call in one process, {engine} | {s:.3f} s | | | | ≤ {t} s | "
              f"{s / t:.2f}× |", flush=True)
    subprocess.run([*mrviz, "server", "stop"], env=modes["server"], capture_output=True)
    if not args.no_peers:
        print("\n| peer | wall |\n|---|---|")
        for name, code in (("python -c 'import vtk'", "import vtk"),
                           ("python -c 'import datashader'", "import datashader")):
            w = min(shell([sys.executable, "-c", code], base, d)[0] for _ in range(args.repeat))
            print(f"| {name} | {w:.2f} s |", flush=True)
        w = min(shell([sys.executable, "-c", DATASHADER, inp["soup"], os.path.join(d, "ds.png")],
                      base, d)[0] for _ in range(max(1, args.repeat // 2)))
        print(f"| datashader's whole script, same soup at 64x64 | {w:.2f} s |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
