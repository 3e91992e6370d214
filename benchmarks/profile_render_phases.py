"""Where an opaque render spends its time: the job report's map, reduce and
publish phases for one render on the local engine (no peer; a diagnostic to
read beside ``bench_render.py``).

Usage::

    python benchmarks/profile_render_phases.py SOUP --size 8192 [--workers 1]
        [--shuffle tiles|fragments] [--effect opaque|glass|colormap-glass]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile

KEEP = ("tasks", "wall", "task_wall", "cpu", "fetch_time", "sort_time", "reduce_time",
        "disk_read", "disk_written", "records_out", "bytes_out")


def main(argv: list[str] | None = None) -> int:
    from mrviz.api import render

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("soup")
    ap.add_argument("--size", type=int, default=8192)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--shuffle", default="tiles", choices=["tiles", "fragments"])
    ap.add_argument("--effect", default="opaque")
    args = ap.parse_args(argv)
    ext = ".png" if args.size <= 8192 else ".dzi"
    out = os.path.join(tempfile.mkdtemp(prefix="mrviz-profile-"), f"render{ext}")
    r = render(args.soup, out, size=(args.size, args.size), azimuth=30, elevation=20,
               engine="local", workers=args.workers, shuffle=args.shuffle, effect=args.effect)
    st = r.report["steps"][0]
    print(f"job wall {r.report['wall']:.2f} s, {st['maps']} maps, {st['reducers']} reducers")
    for ph in ("map", "reduce"):
        print(f"  {ph:6s} " + ", ".join(f"{k} {st[ph].get(k)}" for k in KEEP))
    c = r.counters
    print(f"  publish {c.get('publish_time', 0):.2f} s; fragments generated "
          f"{c['fragments_generated']:,}, shuffled {c['fragments_shuffled']:,} "
          f"({args.shuffle}); shuffle bytes {st['map'].get('bytes_out', 0):,} = "
          f"{st['map'].get('bytes_out', 0) / args.size ** 2:.2f} per pixel")
    return 0


if __name__ == "__main__":
    sys.exit(main())
