"""The Deep Zoom viewer, checked by its real client: OpenSeadragon in headless
Chromium (Debian's ``chromium``, driven by Playwright), against the pixels of a
direct PNG render of the same view.

The pyramid's layout (``.dzi`` XML, ``_files/LEVEL/COL_ROW.png``, tile size,
overlap) is judged by OpenSeadragon loading it: a wrong level numbering, tile
size or grid gives 404s or wrong pixels here. Screenshots are saved in the
test's temporary folder (``viewer-*.png``).
"""

from __future__ import annotations

import base64
import http.client
import io
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from functools import partial
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest
from conftest import unavailable
from PIL import Image

from mrviz.cli import main as cli
from mrviz.io.image import read_png

CHROMIUM = "/usr/bin/chromium"
# as root on a machine with no network but the package registries (see .ci/run)
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]
W, H, TILE = 1536, 1024, 256          # 6 x 4 tiles at the full-resolution level 11
VIEWPORT = {"width": 1000, "height": 640}
SRC = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "src")


@pytest.fixture(scope="module")
def rendered(tmp_path_factory, data_dir):
    """The bunny rendered by ``mrviz render`` to a DZI (with its report and
    ``index.html``) and, directly, to a PNG of the same view."""
    out = tmp_path_factory.mktemp("viewer")
    common = [os.path.join(data_dir, "bunny.obj"), "--size", f"{W}x{H}", "--up", "z",
              "--azimuth", "215", "--elevation", "12", "--zoom", "1.3", "--tile", str(TILE),
              "--background", "250,250,247", "--engine", "inline", "--no-progress"]
    assert cli(["render", *common, "-o", str(out / "bunny.dzi")]) == 0
    assert cli(["render", *common, "-o", str(out / "direct.png")]) == 0
    return out


@pytest.fixture(scope="module")
def browser():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        unavailable("playwright is not installed (pip install playwright)")
    if not os.path.exists(CHROMIUM):
        unavailable(f"{CHROMIUM} is absent (apt-get install chromium)")
    with sync_playwright() as p:
        # Playwright gives each launch a fresh, empty user-data-dir
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


class Watched:
    """A page whose every response, console error and page error is recorded."""

    def __init__(self, browser):
        self.page = browser.new_page(viewport=VIEWPORT, device_scale_factor=1)
        self.responses: list[tuple[int, str]] = []
        self.errors: list[str] = []
        self.page.on("response", lambda r: self.responses.append((r.status, r.url)))
        self.page.on("requestfailed", lambda r: self.errors.append(f"failed: {r.url}"))
        self.page.on("pageerror", lambda e: self.errors.append(f"page error: {e}"))
        self.page.on("console", lambda m: m.type == "error" and self.errors.append(m.text))

    def open(self, url: str) -> None:
        self.page.goto(url)
        self.page.wait_for_function("window.mrvizViewer && mrvizViewer.world.getItemCount() > 0",
                                    timeout=20000)
        self.settle()

    def settle(self) -> None:
        """Wait until every tile of the current view is drawn."""
        self.page.evaluate("""() => new Promise(done => {
            const v = mrvizViewer, item = v.world.getItemAt(0);
            let updates = 0, calm = 0;
            const count = () => { updates += 1; };
            v.addHandler("update-viewport", count);
            const tick = () => {
                const idle = updates > 1 && item.getFullyLoaded() && !v.world.needsDraw()
                    && v.imageLoader.jobsInProgress === 0;
                calm = idle ? calm + 1 : 0;
                if (calm >= 4) { v.removeHandler("update-viewport", count); done(); }
                else { v.forceRedraw(); setTimeout(tick, 50); }
            };
            v.forceRedraw();
            setTimeout(tick, 50);
        })""")

    def show_region(self, x: float, y: float, scale: float) -> tuple[int, int]:
        """Put image pixel (x, y) at the canvas's top-left corner, ``scale``
        image pixels per screen pixel; returns the canvas size (w, h)."""
        cw, ch = self.page.evaluate("""([x, y, s]) => {
            const v = mrvizViewer, c = v.drawer.canvas;
            const r = v.viewport.imageToViewportRectangle(x, y, c.width * s, c.height * s);
            v.viewport.fitBounds(r, true);
            return [c.width, c.height];
        }""", [x, y, scale])
        self.settle()
        return cw, ch

    def canvas(self) -> np.ndarray:
        """What OpenSeadragon drew, as RGBA uint8 (h, w, 4)."""
        url = self.page.evaluate("() => mrvizViewer.drawer.canvas.toDataURL('image/png')")
        data = base64.b64decode(url.split(",", 1)[1])
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGBA"))

    def tiles(self, level: int) -> set[tuple[int, int]]:
        """(col, row) of every tile of ``level`` the client fetched."""
        out = set()
        for _, url in self.responses:
            parts = url.split("/")
            if len(parts) > 2 and parts[-3].endswith("_files") and parts[-2] == str(level):
                col, row = parts[-1].split(".")[0].split("_")
                out.add((int(col), int(row)))
        return out

    def check_clean(self) -> None:
        bad = [(s, u) for s, u in self.responses if s != 200]
        assert not bad, f"unanswered requests: {bad}"
        assert not self.errors, f"browser errors: {self.errors}"


def _diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(a[..., :3].astype(np.int16) - b[..., :3].astype(np.int16))


def test_viewer_at_full_zoom_and_zoomed_out_matches_the_direct_png(rendered, browser):
    from mrviz.viewer.server import start

    direct = read_png(str(rendered / "direct.png"))
    server = start(str(rendered / "bunny.dzi"))
    w = Watched(browser)
    try:
        w.open(server.url)
        facts = w.page.inner_text("#facts")
        assert "84,818" in facts  # the bunny's triangles (shared/data README), from the report
        assert f"{W} \u00d7 {H}" in facts and "inline" in facts and "bunny.obj" in facts
        assert w.page.locator(".navigator").count() == 1
        w.page.screenshot(path=str(rendered / "viewer-home.png"))

        # deepest level (11), over a region that crosses tile borders: 1 image px = 1 screen px
        x0, y0 = 500, 300
        cw, ch = w.show_region(x0, y0, 1.0)
        assert x0 + cw <= W and y0 + ch <= H
        shot = w.canvas()
        w.page.screenshot(path=str(rendered / "viewer-full-zoom.png"))
        Image.fromarray(shot).save(rendered / "viewer-full-zoom-canvas.png")
        d = _diff(shot, direct[y0:y0 + ch, x0:x0 + cw])
        assert d.mean() < 0.5 and np.percentile(d, 99.9) <= 8, (d.mean(), d.max())
        need = {(c, r) for c in range(x0 // TILE, (x0 + cw - 1) // TILE + 1)
                for r in range(y0 // TILE, (y0 + ch - 1) // TILE + 1)}
        assert need <= w.tiles(11), (sorted(need), sorted(w.tiles(11)))

        # zoomed out to a quarter: level 9 drawn 1:1 is the direct PNG box-averaged 4 x 4
        cw, ch = w.show_region(0, 0, 4.0)
        shot = w.canvas()[:H // 4, :W // 4]
        w.page.screenshot(path=str(rendered / "viewer-quarter.png"))
        box = direct.reshape(H // 4, 4, W // 4, 4, 4).mean(axis=(1, 3))
        d = np.abs(shot[..., :3] - box[..., :3])
        assert d.mean() < 1.5 and np.percentile(d, 99) < 12, (d.mean(), d.max())
        assert w.tiles(9) and w.tiles(0) | w.tiles(1) | w.tiles(8)  # coarse levels were used
        w.check_clean()
    finally:
        w.page.close()
        server.shutdown()
        server.server_close()


def test_index_html_opens_from_a_plain_static_server_and_png_in_the_viewer(rendered, browser):
    """The ``index.html`` beside the DZI, served by Python's own static file
    server (no mrviz code answers), and a PNG through ``mrviz view``'s server."""
    from mrviz.viewer.server import start

    assert (rendered / "index.html").is_file()
    assert (rendered / "openseadragon" / "LICENSE.txt").is_file()
    class Quiet(SimpleHTTPRequestHandler):
        def log_message(self, *args):
            pass

    handler = partial(Quiet, directory=str(rendered))
    static = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=static.serve_forever, daemon=True).start()
    w = Watched(browser)
    try:
        w.open(f"http://127.0.0.1:{static.server_address[1]}/index.html")
        assert w.page.inner_text("#name") == "bunny.dzi"
        assert "84,818" in w.page.inner_text("#facts")
        assert any(w.tiles(level) for level in range(12))
        w.check_clean()
    finally:
        w.page.close()
        static.shutdown()
        static.server_close()

    server = start(str(rendered / "direct.png"))
    w = Watched(browser)
    try:
        w.open(server.url)
        assert w.page.inner_text("#name") == "direct.png"
        cw, ch = w.show_region(200, 100, 1.0)
        d = _diff(w.canvas(), read_png(str(rendered / "direct.png"))[100:100 + ch, 200:200 + cw])
        assert d.mean() < 0.5, d.mean()
        w.check_clean()
    finally:
        w.page.close()
        server.shutdown()
        server.server_close()


def _get(port: int, path: str, host: str | None = None) -> tuple[int, bytes]:
    """A raw request: ``http.client`` sends the path as written (no '..' folding)."""
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        c.putrequest("GET", path, skip_host=True)
        c.putheader("Host", host or f"127.0.0.1:{port}")
        c.endheaders()
        r = c.getresponse()
        return r.status, r.read()
    finally:
        c.close()


def test_server_serves_only_the_output_and_only_on_loopback(rendered, tmp_path):
    from mrviz.viewer.server import start

    folder = tmp_path / "out"
    shutil.copytree(rendered, folder)
    (tmp_path / "secret.txt").write_text("secret")
    (folder / "notes.txt").write_text("not part of the output")
    os.symlink(tmp_path / "secret.txt", folder / "bunny_files" / "link.png")
    server = start(str(folder / "bunny.dzi"))
    port = server.server_address[1]
    try:
        assert server.socket.getsockname()[0] == "127.0.0.1"
        status, body = _get(port, "/bunny.dzi")
        assert status == 200 and b'TileSize="256"' in body
        assert _get(port, "/bunny_files/11/0_0.png")[0] == 200
        assert _get(port, "/bunny.dzi.report.json")[0] == 200
        assert _get(port, "/openseadragon/openseadragon.min.js")[0] == 200
        for path, want in [("/../secret.txt", 403), ("/%2e%2e/secret.txt", 403),
                           ("/bunny_files/../../secret.txt", 403),
                           ("/bunny_files/%2E%2E/%2E%2E/secret.txt", 403),
                           ("/bunny_files/link.png", 403), (str(tmp_path / "secret.txt"), 404),
                           ("//etc/passwd", 404), ("/etc/passwd", 404), ("/notes.txt", 404),
                           ("/bunny_files/", 404), ("/openseadragon/../page.py", 403)]:
            status, body = _get(port, path)
            assert status == want, (path, status)
            assert b"secret" not in body
        assert _get(port, "/", host="evil.example:80")[0] == 403  # DNS rebinding
    finally:
        server.shutdown()
        server.server_close()


def _env() -> dict:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([SRC, os.environ.get("PYTHONPATH", "")]))
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    return env


def _serving(proc: subprocess.Popen, deadline: float) -> str:
    """The URL the command prints, read within ``deadline`` seconds."""
    got: list[str] = []
    reader = threading.Thread(target=lambda: got.append(proc.stdout.readline()), daemon=True)
    reader.start()
    reader.join(deadline)
    assert got and " at http://127.0.0.1:" in got[0], got
    return got[0].split(" at ", 1)[1].split()[0]


def test_mrviz_view_prints_the_url_and_stops_on_ctrl_c(rendered):
    proc = subprocess.Popen([sys.executable, "-m", "mrviz.cli", "view", str(rendered),
                             "--no-browser"], stdout=subprocess.PIPE, text=True, env=_env())
    try:
        url = _serving(proc, 30)
        port = int(url.rsplit(":", 1)[1].strip("/"))
        status, body = _get(port, "/")
        assert status == 200 and b"openseadragon/openseadragon.min.js" in body
        assert b"bunny.dzi" in body and b"direct.png" in body  # the folder's images
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=20)
        assert proc.returncode == 0 and "viewer stopped" in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_render_view_option_serves_the_new_output(tmp_path, data_dir):
    out = tmp_path / "v.png"
    proc = subprocess.Popen(
        [sys.executable, "-m", "mrviz.cli", "render", os.path.join(data_dir, "bunny.obj"),
         "-o", str(out), "--size", "96x64", "--engine", "inline", "--no-progress", "--view"],
        stdout=subprocess.PIPE, text=True, env=_env())
    try:
        deadline = time.monotonic() + 120
        line = ""
        while " at http://" not in line and time.monotonic() < deadline:
            line = proc.stdout.readline()
            assert line, "render --view ended without serving"
        port = int(line.split(" at ", 1)[1].split()[0].rsplit(":", 1)[1].strip("/"))
        status, body = _get(port, "/v.png")
        assert status == 200 and body == out.read_bytes()
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=20)
        assert proc.returncode == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_show_displays_png_inline_and_dzi_in_an_iframe(rendered):
    try:
        import IPython  # noqa: F401  (the notebook extra; .ci/run installs it)
    except ImportError:
        unavailable("IPython is not installed (pip install 'mrviz[notebook]')")
    code = ("import sys, mrviz, mrviz.viewer.notebook; "
            "print('IPython' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], env=_env(), capture_output=True,
                          text=True, check=True).stdout.strip() == "False"
    import mrviz

    img = mrviz.show(str(rendered / "direct.png"))
    assert img.data == (rendered / "direct.png").read_bytes()
    frame = mrviz.show(str(rendered / "bunny.dzi"))
    port = int(frame.src.rsplit(":", 1)[1].strip("/"))
    status, body = _get(port, "/")
    assert status == 200 and b"bunny.dzi" in body
    assert mrviz.show(str(rendered / "bunny.dzi")).src == frame.src  # one server per output


def test_index_html_leaves_a_page_that_is_not_mrviz_s(tmp_path):
    from mrviz.io.image import write_dzi

    img = np.zeros((40, 60, 4), np.uint8)
    write_dzi(str(tmp_path / "a.dzi"), img, tile=16)
    assert "a.dzi" in (tmp_path / "index.html").read_text()
    write_dzi(str(tmp_path / "b.dzi"), img, tile=16)  # ours: rewritten, b first, a listed
    page = (tmp_path / "index.html").read_text()
    assert page.index('"b.dzi"') < page.index('"a.dzi"')
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "index.html").write_text("<p>my own page</p>")
    write_dzi(str(mine / "c.dzi"), img, tile=16)
    assert (mine / "index.html").read_text() == "<p>my own page</p>"
    assert not (mine / "openseadragon").exists()
