"""Time from ``mrviz view OUT.dzi`` to the first full-resolution tile on screen,
against the same page served by Python's own static file server (the peer:
``python -m http.server`` in the DZI's folder, opening the ``index.html`` that
mrviz writes beside every DZI).

The browser is headless Debian Chromium driven by Playwright, started before
the clock (a user's browser is usually open). Each run: start the server
process, read its URL, load the page, and as soon as OpenSeadragon has opened
the pyramid zoom to full resolution (1 image pixel = 1 screen pixel) at the
image centre; the times are those of the first response for a tile of the
deepest level, and of the full-resolution view fully drawn.

Usage::

    python benchmarks/bench_viewer.py OUT.dzi [--runs 3]

Make a 1 GP pyramid with ``benchmarks/bench_gigapixel.py --triangles 10000000``.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import time

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
HERE = os.path.dirname(os.path.abspath(__file__))
SRC = os.path.join(HERE, "..", "src")

ZOOM_IN = """() => new Promise(done => {
    const go = () => {
        const v = mrvizViewer, item = v.world.getItemAt(0), c = v.drawer.canvas;
        const d = item.source.dimensions;
        const r = v.viewport.imageToViewportRectangle(d.x / 2 - c.width / 2,
                                                      d.y / 2 - c.height / 2,
                                                      c.width, c.height);
        v.viewport.fitBounds(r, true);
        const wait = () => item.getFullyLoaded() && v.imageLoader.jobsInProgress === 0
            ? done(performance.now()) : setTimeout(wait, 20);
        setTimeout(wait, 50);
    };
    if (window.mrvizViewer && mrvizViewer.world.getItemCount()) go();
    else { const t = setInterval(() => {
        if (window.mrvizViewer && mrvizViewer.world.getItemCount()) { clearInterval(t); go(); }
    }, 10); }
})"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def one_run(browser, cmd: list[str], url_of, deepest: int, shot: str | None = None) -> dict:
    """Start ``cmd``, open the viewer, zoom to full resolution; times in seconds."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([SRC, os.environ.get("PYTHONPATH", "")]))
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env)
    try:
        url = url_of(proc)
        t_url = time.perf_counter()
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        first: list[float] = []
        deep: list[str] = []
        marker = f"_files/{deepest}/"

        def on_response(r):
            if marker in r.url:
                deep.append(r.url)
                if not first:
                    first.append(time.perf_counter())

        page.on("response", on_response)
        page.goto(url)
        page.evaluate(ZOOM_IN)
        t_full = time.perf_counter()
        if shot:
            page.screenshot(path=shot)
        page.close()
        return {"url": t_url - t0, "first_tile": first[0] - t0 if first else float("nan"),
                "full_view": t_full - t0, "tiles": len(deep)}
    finally:
        proc.terminate()
        proc.wait(10)


def _mrviz_url(proc) -> str:
    line = proc.stdout.readline()
    if " at http://" not in line:
        raise RuntimeError(f"mrviz view said: {line!r}")
    return line.split(" at ", 1)[1].split()[0]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dzi")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--screenshot", default=None, help="save the full-resolution view here")
    args = ap.parse_args(argv)
    from playwright.sync_api import sync_playwright

    from mrviz.io.image import max_level, read_dzi_descriptor

    d = read_dzi_descriptor(args.dzi)
    deepest = max_level(d["width"], d["height"])
    folder = os.path.dirname(os.path.abspath(args.dzi))
    print(f"{args.dzi}: {d['width']} x {d['height']} ({d['width'] * d['height'] / 1e9:.2f} GP), "
          f"tile {d['tile']}, deepest level {deepest}")
    if not os.path.isfile(os.path.join(folder, "index.html")):
        from mrviz.viewer.page import write_index

        write_index(args.dzi)  # a pyramid written before the viewer existed
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        print(f"browser: Chromium {browser.version} (headless), Playwright "
              f"{_version('playwright')}")
        rows = {"mrviz view": [], "python -m http.server + index.html": []}
        for run in range(args.runs):
            rows["mrviz view"].append(one_run(
                browser, [sys.executable, "-m", "mrviz.cli", "view", args.dzi, "--no-browser"],
                _mrviz_url, deepest, args.screenshot if run == 0 else None))
            port = _free_port()

            def static_url(proc, port=port):
                # http.server prints nothing before it listens: poll the port
                for _ in range(500):
                    with socket.socket() as s:
                        if s.connect_ex(("127.0.0.1", port)) == 0:
                            return f"http://127.0.0.1:{port}/index.html"
                    time.sleep(0.01)
                raise RuntimeError("http.server did not start")

            rows["python -m http.server + index.html"].append(one_run(
                browser, [sys.executable, "-m", "http.server", str(port), "--bind", "127.0.0.1",
                          "--directory", folder], static_url, deepest))
        browser.close()
    print(f"{'server':38s} {'URL':>7s} {'1st full-res tile':>18s} {'full view drawn':>16s}"
          "   (seconds from the server's start; best of runs)")
    best = {}
    for name, runs in rows.items():
        b = {k: min(r[k] for r in runs) for k in ("url", "first_tile", "full_view")}
        best[name] = b
        print(f"{name:38s} {b['url']:7.2f} {b['first_tile']:18.2f} {b['full_view']:16.2f}"
              f"   ({runs[0]['tiles']} full-resolution tiles fetched)")
    a, b = best["mrviz view"], best["python -m http.server + index.html"]
    print(f"ratio mrviz view / http.server: first tile {a['first_tile'] / b['first_tile']:.2f}, "
          f"full view {a['full_view'] / b['full_view']:.2f}")
    return 0


def _version(dist: str) -> str:
    from importlib.metadata import version

    return version(dist)


if __name__ == "__main__":
    sys.path.insert(0, SRC)
    sys.exit(main())
