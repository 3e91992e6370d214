"""The render job: pixel truths through the whole job, engines agree, bad input."""

from __future__ import annotations

import os

import numpy as np
import pytest
from PIL import Image

import mrviz
from mrviz.api import render
from mrviz.blobs import unpack_blobs
from mrviz.camera import Camera
from mrviz.cli import main as cli
from mrviz.errors import InputError
from mrviz.io.image import files_dir, level_size, max_level, read_dzi_descriptor, read_png
from mrviz.io.meshes import Mesh, read_mesh
from mrviz.io.soup import write_soup
from mrviz.job import Batch, TaskContext
from mrviz.jobs.image_tiles import tile_blocks, tile_segments
from mrviz.jobs.render import (
    CombineTileBlocks,
    FragmentMapper,
    build_render_job,
    resolve_blocks,
    resolve_tile,
)
from mrviz.kernels import raster as R
from mrviz.kernels import tileblock as TB
from mrviz.kernels.sort import argsort_keys


def pixel_camera(w, h):
    """Orthographic camera whose world x, y are pixel-centred units: world
    (x, y) is image point (x + w/2, h/2 - y)."""
    return Camera(eye=(0, 0, 10), target=(0, 0, 0), up=(0, 1, 0), width=w, height=h,
                  ortho=True, ortho_height=h, near=1, far=20)


def img_quad(x0, y0, x1, y1, z, w, h):
    """Two triangles covering image rectangle [x0, x1] x [y0, y1] at height z."""
    a, b = (x0 - w / 2, h / 2 - y0, z), (x1 - w / 2, h / 2 - y0, z)
    c, d = (x1 - w / 2, h / 2 - y1, z), (x0 - w / 2, h / 2 - y1, z)
    return [[a, b, c], [a, c, d]]


def run_png(tmp_path, tris, w, h, name="o.png", **kw):
    out = str(tmp_path / name)
    kw.setdefault("engine", "inline")
    res = render(np.asarray(tris, np.float32), out, size=(w, h),
                 camera=kw.pop("camera", pixel_camera(w, h)), ambient=0.0, **kw)
    return read_png(out), res


def test_square_through_the_job_covers_exactly_its_pixels(tmp_path):
    img, res = run_png(tmp_path, img_quad(2.5, 2.5, 5.5, 5.5, 0, 8, 8), 8, 8,
                       color=(200, 100, 50))
    want = np.zeros((8, 8), bool)
    want[2:5, 2:5] = True
    np.testing.assert_array_equal(img[..., 3] == 255, want)
    assert (img[..., 3][~want] == 0).all()
    assert (img[want][:, :3] == (200, 100, 50)).all()
    assert res.counters["fragments_generated"] == 9
    assert res.counters["fragments_shuffled"] == 9


def test_supersampled_edge_pixel_alpha_is_covered_fraction(tmp_path):
    # edge x = 3.3 px: pixel 3 has sub-pixel centres 3.125, 3.375, 3.625, 3.875 -> 1 of 4
    # columns covered; edge y = 4.6 -> 2 of 4 rows in pixel row 4.
    img, res = run_png(tmp_path, img_quad(0, 0, 3.3, 4.6, 0, 8, 8), 8, 8, supersample=4)
    a = img[..., 3].astype(int)
    assert (a[:4, :3] == 255).all()
    assert a[2, 3] == round(255 * 4 / 16)
    assert a[4, 1] == round(255 * 8 / 16)
    assert a[4, 3] == round(255 * 2 / 16)
    assert (a[5:] == 0).all() and (a[:, 4:] == 0).all()


def test_glass_two_planes_analytic_through_the_job(tmp_path):
    alpha = 0.3
    # near plane red-ish (z = 1), far plane (z = -1) same base colour
    tris = img_quad(0, 0, 6, 4, 1.0, 6, 4) + img_quad(0, 0, 6, 4, -1.0, 6, 4)
    img, res = run_png(tmp_path, tris, 6, 4, effect="glass", opacity=alpha,
                       color=(255, 128, 0))
    # every layer has the same colour c: premultiplied C = c (1 - (1-a)^2), so the
    # straight colour is c and alpha is 1 - (1-a)^2
    want_a = 1 - (1 - alpha) ** 2
    assert np.abs(img[..., 3].astype(float) - 255 * want_a).max() <= 0.5
    assert (img[..., 0] == 255).all() and (np.abs(img[..., 1].astype(int) - 128) <= 1).all()
    assert res.counters["fragments_shuffled"] == 2 * 24
    # over a black background: C = a c + (1-a) a c
    img, _ = run_png(tmp_path, tris, 6, 4, name="b.png", effect="glass", opacity=alpha,
                     color=(255, 255, 255), background=(0, 0, 0))
    want = 255 * (alpha + (1 - alpha) * alpha)
    assert np.abs(img[..., 0].astype(float) - want).max() <= 0.5
    # a 1-deep k-buffer keeps only the near layer, and the combine already cuts it
    img, res = run_png(tmp_path, tris, 6, 4, name="k.png", effect="glass", opacity=alpha,
                       color=(255, 255, 255), kbuffer=1)
    assert np.abs(img[..., 3].astype(float) - 255 * alpha).max() <= 0.5
    assert res.counters["fragments_shuffled"] == 24


def test_nearer_surface_wins_through_the_job(tmp_path):
    w = h = 16
    near = np.array(img_quad(0, 0, 10, 10, 2.0, w, h), np.float32)
    far = np.array(img_quad(4, 4, 16, 16, -2.0, w, h), np.float32)
    s1, s2 = np.zeros((2, 3), np.float32), np.ones((2, 3), np.float32)
    out = []
    for order in ((near, far, s1, s2), (far, near, s2, s1)):
        path = str(tmp_path / f"n{len(out)}.soup")
        write_soup(path, np.concatenate(order[:2]), np.concatenate(order[2:]))
        render(path, str(tmp_path / f"n{len(out)}.png"), size=(w, h), camera=pixel_camera(w, h),
               colormap="gray", engine="inline", ambient=0.0)
        out.append(read_png(str(tmp_path / f"n{len(out)}.png")))
    np.testing.assert_array_equal(out[0], out[1])
    assert (out[0][:10, :10, :3] == 0).all()  # the near quad's scalar 0 -> black
    assert (out[0][12:, 12:, :3] == 255).all()  # the far quad's scalar 1 -> white


def _scene(tmp_path):
    rng = np.random.default_rng(7)
    c = rng.uniform(-1, 1, size=(3000, 1, 3))
    tris = (c + rng.normal(scale=0.12, size=(3000, 3, 3))).astype(np.float32)
    path = str(tmp_path / "scene.soup")
    write_soup(path, tris)
    return path


def test_same_bytes_on_every_engine(engine, tmp_path):
    src = _scene(tmp_path)
    ref = str(tmp_path / "ref.png")
    render(src, ref, size=(96, 64), supersample=2, engine="inline", azimuth=30, elevation=20)
    out = str(tmp_path / f"{engine}.png")
    render(src, out, size=(96, 64), supersample=2, engine=engine, workers=2, reducers=3,
           azimuth=30, elevation=20, split_bytes=36 * 700)
    assert open(out, "rb").read() == open(ref, "rb").read()


@pytest.mark.parametrize("effect", [dict(effect="opaque"),
                                    dict(effect="glass", opacity=0.3),
                                    dict(effect="colormap-glass", opacity=0.25, kbuffer=2)])
def test_tile_blocks_give_the_fragment_records_bytes(engine, tmp_path, effect):
    """The paper's per-sample records are the oracle of the tile-block and the
    sort-first (triangles) shuffles: same bytes for opaque, glass with all
    layers and a k-buffer, with many splits (several blocks per tile) and
    several windows (a tile emitted more than once by one task, merged by the
    combine)."""
    src = _scene(tmp_path)
    kw = dict(size=(90, 70), supersample=2, azimuth=25, elevation=15, tile=16, **effect)
    for i, extra in enumerate([dict(), dict(split_bytes=36 * 400, window_samples=32 * 32 * 2,
                                            reducers=3, memory=16 << 20)]):
        ref = str(tmp_path / f"frag{i}.png")
        r0 = render(src, ref, engine="inline", shuffle="fragments", **kw, **extra)
        out = str(tmp_path / f"tiles{i}.png")
        r1 = render(src, out, engine=engine, workers=2, shuffle="tiles", **kw, **extra)
        assert open(out, "rb").read() == open(ref, "rb").read(), extra
        assert r1.report["render"]["shuffle"] == "tiles"
        # the blocks carry the samples the records carry, in fewer, larger records
        assert r1.counters["fragments_shuffled"] == r0.counters["fragments_shuffled"]
        assert r1.counters["tile_blocks_shuffled"] < r1.counters["fragments_shuffled"]
        out = str(tmp_path / f"tris{i}.png")
        r2 = render(src, out, engine=engine, workers=2, shuffle="triangles", **kw, **extra)
        assert open(out, "rb").read() == open(ref, "rb").read(), extra
        assert r2.report["render"]["shuffle"] == "triangles"
        # the reducers rasterise: every fragment the maps made, now made there (glass:
        # opaque z-buffers skip hidden blocks by a hierarchical z whose cells follow each
        # task's window, a whole image in the maps, a tile in the reducers)
        if effect["effect"] != "opaque":
            assert r2.counters["fragments_generated"] == r0.counters["fragments_generated"]


@pytest.mark.parametrize("effect", [dict(effect="opaque"), dict(effect="glass"),
                                    dict(effect="glass", kbuffer=2)])
def test_combine_merges_the_blocks_a_task_emitted_for_one_tile(effect):
    """A task that emits a tile several times (several windows, or glass
    flushes) sends one merged block per tile, with the pixels of the fragment
    records of the same triangles."""
    rng = np.random.default_rng(3)
    c = rng.uniform(-1, 1, size=(2000, 1, 3))
    tris = (c + rng.normal(scale=0.15, size=(2000, 3, 3))).astype(np.float32)
    kw = dict(size=(64, 48), supersample=2, tile=16, window_samples=32 * 32, **effect)
    _, tplan = build_render_job(tris, "/tmp/unused.png", shuffle="tiles", **kw)
    _, fplan = build_render_job(tris, "/tmp/unused.png", shuffle="fragments", **kw)

    def emit(plan):
        m = FragmentMapper(plan)
        m.emit_samples = 300  # many small glass flushes
        out = [b for part in np.array_split(tris, 5) for b in m.add(part)]
        return Batch.concat(out + list(m.finish()), out[0].values.dtype)

    blocks, frags = emit(tplan), emit(fplan)
    keys, order = argsort_keys(blocks.keys)
    merged = CombineTileBlocks(tplan)(Batch(keys, blocks.values[order]))
    tiles, _, _ = unpack_blobs(merged)
    assert len(np.unique(unpack_blobs(blocks)[0])) < len(unpack_blobs(blocks)[0])  # repeats
    assert (np.diff(tiles.astype(np.int64)) > 0).all()  # one block per tile after the combine
    fk, fo = argsort_keys(frags.keys)
    by_tile = {t: list(parts) for t, parts in
               tile_segments([Batch(fk, frags.values[fo])], tplan.T ** 2, TaskContext(
                   "t", "reduce", 0, 1, "", "", 1 << 20))}
    for tid, words, offsets in tile_blocks([merged], TaskContext("t", "reduce", 0, 1, "", "",
                                                                 1 << 20)):
        want = resolve_tile(fplan, tid, by_tile.pop(tid))
        np.testing.assert_array_equal(resolve_blocks(tplan, tid, words, offsets), want)
    assert not by_tile


def test_same_image_for_any_split_reducer_and_window_layout(tmp_path):
    src = _scene(tmp_path)
    kw = dict(size=(100, 70), supersample=2, azimuth=-20, elevation=10, engine="inline")
    ref = str(tmp_path / "ref.png")
    render(src, ref, **kw)
    want = open(ref, "rb").read()
    for i, extra in enumerate([
        dict(split_bytes=36 * 333, reducers=1, tile=16),
        dict(split_bytes=36 * 1000, reducers=5, tile=32, window_samples=32 * 32 * 3),
        dict(reducers=2, tile=8, window_samples=16 * 16),
        dict(tile=16, memory=16 << 20),  # small budget: emission in slices of tile rows
    ]):
        out = str(tmp_path / f"v{i}.png")
        res = render(src, out, **kw, **extra)
        assert open(out, "rb").read() == want, extra
        assert res.counters["fragments_shuffled"] <= res.counters["fragments_generated"]
    # glass gives the same image for any layout too
    g = dict(kw, effect="colormap-glass", opacity=0.2)
    render(src, str(tmp_path / "g0.png"), **g)
    render(src, str(tmp_path / "g1.png"), **g, split_bytes=36 * 500, reducers=3, tile=16)
    assert open(tmp_path / "g0.png", "rb").read() == open(tmp_path / "g1.png", "rb").read()


def test_dzi_full_resolution_equals_png_and_pyramid_is_complete(tmp_path):
    src = _scene(tmp_path)
    kw = dict(size=(300, 200), azimuth=10, engine="inline", tile=32, background="#203040")
    render(src, str(tmp_path / "p.png"), **kw)
    res = render(src, str(tmp_path / "p.dzi"), **kw, reducers=3)
    png = read_png(str(tmp_path / "p.png"))
    meta = read_dzi_descriptor(str(tmp_path / "p.dzi"))
    assert (meta["width"], meta["height"], meta["tile"]) == (300, 200, 32)
    files = files_dir(str(tmp_path / "p.dzi"))
    top = max_level(300, 200)
    assert sorted(map(int, os.listdir(files))) == list(range(top + 1))
    full = np.zeros_like(png)
    for name in os.listdir(os.path.join(files, str(top))):
        c, r = (int(v) for v in name[:-4].split("_"))
        t = read_png(os.path.join(files, str(top), name))
        full[r * 32:r * 32 + t.shape[0], c * 32:c * 32 + t.shape[1]] = t
    np.testing.assert_array_equal(full, png)
    for level in range(top + 1):
        lw, lh = level_size(300, 200, level)
        n = len(os.listdir(os.path.join(files, str(level))))
        assert n == (-(-lw // 32)) * (-(-lh // 32))
    assert res.counters["tiles_written"] > 0
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".")]


def test_jpeg_dzi_tiles_match_the_png_within_jpeg_error(tmp_path):
    src = _scene(tmp_path)
    kw = dict(size=(300, 200), azimuth=10, engine="inline", tile=64, background="#203040")
    render(src, str(tmp_path / "p.png"), **kw)
    render(src, str(tmp_path / "j.dzi"), **kw, reducers=2, tile_format="jpeg")
    assert read_dzi_descriptor(str(tmp_path / "j.dzi"))["format"] == "jpg"
    files = files_dir(str(tmp_path / "j.dzi"))
    top = max_level(300, 200)
    png = read_png(str(tmp_path / "p.png")).astype(np.int64)
    full = np.zeros_like(png)
    for name in os.listdir(os.path.join(files, str(top))):
        assert name.endswith(".jpg")
        with Image.open(os.path.join(files, str(top), name)) as im:
            assert im.format == "JPEG"
            t = np.asarray(im.convert("RGBA"))
        c, r = (int(v) for v in name[:-4].split("_"))
        full[r * 64:r * 64 + t.shape[0], c * 64:c * 64 + t.shape[1]] = t
    err = np.abs(full[..., :3] - png[..., :3])
    assert err.mean() < 4 and np.quantile(err, 0.99) < 60  # lossy, but the same picture
    for level in range(top + 1):
        lw, lh = level_size(300, 200, level)
        names = os.listdir(os.path.join(files, str(level)))
        assert len(names) == (-(-lw // 64)) * (-(-lh // 64))
        assert all(n.endswith(".jpg") for n in names)


def _raycast_depth(cam, tris, xs, ys):
    """Brute force Moller-Trumbore over candidate triangles of each pixel centre."""
    o, dirs = cam.ray(xs, ys)
    pr = cam.project(tris.reshape(-1, 3)).reshape(-1, 3, 3)
    lo, hi = pr[..., :2].min(1) - 1, pr[..., :2].max(1) + 1
    out = np.full(len(xs), np.inf)
    v0 = tris[:, 0].astype(np.float64)
    e1, e2 = tris[:, 1] - v0, tris[:, 2] - v0
    for i in range(len(xs)):
        cand = np.flatnonzero((lo[:, 0] <= xs[i]) & (hi[:, 0] >= xs[i])
                              & (lo[:, 1] <= ys[i]) & (hi[:, 1] >= ys[i]))
        if len(cand) == 0:
            continue
        a, b, v = e1[cand], e2[cand], v0[cand]
        p = np.cross(dirs[i], b)
        det = np.einsum("ij,ij->i", a, p)
        ok = np.abs(det) > 1e-15
        inv = 1.0 / np.where(ok, det, 1.0)
        s = o[i] - v
        u = np.einsum("ij,ij->i", s, p) * inv
        q = np.cross(s, a)
        vv = (q @ dirs[i]) * inv
        t = np.einsum("ij,ij->i", b, q) * inv
        hit = ok & (u >= 0) & (vv >= 0) & (u + vv <= 1) & (t > 0)
        if hit.any():
            out[i] = (t[hit] * (dirs[i] @ cam.forward)).min()
    return out


def map_fragments(plan, batches):
    """(tile-major sample key, depth) of every sample a map emitted, from
    fragment records or from tile blocks."""
    if plan.shuffle == "fragments":
        return (np.concatenate([b.keys for b in batches]),
                np.concatenate([b.values["depth"] for b in batches]))
    keys, depth = [], []
    for b in batches:
        tiles, data, offsets = unpack_blobs(b)
        words = data.view(np.uint32)
        for i, tid in enumerate(tiles):
            local, layers = TB.decode_layers(words, offsets[i:i + 2] // 4)
            keys.append(np.uint64(tid) * np.uint64(plan.T ** 2) + local.astype(np.uint64))
            depth.append(layers[:, 0].copy().view(np.float32))
    return np.concatenate(keys), np.concatenate(depth)


@pytest.mark.parametrize("shuffle", ["tiles", "fragments"])
def test_bunny_depth_matches_brute_force_raycast(data_dir, shuffle):
    m = read_mesh(os.path.join(data_dir, "bunny_scan.ply"))
    tris = m.vertices[m.faces]
    b = np.array([m.vertices.min(0), m.vertices.max(0)])
    w, h = 48, 40
    cam = Camera.around(b, w, h, azimuth=30, elevation=15, zoom=1.3)
    job, plan = build_render_job(tris, "/tmp/unused.png", size=(w, h), camera=cam,
                                 shuffle=shuffle)
    mapper = FragmentMapper(plan)
    keys, dep = map_fragments(plan, list(mapper.add(tris)) + list(mapper.finish()))
    depth = np.full(w * h, np.inf)
    # ss = 1, single tile layout: decode keys to pixels
    tid, loc = keys // (plan.T ** 2), keys % (plan.T ** 2)
    x = (tid % plan.ntx) * plan.T + loc % plan.T
    y = (tid // plan.ntx) * plan.T + loc // plan.T
    depth[(y * w + x).astype(np.int64)] = dep
    ys, xs = np.mgrid[0:h, 0:w] + 0.5
    ref = _raycast_depth(cam, tris, xs.ravel(), ys.ravel())
    hit_r, hit_d = np.isfinite(ref), np.isfinite(depth)
    assert hit_r.sum() > 400
    assert (hit_r != hit_d).sum() <= 0.02 * hit_r.sum()  # silhouette samples
    both = hit_r & hit_d
    rel = np.abs(depth[both] - ref[both]) / ref[both]
    assert np.quantile(rel, 0.98) < 1e-4  # a few samples hit another layer at an edge
    assert np.median(rel) < 1e-5


def test_nan_and_inf_triangles_are_skipped_and_counted(tmp_path):
    good = np.array(img_quad(1, 1, 7, 7, 0, 8, 8), np.float32)
    bad = good.copy()
    bad[0, 1, 0] = np.nan
    bad[1, 2, 2] = np.inf
    a, _ = run_png(tmp_path, good, 8, 8, name="a.png")
    b, res = run_png(tmp_path, np.concatenate([bad, good]), 8, 8, name="b.png")
    np.testing.assert_array_equal(a, b)
    assert res.counters["triangles_skipped"] == 2


def test_empty_mesh_gives_background_image(tmp_path):
    """An empty mesh given in memory renders the background; an empty file is
    refused as simplify refuses it (issue 12: a blank picture hid the problem)."""
    p = str(tmp_path / "empty.soup")
    write_soup(p, np.empty((0, 3, 3), np.float32))
    with pytest.raises(InputError, match="empty.soup: the soup has no triangles"):
        render(p, str(tmp_path / "e.png"), size=(20, 10), engine="inline", background="white")
    assert not os.path.exists(tmp_path / "e.png")
    render(np.empty((0, 3, 3), np.float32), str(tmp_path / "e.png"), size=(20, 10),
           engine="inline", background="white")
    img = read_png(str(tmp_path / "e.png"))
    assert img.shape == (10, 20, 4) and (img == 255).all()
    render(Mesh(np.empty((0, 3), np.float32), np.empty((0, 3), np.int64)),
           str(tmp_path / "t.png"), size=(5, 5), engine="inline")
    assert (read_png(str(tmp_path / "t.png"))[..., 3] == 0).all()


def test_truncated_soup_is_a_clear_error(tmp_path):
    p = str(tmp_path / "t.soup")
    write_soup(p, np.zeros((4, 3, 3), np.float32))
    with open(p, "r+b") as f:
        f.truncate(4 * 36 - 10)
    with pytest.raises(InputError, match="t.soup.*whole number"):
        render(p, str(tmp_path / "o.png"), size=(8, 8), engine="inline")
    assert not os.path.exists(tmp_path / "o.png")


@pytest.mark.parametrize("kw, msg", [
    (dict(size=(10 ** 6, 10 ** 6)), "too large"),
    (dict(size=(40000, 40000)), "too large for one PNG"),
    (dict(size=(0, 5)), "positive"),
    (dict(supersample=0), "supersample"),
    (dict(effect="chrome"), "unknown effect"),
    (dict(opacity=1.5), "opacity"),
    (dict(colormap="rainbowz"), "unknown colormap"),
    (dict(zoom=-1), "zoom"),
])
def test_bad_options_are_input_errors(tmp_path, kw, msg):
    p = str(tmp_path / "s.soup")
    write_soup(p, np.zeros((1, 3, 3), np.float32))
    with pytest.raises(InputError, match=msg):
        render(p, str(tmp_path / "o.png"), engine="inline", **kw)


def test_bad_output_names(tmp_path):
    p = str(tmp_path / "s.soup")
    write_soup(p, np.zeros((1, 3, 3), np.float32))
    with pytest.raises(InputError, match=r"\.png or \.dzi"):
        render(p, str(tmp_path / "o.jpg"), engine="inline")
    with pytest.raises(InputError, match="does not exist"):
        render(p, str(tmp_path / "nodir" / "o.png"), engine="inline")


def test_cli_render_and_convert(tmp_path, data_dir, capsys):
    soup = str(tmp_path / "bunny.soup")
    assert cli(["convert", os.path.join(data_dir, "bunny_scan.ply"), "-o", soup]) == 0
    assert "99,785 triangles" in capsys.readouterr().out
    out = str(tmp_path / "b.png")
    assert cli(["render", soup, "-o", out, "--size", "64x48", "--engine", "inline",
                "--effect", "colormap-glass", "--colormap", "magma", "--azimuth", "20",
                "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "99,785 triangles" in text and os.path.exists(str(tmp_path / "b.png.report.json"))
    assert read_png(out).shape == (48, 64, 4)
    assert cli(["render", str(tmp_path / "missing.soup"), "-o", out]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing.soup: no such file" in err[0]
    assert cli(["render", soup, "-o", out, "--size", "1000000x1000000"]) == 2


def test_public_api_name():
    assert mrviz.render is render
    assert R.FRAG_DTYPE.itemsize == 8


def _uv_sphere(n=24):
    """A closed sphere, every face wound counter-clockwise seen from outside."""
    th = np.linspace(0, np.pi, n + 1)
    ph = np.linspace(0, 2 * np.pi, 2 * n + 1)
    p = np.stack([np.sin(th)[:, None] * np.cos(ph), np.cos(th)[:, None] + 0 * ph,
                  np.sin(th)[:, None] * np.sin(ph)], -1)
    tris = []
    for i in range(n):
        for j in range(2 * n):
            a, b, c, d = p[i, j], p[i + 1, j], p[i + 1, j + 1], p[i, j + 1]
            for t in ((a, b, c), (a, c, d)):
                t = np.array(t)
                cen = t.mean(0)
                if np.linalg.norm(np.cross(t[1] - t[0], t[2] - t[0])) < 1e-12:
                    continue
                if np.dot(np.cross(t[1] - t[0], t[2] - t[0]), cen) < 0:
                    t = t[[0, 2, 1]]
                tris.append(t)
    return np.array(tris, np.float32)


def test_back_face_culling_keeps_the_picture_of_a_closed_mesh(tmp_path):
    tris = _uv_sphere()
    kw = dict(size=(80, 60), azimuth=20, elevation=30, engine="inline")
    a = render(tris, str(tmp_path / "a.png"), **kw)
    b = render(tris, str(tmp_path / "b.png"), cull="back", **kw)
    np.testing.assert_array_equal(read_png(str(tmp_path / "a.png")),
                                  read_png(str(tmp_path / "b.png")))
    # about half the faces face away: far fewer fragments are even tested
    assert b.counters["fragments_generated"] < 0.75 * a.counters["fragments_generated"]
    render(tris, str(tmp_path / "c.png"), cull="front", **kw)  # only the inside: the far half
    assert (read_png(str(tmp_path / "c.png"))[..., 3] > 0).sum() > 0
    with pytest.raises(InputError, match="--cull"):
        render(tris, str(tmp_path / "d.png"), cull="sideways", **kw)


def test_auto_shuffle_sends_triangles_when_they_are_fewer_bytes_than_samples(tmp_path):
    """Two triangles filling a 3000^2 image: 9 M covered samples (~72 MB as
    tile blocks) against 2 triangles per tile: auto picks sort-first."""
    quad = np.array(img_quad(0, 0, 3000, 3000, 0, 3000, 3000), np.float32)
    res = render(quad, str(tmp_path / "q.png"), size=(3000, 3000), camera=pixel_camera(3000, 3000),
                 engine="inline", color=(10, 20, 30), background="white")
    assert res.report["render"]["shuffle"] == "triangles"
    est = res.report["render"]["estimated_shuffle_bytes"]
    assert est["sort_first"] < est["sort_last"]
    img = read_png(str(tmp_path / "q.png"))
    assert (img[..., :3] == (10, 20, 30)).all()
    assert res.counters["fragments_generated"] == 3000 * 3000


@pytest.mark.parametrize("k, bg", [(1, None), (1, (10, 200, 30)), (2, None), (3, (250, 5, 128))])
def test_opaque_pixels_equal_numpy_resolve_of_the_zbuffer(k, bg):
    """The fused z-buffer -> uint8 path gives numpy's premultiply, average and
    convert, for every colour byte, with and without a background."""
    rng = np.random.default_rng(k)
    th, tw = 16, 17
    stride = tw * k + 3  # a window wider than the tile's pixels
    n = th * k * stride
    zb = np.where(rng.random(n) < 0.6, rng.random(n), np.inf).astype(np.float32)
    cb = rng.integers(0, 1 << 32, n, dtype=np.uint64).astype(np.uint32)
    cb[:256] = np.arange(256, dtype=np.uint32) * 0x010101  # every byte value
    zb[:256] = 0.5
    c8 = cb.view(np.uint8).reshape(n, 4)[:, :3].astype(np.float64)
    cov = zb < np.inf
    pm = np.zeros((n, 4), np.float32)
    pm[cov, :3] = (c8[cov] / 255.0).astype(np.float32)
    pm[cov, 3] = 1.0
    img = pm.reshape(th * k, stride, 4)[:, :tw * k]
    ref = R.to_uint8_rgba(R.supersample_average(img, k), bg)
    got = R.opaque_pixels(zb, cb, stride, k, th, tw, np.asarray(bg or (0, 0, 0), np.float64),
                          bg is not None)
    np.testing.assert_array_equal(got, ref)


def _lattice_soup(tmp_path, n_side=4, per=2500, name="lattice.soup"):
    """Small clusters of triangles on an ``n_side^3`` lattice, cluster after
    cluster (a spatially coherent soup, as a tiled scan)."""
    rng = np.random.default_rng(11)
    parts = []
    for i in range(n_side ** 3):
        c = np.array([i % n_side, i // n_side % n_side, i // n_side ** 2], np.float32)
        parts.append(c + rng.normal(scale=0.18, size=(per, 1, 3))
                     + rng.normal(scale=0.03, size=(per, 3, 3)))
    tris = np.concatenate(parts).astype(np.float32)
    path = str(tmp_path / name)
    write_soup(path, tris)
    return path, tris


def _covered_tiles(png, tile):
    a = read_png(png)[..., 3] > 0
    h, w = a.shape
    return sum(bool(a[y:y + tile, x:x + tile].any())
               for y in range(0, h, tile) for x in range(0, w, tile))


def test_window_major_map_ships_one_block_per_tile_and_task(engine, tmp_path):
    """One partial image per map task: with the image in many windows and a
    task's split read in many chunks, each task ships one block per tile its
    triangles cover (counted from renders of each task's triangles alone), and
    the picture is the single-window render's."""
    src, tris = _lattice_soup(tmp_path)
    kw = dict(size=(120, 96), supersample=2, azimuth=30, elevation=20, tile=8,
              bounds=[tris.reshape(-1, 3).min(0), tris.reshape(-1, 3).max(0)])
    ref = str(tmp_path / "ref.png")
    render(src, ref, engine="inline", **kw)  # one window
    half = len(tris) // 2
    covered = 0
    for i, part in enumerate((tris[:half], tris[half:])):
        write_soup(str(tmp_path / f"half{i}.soup"), part)
        render(str(tmp_path / f"half{i}.soup"), str(tmp_path / f"half{i}.png"), engine="inline",
               **kw)
        covered += _covered_tiles(str(tmp_path / f"half{i}.png"), 8)
    out = str(tmp_path / "w.png")
    res = render(src, out, engine=engine, workers=2, split_bytes=36 * half,
                 memory=16 << 20, window_samples=16 * 16 * 6, shuffle="tiles", **kw)
    assert open(out, "rb").read() == open(ref, "rb").read()
    assert res.report["steps"][0]["maps"] == 2
    assert res.counters["tile_blocks_shuffled"] == covered


def test_default_splits_are_one_map_task_per_worker(tmp_path):
    src, tris = _lattice_soup(tmp_path, n_side=5, per=4000)  # 18 MB of soup
    from mrviz.job import PlanInfo

    job, _ = build_render_job(src, str(tmp_path / "o.png"), size=(64, 64))
    size = os.path.getsize(src)
    for workers in (1, 2, 3):
        splits = job.source.splits(PlanInfo(size, workers, 512 << 20, None, 64 << 20))
        assert len(splits) == workers
        assert [s.offset for s in splits] == [0] + list(np.cumsum([s.length for s in splits])[:-1])
        assert sum(s.length for s in splits) == size
        assert all(s.length % 36 == 0 for s in splits)


def test_unit_windows_hold_every_window_the_kernel_draws_into():
    """The footprint of a unit of triangles (its world box projected) is a
    superset of the windows its triangles cover, for triangles near and
    behind the eye and with non-finite coordinates (counted, drawn nowhere)."""
    from mrviz.kernels.footprint import unit_boxes

    rng = np.random.default_rng(5)
    c = np.repeat(rng.uniform(-1.5, 1.5, size=(500, 1, 3)), 8, axis=0)  # units of 8 close by
    tris = (c + rng.normal(scale=0.05, size=(4000, 3, 3))).astype(np.float32)
    tris[rng.choice(4000, 7, replace=False), 1, 2] = np.nan
    tris[rng.choice(4000, 3, replace=False), 0, 0] = np.inf
    tris[104:112] = np.nan  # a unit of 8 triangles with none finite
    eye_near = np.array([[0, 0, 3.2], [0.3, 0, 3.9], [0, 0.4, 3.0]], np.float32)
    tris[200] = eye_near  # crosses the near plane of a camera at z = 3.5
    bad = ~np.isfinite(tris).all(axis=(1, 2))
    cam = Camera(eye=(0, 0, 3.5), target=(0, 0, 0), up=(0, 1, 0), width=64, height=48,
                 near=0.1, far=10)
    _, plan = build_render_job(tris, "/tmp/unused.png", size=(64, 48), supersample=2,
                               camera=cam, tile=8, window_samples=16 * 16 * 2)
    m = FragmentMapper(plan)
    assert m.nwx * m.nwy > 4
    unit = 8
    lo, hi, nbad = unit_boxes(tris, unit)
    assert nbad == bad.sum()
    for u in (0, 12, 13, 25):
        good = tris[u * unit:(u + 1) * unit][~bad[u * unit:(u + 1) * unit]]
        if len(good):
            np.testing.assert_array_equal(lo[u], good.reshape(-1, 3).min(0))
            np.testing.assert_array_equal(hi[u], good.reshape(-1, 3).max(0))
    touch = m._unit_windows(tris, unit)
    assert m.skipped == bad.sum()
    assert not touch[104 // unit].any()
    assert touch[200 // unit].all()  # near-plane crossing: every window
    for u in range(len(touch)):
        zb, _, _, _ = R.zbuffer_window(tris[u * unit:(u + 1) * unit], plan.mvp, plan.W, plan.H,
                                       plan.shading)
        drawn = np.isfinite(zb).reshape(plan.H, plan.W)
        for w in range(m.nwx * m.nwy):
            _, win = m._window(w)
            if drawn[win[1]:win[3], win[0]:win[2]].any():
                assert touch[u, w], (u, w)
    assert touch.sum() < touch.size / 2  # and not every window for every unit
