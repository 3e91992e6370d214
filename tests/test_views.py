"""Many views in one job (``mrviz render --orbit/--elevations/--views``):
every image of the Cinema database is the single render of its view, byte for
byte; the input is read once; ``data.csv`` obeys Spec D (checked by a reader
of the spec's rules written here, and by pycinema, an existing Cinema
reader); the movie's frames are the views; bad input is one line and exit 2
with nothing left behind."""

from __future__ import annotations

import os

import numpy as np
import pytest
from conftest import unavailable

import mrviz
from mrviz.cli import main
from mrviz.io.image import read_png
from mrviz.io.meshes import read_mesh
from mrviz.io.soup import write_soup

SIZE = (64, 48)


@pytest.fixture(scope="module")
def soup(tmp_path_factory, data_dir) -> str:
    m = read_mesh(os.path.join(data_dir, "bunny.obj"))
    path = str(tmp_path_factory.mktemp("views") / "bunny.soup")
    write_soup(path, m.vertices[m.faces].astype(np.float32))
    return path


@pytest.fixture(scope="module")
def singles(soup, tmp_path_factory) -> dict:
    """The single render of each view of a 3-azimuth, 2-elevation orbit (inline engine)."""
    out = tmp_path_factory.mktemp("singles")
    imgs = {}
    for theta in (10.0, 40.0):
        for phi in (0.0, 120.0, 240.0):
            path = str(out / f"{phi}_{theta}.png")
            mrviz.render(soup, path, size=SIZE, azimuth=phi, elevation=theta, engine="inline",
                         background="30,30,30")
            with open(path, "rb") as f:
                imgs[(phi, theta)] = f.read()
    return imgs


# --------------------------------------------------------------------------- Spec D, read here


def read_spec_d(cdb: str) -> tuple[list[str], list[list[str]]]:
    """Read ``cdb/data.csv`` by the rules of Cinema Spec D and RFC 4180
    (written from the specifications, not from mrviz's writer): UTF-8, records
    ended by CRLF, fields quoted with '"' when they hold a comma, quote or line
    end, a header of unique names, ``FILE`` last, every record as long as the
    header, every file under the database."""
    assert cdb.endswith(".cdb") and os.path.isdir(cdb)
    raw = open(os.path.join(cdb, "data.csv"), "rb").read()
    text = raw.decode("utf-8")  # raises if not UTF-8
    assert not text.startswith("\ufeff")
    records, field, rec, i, quoted = [], "", [], 0, False
    while i < len(text):
        ch = text[i]
        if quoted:
            if ch == '"' and text[i + 1:i + 2] == '"':
                field += '"'
                i += 2
                continue
            if ch == '"':
                quoted = False
            else:
                field += ch
        elif ch == '"' and field == "":
            quoted = True
        elif ch == ",":
            rec.append(field)
            field = ""
        elif ch == "\r":
            assert text[i + 1:i + 2] == "\n", "a record must end in CRLF"
            rec.append(field)
            records.append(rec)
            rec, field = [], ""
            i += 1
        else:
            assert ch not in '\n"', f"bare {ch!r} at byte {i}"
            field += ch
        i += 1
    assert field == "" and rec == [], "the last record must end in CRLF"
    header, rows = records[0], records[1:]
    assert len(set(header)) == len(header), header
    assert header[-1] == "FILE" and "FILE" not in header[:-1]
    for r in rows:
        assert len(r) == len(header)
        assert os.path.isfile(os.path.join(cdb, r[-1])), r[-1]
        assert not os.path.isabs(r[-1]) and ".." not in r[-1].split("/")
    return header, rows


def _float_cell(s: str) -> float:
    assert "." in s or "e" in s, f"{s!r} is not written as a float"
    return float(s)


# --------------------------------------------------------------------------- the database


def test_orbit_images_are_the_single_renders_and_the_input_is_read_once(
        engine, soup, singles, tmp_path):
    out = str(tmp_path / "orbit.cdb")
    res = mrviz.render(soup, out, size=SIZE, orbit=3, elevations="10,40", engine=engine,
                       workers=2, background="30,30,30")
    header, rows = read_spec_d(out)
    assert header == ["phi", "theta", "FILE"]
    got = [(_float_cell(r[0]), _float_cell(r[1])) for r in rows]
    assert got == [(p, t) for t in (10.0, 40.0) for p in (0.0, 120.0, 240.0)]
    for (phi, theta), r in zip(got, rows, strict=True):
        with open(os.path.join(out, r[2]), "rb") as f:
            assert f.read() == singles[(phi, theta)], (phi, theta)
    v = res.report["views"]
    size = os.path.getsize(soup)
    assert v["count"] == 6 and v["groups"] == 1
    assert v["bytes_read"] == size  # once, not six times
    bytes_in = res.report["steps"][0]["map"]["bytes_in"]
    assert abs(bytes_in - size) <= 0.05 * size
    from mrviz.io.soup import soup_info

    assert res.counters["triangles"] == soup_info(soup).count  # once, not once a view
    assert os.path.isfile(os.path.join(out, "index.html"))


@pytest.mark.parametrize("size, groups", [((600, 600), 2), ((1024, 768), 3)])
def test_views_in_groups_when_their_windows_do_not_fit(soup, tmp_path, size, groups):
    """A 16 MiB budget: two 600^2 windows fit half of it (two views a read);
    a 1024x768 view needs more than one window (drawn window by window, one
    view a read). The report says how often the input was read; the bytes
    are the single render's."""
    ref = str(tmp_path / "ref.png")
    mrviz.render(soup, ref, size=size, azimuth=90.0, elevation=20.0, engine="inline",
                 memory=16 << 20)
    out = str(tmp_path / "g.cdb")
    res = mrviz.render(soup, out, size=size, views=[(0, 20), (90, 20), (180, 20)],
                       engine="inline", memory=16 << 20)
    v = res.report["views"]
    assert v["groups"] == groups and v["input_reads"] >= groups
    _, rows = read_spec_d(out)
    assert open(os.path.join(out, rows[1][-1]), "rb").read() == open(ref, "rb").read()


def test_views_file_with_zoom_column(soup, singles, tmp_path):
    vf = tmp_path / "views.csv"
    vf.write_text("phi,theta,zoom\n0,10,1\n120,10,1\n240,40,2\n")
    out = str(tmp_path / "z.cdb")
    assert main(["render", soup, "-o", out, "--views", str(vf), "--size", "64x48",
                 "--background", "30,30,30", "--engine", "inline", "--no-progress"]) == 0
    header, rows = read_spec_d(out)
    assert header == ["phi", "theta", "zoom", "FILE"]
    assert open(os.path.join(out, rows[1][-1]), "rb").read() == singles[(120.0, 10.0)]
    zoomed = read_png(os.path.join(out, rows[2][-1]))
    assert not np.array_equal(zoomed, read_png(os.path.join(out, rows[0][-1])))


def test_pycinema_reads_the_database(soup, tmp_path):
    try:
        import pycinema.filters as pf
    except Exception:  # noqa: BLE001 - pycinema or its Qt/OpenGL stack missing
        # not in the dev extra (it brings Qt and pins pandas < 3): the reader of
        # the spec above is the check CI always runs
        pytest.skip("pycinema is not installed (pip install pycinema)")
    out = str(tmp_path / "p.cdb")
    mrviz.render(soup, out, size=SIZE, orbit=4, engine="inline")
    reader = pf.CinemaDatabaseReader()
    reader.inputs.path.set(out, False)
    reader.update()
    table = reader.outputs.table.get()
    assert table[0][:3] == ["phi", "theta", "FILE"]
    assert [float(r[0]) for r in table[1:]] == [0.0, 90.0, 180.0, 270.0]
    images = pf.ImageReader()
    images.inputs.table.set(reader.outputs.table, False)
    images.update()
    got = images.outputs.images.get()
    assert len(got) == 4
    for im, row in zip(got, table[1:], strict=True):
        mine = read_png(row[2] if os.path.isabs(row[2]) else os.path.join(
            os.path.dirname(out), row[2]))
        assert np.array_equal(np.asarray(im.channels["rgba"]), mine)


# --------------------------------------------------------------------------- the view list


def test_orbit_angles_and_the_order_of_the_views():
    from mrviz.jobs.views import view_list

    vs = view_list(orbit=7, elevations="0,30")
    assert len(vs) == 14
    assert [v.phi for v in vs[:7]] == [360.0 * i / 7 for i in range(7)]
    assert {v.theta for v in vs[:7]} == {0.0} and {v.theta for v in vs[7:]} == {30.0}
    vs = view_list(orbit=4, azimuth=300.0)
    assert [v.phi for v in vs] == [300.0, 30.0, 120.0, 210.0]


# --------------------------------------------------------------------------- the movie


def _frames(path: str) -> list[np.ndarray]:
    import imageio_ffmpeg

    gen = imageio_ffmpeg.read_frames(path)
    meta = next(gen)
    w, h = meta["size"]
    return [np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in gen]


def test_movie_frames_are_the_views(soup, singles, tmp_path):
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        unavailable("imageio-ffmpeg is not installed (pip install 'mrviz[movie]')")
    out = str(tmp_path / "o.mp4")
    assert main(["render", soup, "-o", out, "--orbit", "3", "--elevations", "10,40",
                 "--size", "64x48", "--fps", "12", "--background", "30,30,30",
                 "--engine", "inline", "--no-progress"]) == 0
    frames = _frames(out)
    assert len(frames) == 6
    order = [(p, t) for t in (10.0, 40.0) for p in (0.0, 120.0, 240.0)]
    import io

    from PIL import Image

    for f, key in zip(frames, order, strict=True):
        want = np.asarray(Image.open(io.BytesIO(singles[key])).convert("RGB"), np.float64)
        err = np.abs(f.astype(np.float64) - want).mean()
        others = min(np.abs(f.astype(np.float64) - np.asarray(
            Image.open(io.BytesIO(singles[k])).convert("RGB"), np.float64)).mean()
            for k in order if k != key)
        assert err < 4.0 and err < others / 2, (key, err, others)
    from mrviz.io.atomic import output_kind

    assert output_kind(out) == "mp4"
    # the movie of the database, by phi at the first theta
    cdb = str(tmp_path / "m.cdb")
    mrviz.render(soup, cdb, size=SIZE, orbit=3, elevations="10,40", engine="inline",
                 background="30,30,30")
    by = str(tmp_path / "by.mp4")
    assert main(["movie", cdb, "-o", by, "--by", "phi", "--fps", "6"]) == 0
    assert len(_frames(by)) == 3
    assert main(["movie", cdb, "-o", str(tmp_path / "all.mp4")]) == 0
    assert len(_frames(str(tmp_path / "all.mp4"))) == 6


# --------------------------------------------------------------------------- bad input


def _fails(capsys, argv, *needles) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    for n in needles:
        assert n in err, err
    return err


@pytest.mark.parametrize("args, needle", [
    (["--orbit", "0"], "--orbit"),
    (["--orbit", "-3"], "--orbit"),
    (["--views", "BAD"], "line 3"),
    (["--views", "NEG"], "phi"),
    (["--views", "NAN"], "finite"),
    (["--elevations", "10,nan"], "finite"),
    (["--elevations", "10,,20"], "--elevations"),
    (["--orbit", "4", "--views", "BAD"], "--orbit and --views"),
])
def test_bad_views_are_one_line_and_leave_nothing(soup, tmp_path, capsys, args, needle):
    (tmp_path / "BAD").write_text("phi,theta\n0,10\n30\n")
    (tmp_path / "NEG").write_text("-30,10\n")
    (tmp_path / "NAN").write_text("0,nan\n")
    args = [str(tmp_path / a) if a in ("BAD", "NEG", "NAN") else a for a in args]
    before = sorted(os.listdir(tmp_path))
    _fails(capsys, ["render", soup, "-o", str(tmp_path / "x.cdb"), *args, "--size", "32x32",
                    "--engine", "inline", "--no-progress"], needle)
    assert sorted(os.listdir(tmp_path)) == before


def test_bad_outputs_are_one_line_and_leave_nothing(soup, tmp_path, capsys, monkeypatch):
    theirs = tmp_path / "theirs.cdb"
    theirs.mkdir()
    (theirs / "data.csv").write_text("a,FILE\n1,x.png\n")
    before = sorted(os.listdir(tmp_path))
    common = ["--size", "32x32", "--engine", "inline", "--no-progress"]
    _fails(capsys, ["render", soup, "-o", str(tmp_path / "x.gif"), "--orbit", "3", *common],
           ".cdb", ".mp4")
    _fails(capsys, ["render", soup, "-o", str(theirs), "--orbit", "3", *common], "--overwrite")
    assert (theirs / "data.csv").read_text() == "a,FILE\n1,x.png\n"
    _fails(capsys, ["render", soup, "-o", str(tmp_path / "odd.mp4"), "--orbit", "3",
                    "--size", "33x32", "--engine", "inline", "--no-progress"], "even")
    import sys

    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # the extra not installed
    _fails(capsys, ["render", soup, "-o", str(tmp_path / "m.mp4"), "--orbit", "3", *common],
           "mrviz[movie]")
    assert sorted(os.listdir(tmp_path)) == before


def _tree(folder: str) -> dict[str, bytes]:
    out = {}
    for root, _, files in os.walk(folder):
        for f in files:
            path = os.path.join(root, f)
            with open(path, "rb") as fh:
                out[os.path.relpath(path, folder)] = fh.read()
    return out


def test_dzi_views_are_the_single_pyramids(soup, tmp_path):
    """``-o OUT.cdb --dzi --tile-format jpeg``: the database points at each
    view's .dzi, whose descriptor and every tile equal the single render's."""
    out = str(tmp_path / "d.cdb")
    assert main(["render", soup, "-o", out, "--orbit", "2", "--dzi", "--tile-format", "jpeg",
                 "--size", "300x200", "--engine", "local", "--workers", "2",
                 "--no-progress"]) == 0
    header, rows = read_spec_d(out)
    assert [r[-1] for r in rows] == ["image/000000.dzi", "image/000001.dzi"]
    for r in rows:
        single = str(tmp_path / f"s{r[0]}" / "s.dzi")
        os.makedirs(os.path.dirname(single))
        mrviz.render(soup, single, size=(300, 200), azimuth=float(r[0]), elevation=25.0,
                     tile_format="jpeg", engine="inline")
        got = os.path.join(out, r[-1])
        assert open(got, "rb").read() == open(single, "rb").read()
        tiles = _tree(got[:-4] + "_files")
        assert len(tiles) > 3 and tiles == _tree(single[:-4] + "_files")


# ------------------------------------------------------------------- isovalue and time sweeps


@pytest.fixture(scope="module")
def shells(tmp_path_factory) -> str:
    """Two nested ellipsoids: isovalue 0 (the outer) and 8 (the inner)."""
    g = np.arange(40) - 19.5
    z, y, x = np.meshgrid(g, g, g, indexing="ij")
    path = str(tmp_path_factory.mktemp("shells") / "s.npy")
    np.save(path, (16.0 - np.sqrt(x * x + 1.4 * y * y + 1.2 * z * z)).astype(np.float32))
    return path


def _iso_single(vol: str, levels: list, path: str, phi: float, **kw) -> bytes:
    mrviz.render_isosurface(vol, levels, path, engine="inline", size=SIZE, slabs=3,
                            azimuth=phi, background="30,30,30", **kw)
    with open(path, "rb") as f:
        return f.read()


@pytest.mark.parametrize("eng", ["inline", "local"])
def test_isovalue_sweep_is_one_image_per_isovalue_and_view(shells, tmp_path, eng):
    """``isosurface --render OUT.cdb --levels 0 8 --orbit 3``: six images,
    isovalue-major, each the single render of that isovalue from that view
    (``--levels L --azimuth PHI``, framed on the box of both surfaces); the
    volume read as often as for one view; the surfaces extracted once, not once
    a view."""
    out = str(tmp_path / "iso.cdb")
    res = mrviz.render_isosurface(shells, [0.0, 8.0], out, engine=eng, workers=2, size=SIZE,
                                  slabs=3, orbit=3, background="30,30,30")
    header, rows = read_spec_d(out)
    assert header == ["phi", "theta", "isovalue", "FILE"]
    got = [(_float_cell(r[2]), _float_cell(r[0])) for r in rows]
    assert got == [(lv, p) for lv in (0.0, 8.0) for p in (0.0, 120.0, 240.0)]
    images = set()
    # one frame for the whole sweep (the box of all its surfaces), as a movie needs
    from mrviz.io.volume import open_volume
    from mrviz.jobs.isosurface_render import crossing_bounds

    box = crossing_bounds(open_volume(shells), np.array([0.0, 8.0]))
    for (lv, phi), r in zip(got, rows, strict=True):
        with open(os.path.join(out, r[-1]), "rb") as f:
            data = f.read()
        assert data == _iso_single(shells, [lv], str(tmp_path / f"{lv}_{phi}.png"), phi,
                                   bounds=box)
        images.add(data)
    assert len(images) == 6  # six different pictures
    one = mrviz.render_isosurface(shells, [0.0, 8.0], str(tmp_path / "one.cdb"), engine=eng,
                                  workers=2, size=SIZE, slabs=3, views=[(0.0, 25.0)])
    assert res.report["views"]["bytes_read"] == one.report["views"]["bytes_read"] > 0
    assert res.counters["isosurface_triangles"] == one.counters["isosurface_triangles"] > 0
    assert res.report["views"]["count"] == 6 and res.report["views"]["groups"] == 1


def test_glass_outer_orbit_draws_every_surface_in_each_view(shells, tmp_path):
    """With --glass-outer the surfaces are drawn together: one image a view,
    the single render of both isovalues (no isovalue column)."""
    out = str(tmp_path / "glass.cdb")
    assert main(["isosurface", shells, "--levels", "0", "8", "--render", out, "--orbit", "2",
                 "--glass-outer", "--size", "64x48", "--slabs", "3", "--background",
                 "30,30,30", "--engine", "inline", "--no-progress"]) == 0
    header, rows = read_spec_d(out)
    assert header == ["phi", "theta", "FILE"] and len(rows) == 2
    for r in rows:
        phi = _float_cell(r[0])
        ref = _iso_single(shells, [0.0, 8.0], str(tmp_path / f"g{phi}.png"), phi,
                          glass_outer=True)
        assert open(os.path.join(out, r[-1]), "rb").read() == ref


@pytest.fixture(scope="module")
def steps(tmp_path_factory, data_dir) -> str:
    """A directory of three time steps: the bunny stretched along y by 1, 1.3, 1.6."""
    m = read_mesh(os.path.join(data_dir, "bunny.obj"))
    t = m.vertices[m.faces].astype(np.float32)
    folder = tmp_path_factory.mktemp("steps")
    for k in range(3):
        tk = t.copy()
        tk[..., 1] *= 1.0 + 0.3 * k
        write_soup(str(folder / f"step_{k}.soup"), tk)
    return str(folder)


def test_time_steps_are_one_image_per_input_and_view(steps, tmp_path):
    """``mrviz render DIR -o OUT.cdb --orbit 2``: one image per time step and
    view (step-major, in name order), each the single render of that input;
    every input read once."""
    out = str(tmp_path / "t.cdb")
    assert main(["render", steps, "-o", out, "--orbit", "2", "--size", "64x48", "--background",
                 "30,30,30", "--engine", "local", "--workers", "2", "--no-progress"]) == 0
    header, rows = read_spec_d(out)
    assert header == ["phi", "theta", "time", "FILE"]
    got = [(_float_cell(r[2]), _float_cell(r[0])) for r in rows]
    assert got == [(k, p) for k in (0.0, 1.0, 2.0) for p in (0.0, 180.0)]
    names = sorted(n for n in os.listdir(steps) if n.endswith(".soup"))
    for (k, phi), r in zip(got, rows, strict=True):
        ref = str(tmp_path / "ref.png")
        mrviz.render(os.path.join(steps, names[int(k)]), ref, size=SIZE, azimuth=phi,
                     elevation=25.0, engine="inline", background="30,30,30", overwrite=True)
        assert open(os.path.join(out, r[-1]), "rb").read() == open(ref, "rb").read(), (k, phi)
    import json

    rep = json.load(open(out + ".report.json"))
    total = sum(os.path.getsize(os.path.join(steps, n)) for n in names)
    assert rep["views"]["bytes_read"] == total  # each step once, not once a view
    assert rep["inputs"] == [os.path.join(steps, n) for n in names]


def test_time_step_movie_frames_in_order(steps, tmp_path):
    """Two inputs given on the command line to an .mp4: one frame a step, in
    the order given (here the reverse of the names)."""
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        unavailable("imageio-ffmpeg is not installed (pip install 'mrviz[movie]')")
    names = sorted(n for n in os.listdir(steps) if n.endswith(".soup"))
    order = [names[2], names[0]]
    out = str(tmp_path / "t.mp4")
    assert main(["render", *(os.path.join(steps, n) for n in order), "-o", out,
                 "--size", "64x48", "--engine", "inline", "--no-progress"]) == 0
    frames = _frames(out)
    assert len(frames) == 2
    refs = []
    for name in order:
        ref = str(tmp_path / f"{name}.png")
        mrviz.render(os.path.join(steps, name), ref, size=SIZE, engine="inline",
                     background="0,0,0")
        refs.append(read_png(ref)[..., :3].astype(np.float64))
    for i, f in enumerate(frames):
        err = [np.abs(f.astype(np.float64) - r).mean() for r in refs]
        assert err[i] < 4.0 and err[i] < err[1 - i] / 2, err  # H.264 is lossy


def test_bad_sweeps_are_one_line_and_leave_nothing(steps, shells, tmp_path, capsys):
    before = sorted(os.listdir(tmp_path))
    names = sorted(n for n in os.listdir(steps) if n.endswith(".soup"))
    two = [os.path.join(steps, n) for n in names[:2]]
    common = ["--size", "32x32", "--engine", "inline", "--no-progress"]
    _fails(capsys, ["render", *two, "-o", str(tmp_path / "x.png"), *common], "several inputs",
           ".cdb")
    (tmp_path / "empty").mkdir()
    before = sorted(os.listdir(tmp_path))
    _fails(capsys, ["render", str(tmp_path / "empty"), "-o", str(tmp_path / "x.cdb"), *common],
           "empty", "none")
    _fails(capsys, ["render", two[0], str(tmp_path / "missing.soup"), "-o",
                    str(tmp_path / "x.cdb"), *common], "missing.soup")
    _fails(capsys, ["isosurface", shells, "--levels", "0", "-o", str(tmp_path / "o"),
                    "--orbit", "3", *common], "--render")
    _fails(capsys, ["isosurface", shells, "--levels", "0", "--render", str(tmp_path / "x.cdb"),
                    "--orbit", "0", *common], "--orbit")
    assert sorted(os.listdir(tmp_path)) == before


# --------------------------------------------------------------------------- the viewer


@pytest.fixture(scope="module")
def browser():
    from test_viewer import CHROMIUM, CHROMIUM_ARGS

    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        unavailable("playwright is not installed (pip install playwright)")
    if not os.path.exists(CHROMIUM):
        unavailable(f"{CHROMIUM} is absent (apt-get install chromium)")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


def _shown(page) -> np.ndarray:
    """The pixels of the image the page shows (its own decoded bytes, drawn 1:1)."""
    import base64
    import io

    from PIL import Image

    url = page.evaluate("""() => { const im = document.getElementById('image');
        const c = document.createElement('canvas'); c.width = im.naturalWidth;
        c.height = im.naturalHeight; c.getContext('2d').drawImage(im, 0, 0);
        return c.toDataURL('image/png'); }""")
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1])))
                      .convert("RGBA"))


@pytest.mark.parametrize("server", ["static", "mrviz view"])
def test_cinema_viewer_sliders_drag_and_preload(soup, tmp_path, browser, server):
    """The database's index.html under a plain static server (no mrviz code
    answers) and the page ``mrviz view`` serves: every image requested and
    answered, the image shown for a parameter set is that row's file, the
    sliders and a drag change phi and theta."""
    from functools import partial
    from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
    from threading import Thread

    out = str(tmp_path / "v.cdb")
    mrviz.render(soup, out, size=SIZE, orbit=6, elevations="0,30,60", engine="inline",
                 background="30,30,30")
    _, rows = read_spec_d(out)
    if server == "static":
        class Quiet(SimpleHTTPRequestHandler):
            def log_message(self, *args):
                pass

        httpd = ThreadingHTTPServer(("127.0.0.1", 0), partial(Quiet, directory=out))
        Thread(target=httpd.serve_forever, daemon=True).start()
        url = f"http://127.0.0.1:{httpd.server_address[1]}/index.html"
    else:
        from mrviz.viewer.server import start

        httpd = start(out)
        url = httpd.url
    page = browser.new_page(viewport={"width": 900, "height": 600})
    responses, errors = [], []
    page.on("response", lambda r: responses.append((r.status, r.url)))
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: m.type == "error" and errors.append(m.text))
    try:
        page.goto(url + "#phi=120&theta=30")
        page.wait_for_function("window.mrvizCinemaReady === true", timeout=20000)
        page.wait_for_function("document.getElementById('image').complete")
        row = next(r for r in rows if float(r[0]) == 120.0 and float(r[1]) == 30.0)
        assert page.evaluate("mrvizCinema.current().file") == row[2]
        assert np.array_equal(_shown(page), read_png(os.path.join(out, row[2])))
        got = {u.split("/", 3)[-1] for s, u in responses if s == 200 and u.endswith(".png")}
        assert got == {r[2] for r in rows}  # every image preloaded
        assert all(s == 200 for s, _ in responses), responses
        assert page.locator("input[type=range]").count() == 2

        # the theta slider to its last value: the row at phi 120, theta 60
        page.evaluate("""() => { const s = document.getElementById('param-theta');
            s.value = s.max; s.dispatchEvent(new Event('input')); }""")
        row = next(r for r in rows if float(r[0]) == 120.0 and float(r[1]) == 60.0)
        page.wait_for_function("document.getElementById('image').complete")
        assert page.evaluate("mrvizCinema.current().file") == row[2]
        assert np.array_equal(_shown(page), read_png(os.path.join(out, row[2])))

        # a drag to the left by a sixth of the image: phi one step on (60 degrees)
        box = page.locator("#image").bounding_box()
        x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
        page.mouse.move(x, y)
        page.mouse.down()
        page.mouse.move(x - box["width"] / 6, y, steps=4)
        page.mouse.up()
        row = next(r for r in rows if float(r[0]) == 180.0 and float(r[1]) == 60.0)
        assert page.evaluate("mrvizCinema.current().file") == row[2]
        assert not errors, errors
    finally:
        page.close()
        httpd.shutdown()
        httpd.server_close()


# ------------------------------------------------------- volume views and transfer functions


@pytest.fixture(scope="module")
def blob(tmp_path_factory) -> str:
    """A small smooth volume (a tilted Gaussian blob, 28 x 20 x 24 float32)."""
    z, y, x = np.mgrid[0:24, 0:20, 0:28].astype(np.float64)
    v = np.exp(-((x - 13) ** 2 / 60 + (y - 10) ** 2 / 25 + (z - 12) ** 2 / 40)) \
        + 0.3 * np.sin(x / 4.0) * np.cos(z / 5.0)
    path = str(tmp_path_factory.mktemp("blob") / "blob.npy")
    np.save(path, v.astype(np.float32))
    return path


VOL_SIZE = "40x32"
VOL_TFS = ("viridis", "hot")


def _volume_input(name: str, blob: str, data_dir: str) -> tuple[str, list[str]]:
    """The input and options of each volume method: grids by rays, bricks and
    voxel faces, the reactor mesh by cells (its default) and faces."""
    if name in ("cells", "mesh-faces"):
        reactor = os.path.join(data_dir, "reactor_tets.vtu")
        return reactor, ["--scalar", "Temp"] + (["--method", "faces"] if name == "mesh-faces"
                                                 else [])
    return blob, ["--method", name] + (["--brick", "8"] if name == "bricks" else [])


def _volume_single(inp: str, opts: list, path: str, phi: float, theta: float, tf: str) -> bytes:
    """The single ``mrviz volume-render`` of one view and transfer function."""
    assert main(["volume-render", inp, "-o", path, *opts, "--azimuth", repr(phi),
                 "--elevation", repr(theta), "--tf", tf, "--size", VOL_SIZE, "--engine",
                 "inline", "--no-progress"]) == 0
    with open(path, "rb") as f:
        return f.read()


@pytest.mark.parametrize("method, eng", [
    ("rays", "inline"), ("rays", "local"), ("bricks", "inline"), ("bricks", "local"),
    ("faces", "inline"), ("cells", "inline"), ("cells", "local"), ("mesh-faces", "inline"),
    ("rays", "spark"), ("cells", "spark"), ("bricks", "dask"), ("mesh-faces", "dask")])
def test_volume_orbit_and_tf_sweep_are_the_single_commands(blob, data_dir, tmp_path, method,
                                                           eng, request, monkeypatch):
    """``mrviz volume-render IN -o OUT.cdb --orbit 2 --tf viridis,hot``: four
    images, transfer-function-major, each byte for byte the single command of
    its view and transfer function (on the inline engine); a ``tf`` column; the
    input read once. Every method on inline, the split ones on local, and two
    each on Spark and Dask (its session cluster)."""
    if eng == "dask":
        monkeypatch.setenv("MRVIZ_DASK_SCHEDULER", request.getfixturevalue("dask_scheduler"))
    inp, opts = _volume_input(method, blob, data_dir)
    out = str(tmp_path / "v.cdb")
    report = str(tmp_path / "v.json")
    assert main(["volume-render", inp, "-o", out, *opts, "--orbit", "2", "--elevation", "20",
                 "--tf", ",".join(VOL_TFS), "--size", VOL_SIZE, "--engine", eng,
                 "--workers", "2", "--reducers", "3", "--report", report,
                 "--no-progress"]) == 0
    header, rows = read_spec_d(out)
    assert header == ["phi", "theta", "tf", "FILE"]
    got = [(r[2], _float_cell(r[0]), _float_cell(r[1])) for r in rows]
    assert got == [(tf, phi, 20.0) for tf in VOL_TFS for phi in (0.0, 180.0)]
    images = set()
    for (tf, phi, theta), r in zip(got, rows, strict=True):
        with open(os.path.join(out, r[-1]), "rb") as f:
            data = f.read()
        assert data == _volume_single(inp, opts, str(tmp_path / f"{tf}_{phi}.png"), phi,
                                      theta, tf), (tf, phi)
        images.add(data)
    assert len(images) == 4
    import json

    rep = json.load(open(report))
    v = rep["views"]
    assert v["count"] == 4 and v["groups"] == 1
    one = mrviz.volume_render(inp, str(tmp_path / "one.png"), method=rep["volume_render"][
        "method"], tf="viridis", size=(40, 32), engine="inline", brick=8,
        scalar="Temp" if inp.endswith(".vtu") else None)
    assert v["bytes_read"] == one.counters["bytes_read"] > 0  # once, not four times
    assert [t["name"] for t in rep["volume_render"]["tfs"]] == list(VOL_TFS)


def test_volume_movie_frames_and_dzi_views_are_the_single_renders(blob, tmp_path):
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        unavailable("imageio-ffmpeg is not installed (pip install 'mrviz[movie]')")
    out = str(tmp_path / "o.mp4")
    views = tmp_path / "views.csv"
    views.write_text("phi,theta\n0,10\n90,40\n200,-30\n")
    assert main(["volume-render", blob, "-o", out, "--views", str(views), "--size", "64x48",
                 "--engine", "inline", "--no-progress"]) == 0
    frames = _frames(out)
    assert len(frames) == 3
    want = []
    for phi, theta in ((0, 10), (90, 40), (200, -30)):
        path = str(tmp_path / f"{phi}.png")
        mrviz.volume_render(blob, path, size=(64, 48), azimuth=phi, elevation=theta,
                            background="black", engine="inline")
        want.append(read_png(path)[..., :3].astype(np.float64))
    for i, f in enumerate(frames):
        errs = [np.abs(f.astype(np.float64) - w).mean() for w in want]
        assert errs[i] < 4.0 and errs[i] < min(e for j, e in enumerate(errs) if j != i) / 2
    # DZI views: each the single pyramid
    cdb = str(tmp_path / "d.cdb")
    mrviz.volume_render(blob, cdb, size=(300, 200), orbit=2, dzi=True, engine="local",
                        workers=2)
    header, rows = read_spec_d(cdb)
    assert [r[-1] for r in rows] == ["image/000000.dzi", "image/000001.dzi"]
    for r in rows:
        single = str(tmp_path / f"s{r[0]}" / "s.dzi")
        os.makedirs(os.path.dirname(single))
        mrviz.volume_render(blob, single, size=(300, 200), azimuth=float(r[0]),
                            engine="inline")
        got = os.path.join(cdb, r[-1])
        assert open(got, "rb").read() == open(single, "rb").read()
        tiles = _tree(got[:-4] + "_files")
        assert len(tiles) > 3 and tiles == _tree(single[:-4] + "_files")


@pytest.mark.parametrize("args, needle", [
    (["-o", "{t}/x.cdb", "--tf", "viridis,"], "--tf"),
    (["-o", "{t}/x.cdb", "--tf", "viridis,viridis"], "twice"),
    (["-o", "{t}/x.cdb", "--tf", "viridis,nosuch"], "nosuch"),
    (["-o", "{t}/x.cdb", "--tf", "viridis,{t}/EMPTY.json"], "no opacity"),
    (["-o", "{t}/x.png", "--tf", "viridis,hot"], ".cdb"),
    (["-o", "{t}/x.gif", "--orbit", "2"], ".mp4"),
    (["-o", "{t}/x.cdb", "--orbit", "0"], "--orbit"),
    (["-o", "{t}/x.cdb", "--views", "{t}/NEG"], "phi"),
    (["-o", "{t}/x.mp4", "--orbit", "2", "--dzi"], "--dzi"),
])
def test_bad_volume_sweeps_are_one_line_and_leave_nothing(blob, data_dir, tmp_path, capsys,
                                                          monkeypatch, args, needle):
    import json

    (tmp_path / "NEG").write_text("-30,10\n")
    (tmp_path / "EMPTY.json").write_text(json.dumps({"points": [[0, 1, 1, 1, 0.0],
                                                                [1, 1, 1, 1, 0.0]],
                                                     "scalar": "normalized"}))
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    monkeypatch.setenv("MRVIZ_TMPDIR", str(scratch))
    args = [a.replace("{t}", str(tmp_path)) for a in args]
    before = sorted(os.listdir(tmp_path))
    inputs = [(blob, [])]
    if needle != "no opacity":  # (a mesh's empty transfer function draws an empty image)
        inputs.append((os.path.join(data_dir, "reactor_tets.vtu"), ["--scalar", "Temp"]))
    for inp, extra in inputs:
        _fails(capsys, ["volume-render", inp, *args, *extra, "--size", "32x32", "--engine",
                        "inline", "--no-progress"], needle)
        assert sorted(os.listdir(tmp_path)) == before
        assert os.listdir(scratch) == []


def test_a_failed_sweep_leaves_no_mesh_leaves_behind(data_dir, tmp_path, monkeypatch):
    """A mesh larger than the task budget has its k-d leaves written to a
    temporary .tets; a transfer function failing after that removes them."""
    from mrviz.camera import Camera
    from mrviz.errors import InputError
    from mrviz.jobs import volume_render as vr

    scratch = tmp_path / "scratch"
    scratch.mkdir()
    monkeypatch.setenv("MRVIZ_TMPDIR", str(scratch))
    reactor = os.path.join(data_dir, "reactor_tets.vtu")
    real = vr.tf_presets.choose

    def choose(tf, *a):
        if tf == "hot":
            raise InputError("hot: refused here")
        return real(tf, *a)

    monkeypatch.setattr(vr.tf_presets, "choose", choose)
    with pytest.raises(InputError, match="refused here"):
        mrviz.volume_render(reactor, str(tmp_path / "m.cdb"), scalar="Temp", orbit=2,
                            tf="viridis,hot", size=(32, 32), memory=1 << 20, engine="inline")
    assert os.listdir(scratch) == [] and not os.path.exists(tmp_path / "m.cdb")
    with pytest.raises(InputError, match="camera"):
        mrviz.volume_render(reactor, str(tmp_path / "c.cdb"), scalar="Temp", orbit=2,
                            engine="inline", camera=Camera.around(np.array([[0, 0, 0],
                                                                            [1, 1, 1]]),
                                                                  32, 32))


def test_volume_tf_objects_sweep_through_the_api(blob, tmp_path):
    """``mrviz.volume_render(..., tf=[TF1, TF2], views=[...])``: one image per
    transfer function object, named in the ``tf`` column (numbered when two
    share a name), each the single render with that object."""
    from mrviz.kernels import transfer as TF

    a = TF.from_points([[-0.3, 0.2, 0.4, 1.0, 0.0], [1.2, 1.0, 0.9, 0.3, 0.6]])
    b = TF.from_points([[-0.3, 1.0, 0.1, 0.1, 0.3], [1.2, 0.1, 1.0, 0.2, 0.05]])
    out = str(tmp_path / "t.cdb")
    mrviz.volume_render(blob, out, tf=[a, b], views=[(30.0, 10.0)], size=(40, 32),
                        engine="inline")
    header, rows = read_spec_d(out)
    assert header == ["phi", "theta", "tf", "FILE"]
    assert [r[2] for r in rows] == ["custom 1", "custom 2"]
    for tf, r in zip((a, b), rows, strict=True):
        single = str(tmp_path / f"{r[2]}.png")
        mrviz.volume_render(blob, single, tf=tf, azimuth=30.0, elevation=10.0, size=(40, 32),
                            engine="inline")
        assert open(os.path.join(out, r[-1]), "rb").read() == open(single, "rb").read()
