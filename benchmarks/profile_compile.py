"""Where a cold start's compile time goes: numba's compile events around `mrviz demo`.

Runs ``mrviz demo --engine inline`` (the demo's render job in one process, so
every kernel compiles where it can be seen) in a fresh process whose numba
cache is an empty temporary directory (``NUMBA_CACHE_DIR``: the checkout's own
cache is neither read nor cleared), with
``numba.core.event.install_recorder("numba:compile")`` around it, and prints
the demo's wall, the total compile time, and per function its compile time
including what it calls and its own (without the nested compiles of other
functions), largest first.

Usage::

    python benchmarks/profile_compile.py [--top 25] [--size 960x720]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

_CHILD = r"""
import json, os, sys, time
t0 = time.perf_counter()
from numba.core import event as ev
from mrviz.cli import main
out = sys.argv[1]
with ev.install_recorder("numba:compile") as rec:
    t1 = time.perf_counter()
    code = main(["demo", "--engine", "inline", "--size", sys.argv[2], "-o", out])
    t2 = time.perf_counter()
assert code == 0, code
stack, rows = [], []
for ts, e in rec.buffer:
    name = e.data["dispatcher"].py_func.__module__ + "." + e.data["dispatcher"].py_func.__qualname__
    if e.is_start:
        stack.append([name, ts, 0.0])
    else:
        n, start, child = stack.pop()
        total = ts - start
        rows.append((n, total, total - child))
        if stack:
            stack[-1][2] += total
roots = sum(s for n, t, s in rows)
print(json.dumps({"import": t1 - t0, "demo": t2 - t1, "compile": roots, "rows": rows}))
"""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--size", default="960x720")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="mrviz-compile-") as d:
        env = dict(os.environ, NUMBA_CACHE_DIR=os.path.join(d, "cache"), MRVIZ_SERVER="0")
        p = subprocess.run([sys.executable, "-c", _CHILD, os.path.join(d, "demo.png"), args.size],
                           env=env, capture_output=True, text=True)
        if p.returncode != 0:
            sys.stderr.write(p.stdout + p.stderr)
            return 1
        r = json.loads(p.stdout.strip().splitlines()[-1])
    rows = r["rows"]
    agg: dict[str, list[float]] = {}
    for name, total, own in rows:
        a = agg.setdefault(name, [0.0, 0.0, 0])
        a[0] += total
        a[1] += own
        a[2] += 1
    print(f"mrviz demo --engine inline --size {args.size}, empty numba cache: "
          f"imports {r['import']:.2f} s, demo {r['demo']:.2f} s, of which compiling "
          f"{r['compile']:.2f} s over {len(agg)} functions ({len(rows)} compiles)")
    print(f"  {'function':60s} {'with callees':>12s} {'own':>8s} {'n':>3s}")
    for name, (total, own, n) in sorted(agg.items(), key=lambda kv: -kv[1][0])[:args.top]:
        print(f"  {name[-60:]:60s} {total:11.2f}s {own:7.2f}s {n:3d}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
