"""First-run time of each command: the whole command with numba's cache of
mrviz's kernels cleared (as after an install or an upgrade), then the same
command again (cache warm), and whether the "compiling kernels" notice was
printed each time; with the warm server (a new one for each command's first
run, so its start is in the figure) and without it (``MRVIZ_SERVER=0``).

The run works on a copy of ``src/`` in ``--workdir`` so the checkout's own
cache is left alone; inputs are the shared data (``$MRVIZ_DATA``).

Targets (issue 18): the first ``mrviz demo`` ≤ 8 s, every other command's
first run ≤ 15 s.

Usage::

    python benchmarks/bench_first_run.py [--only demo render ...] [--modes server no-server]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time

from _common import DATA, uptime

HERE = os.path.dirname(os.path.abspath(__file__))
SRC = os.path.join(HERE, "..", "src")
NOTICE = "compiling kernels"


def commands(out: str) -> dict[str, list[str]]:
    bunny = os.path.join(DATA, "bunny.obj")
    head = os.path.join(DATA, "t1_head_256.nii.gz")
    reactor = os.path.join(DATA, "reactor_tets.vtu")
    common = ["--no-progress", "--overwrite"]
    return {
        "demo": ["demo", "-o", f"{out}/demo.png", *common],
        "render png 1024x768": ["render", bunny, "-o", f"{out}/r.png", "--size", "1024x768",
                                *common],
        "render dzi 2048^2": ["render", bunny, "-o", f"{out}/r.dzi", "--size", "2048x2048",
                              *common],
        "render glass": ["render", bunny, "-o", f"{out}/g.png", "--effect", "glass", *common],
        "convert": ["convert", bunny, "-o", f"{out}/b.soup", "--overwrite"],
        "isosurface 2 levels, PLY": ["isosurface", head, "--levels", "60", "100", "-o",
                                     f"{out}/iso", *common],
        "isosurface --render": ["isosurface", head, "--levels", "100", "--render",
                                f"{out}/iso.png", *common],
        "simplify --grid 64": ["simplify", bunny, "-o", f"{out}/s.ply", "--grid", "64",
                               *common],
        "volume-render tets": ["volume-render", reactor, "--scalar", "Temp", "-o",
                               f"{out}/vr.png", *common],
        "volume-render volume": ["volume-render", head, "-o", f"{out}/vh.png", *common],
        "baseline 64M": ["baseline", "--size", "64M", "-o", f"{out}/base", *common],
    }


def clear_cache(src: str) -> int:
    n = 0
    for root, _, files in os.walk(src):
        for f in files:
            if f.endswith((".nbi", ".nbc")):
                os.remove(os.path.join(root, f))
                n += 1
    return n


def run(src: str, argv: list[str], env: dict) -> tuple[float, bool]:
    env = dict(env, PYTHONPATH=src)
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "mrviz.cli", *argv], env=env,
                       capture_output=True, text=True)
    wall = time.perf_counter() - t
    if r.returncode != 0:
        raise RuntimeError(f"{argv}: exit {r.returncode}: {r.stderr.strip()[-400:]}")
    return wall, NOTICE in r.stderr


def stop_server(src: str, env: dict) -> None:
    subprocess.run([sys.executable, "-m", "mrviz.cli", "server", "stop"],
                   env=dict(env, PYTHONPATH=src), capture_output=True)


TARGETS = {"demo": 8.0}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", nargs="*", default=None, help="run only these (name prefixes)")
    ap.add_argument("--modes", nargs="*", default=["server", "no-server"],
                    choices=["server", "no-server"])
    ap.add_argument("--workdir", default=os.path.join(tempfile.gettempdir(), "mrviz-first-run"))
    args = ap.parse_args(argv)
    src = os.path.join(args.workdir, "src")
    out = os.path.join(args.workdir, "out")
    shutil.rmtree(args.workdir, ignore_errors=True)
    shutil.copytree(SRC, src, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    os.makedirs(out)
    srv = os.path.join(args.workdir, "server")
    os.mkdir(srv, 0o700)
    envs = {"server": dict(os.environ, MRVIZ_SERVER="1", MRVIZ_SERVER_DIR=srv),
            "no-server": dict(os.environ, MRVIZ_SERVER="0")}
    print(f"# first run after clearing numba's cache; load {uptime()}")
    print("| command | mode | first run | notice | second run | notice | target | first / target |")
    print("|---|---|---|---|---|---|---|---|", flush=True)
    for name, cmd in commands(out).items():
        if args.only and not any(name.startswith(o) for o in args.only):
            continue
        for mode in args.modes:
            env = envs[mode]
            stop_server(src, envs["server"])
            clear_cache(src)
            cold, said = run(src, cmd, env)
            warm, said2 = run(src, cmd, env)
            target = TARGETS.get(name, 15.0)
            print(f"| {name} | {mode} | {cold:.1f} s | {'yes' if said else 'no'} | "
                  f"{warm:.2f} s | {'yes' if said2 else 'no'} | ≤ {target:g} s | "
                  f"{cold / target:.2f}× |", flush=True)
    stop_server(src, envs["server"])
    shutil.rmtree(args.workdir, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
