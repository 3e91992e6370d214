"""Record which kernels each kind of job compiles, for the local engine's
precompile on a cold cache (``src/mrviz/engines/kernel_signatures.pkl``).

Each job kind runs a few small jobs on the inline engine in a fresh process
with an empty numba cache, and numba's compile events give the kernels called
from Python (the roots; what they call is compiled with them) and their
argument types, in the order of the run. Run it again when a kernel's
signature changes (``tests/test_warm_start.py`` says when a recorded kind no
longer matches its job):

    python tools/record_kernels.py [--only render-opaque-tiles-png ...]
"""

from __future__ import annotations

import argparse
import os
import pickle
import subprocess
import sys
import tempfile
import textwrap

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SRC = os.path.join(ROOT, "src")
OUT = os.path.join(SRC, "mrviz", "engines", "kernel_signatures.pkl")

#: Job kind (``Job.kernels``) -> small jobs that compile what it compiles. In
#: each, ``D`` is a scratch directory, ``BUNNY`` the packaged bunny's triangles
#: and ``SOUP`` the same triangles as a soup file.
KINDS = {
    "render-opaque-tiles-png": [
        "mrviz.render(BUNNY, D + '/a.png', size=(256, 192), engine='inline')",
        "mrviz.render(SOUP, D + '/b.png', size=(256, 192), engine='inline')",
    ],
    "render-opaque-tiles-dzi": [
        "mrviz.render(SOUP, D + '/c.dzi', size=(600, 400), engine='inline')",
    ],
    "render-glass-tiles-png": [
        "mrviz.render(SOUP, D + '/g.png', size=(256, 192), effect='glass', engine='inline')",
    ],
}

RECORD = textwrap.dedent("""
    import os, pickle, sys
    import numpy as np
    from numba.core import event
    import mrviz
    from mrviz.data import packaged_bunny
    from mrviz.io.soup import write_soup

    D = sys.argv[1]
    v, f = packaged_bunny()
    BUNNY = np.ascontiguousarray(v[f], np.float32)
    SOUP = D + "/bunny.soup"
    write_soup(SOUP, BUNNY)
    depth, roots = [0], []

    class Roots(event.Listener):
        def on_start(self, ev):
            d = ev.data["dispatcher"]
            if depth[0] == 0 and d.py_func.__module__.startswith("mrviz."):
                roots.append((d.py_func.__module__, d.py_func.__name__,
                              tuple(ev.data["args"])))
            depth[0] += 1

        def on_end(self, ev):
            depth[0] -= 1

    event.register("numba:compile", Roots())
    for line in sys.argv[3:]:
        exec(line)
    with open(sys.argv[2], "wb") as out:
        pickle.dump(roots, out)
""")


def record(snippets: list[str]) -> list[tuple[str, str, tuple]]:
    with tempfile.TemporaryDirectory() as d:
        env = dict(os.environ, PYTHONPATH=SRC, NUMBA_CACHE_DIR=os.path.join(d, "cache"),
                   MRVIZ_SERVER="0")
        out = os.path.join(d, "roots.pkl")
        subprocess.run([sys.executable, "-c", RECORD, d, out, *snippets], env=env, check=True)
        with open(out, "rb") as f:
            return pickle.load(f)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", nargs="*", default=None)
    args = ap.parse_args(argv)
    import numba

    data = {"numba": numba.__version__, "profiles": {}}
    if os.path.exists(OUT):
        with open(OUT, "rb") as f:
            old = pickle.load(f)
        if old.get("numba") == numba.__version__:
            data = old
    for kind, snippets in KINDS.items():
        if args.only and kind not in args.only:
            continue
        roots, seen = [], set()
        for r in record(snippets):
            if r not in seen:
                seen.add(r)
                roots.append(r)
        data["profiles"][kind] = roots
        print(f"{kind}: {len(roots)} kernels: " + ", ".join(f"{m.rsplit('.', 1)[-1]}.{n}"
                                                             for m, n, _ in roots))
    with open(OUT + ".tmp", "wb") as f:
        pickle.dump(data, f, protocol=4)
    os.replace(OUT + ".tmp", OUT)
    return 0


if __name__ == "__main__":
    sys.exit(main())
