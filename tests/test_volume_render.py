"""The volume render job: analytic pixels, brute-force references, method
agreement, engines and task counts, bad input."""

from __future__ import annotations

import json
import math
import os

import meshio
import numpy as np
import pytest
from volume_reference import render_grid, render_tets

from mrviz.api import volume_render
from mrviz.camera import Camera
from mrviz.cli import main as cli
from mrviz.errors import InputError
from mrviz.io.image import files_dir, read_dzi_descriptor, read_png
from mrviz.io.tetmesh import grid_to_tets, read_tetmesh
from mrviz.jobs.volume_render import build_volume_job
from mrviz.kernels import transfer as TF

KINDS = ["tets", "bricks", "rays", "voxel-faces"]


def face_on(w=16, h=16, ortho=True):
    """Looks down -z at the cube [0, 2]^3: pixel x covers world x in [x/4, (x+1)/4]."""
    return Camera(eye=(1, 1, 10), target=(1, 1, 0), up=(0, 1, 0), width=w, height=h,
                  ortho=ortho, ortho_height=4, fov=24, near=1, far=20)


def render(kind, values, tmp_path, name="o.png", **kw):
    out = str(tmp_path / name)
    kw.setdefault("engine", "inline")
    if kind == "tets":
        inp, method = grid_to_tets(values), None
    else:
        inp, method = values, {"voxel-faces": "faces"}.get(kind, kind)
    res = volume_render(inp, out, method=method, **kw)
    return read_png(out), res


def box_lengths(camera, lo, hi):
    """Chord lengths of the pixel-centre rays through the box (independent ray-box test)."""
    ys, xs = np.mgrid[0:camera.height, 0:camera.width]
    o, d = camera.ray(xs.ravel() + 0.5, ys.ravel() + 0.5)
    with np.errstate(divide="ignore", invalid="ignore"):
        ta = (np.asarray(lo) - o) / d
        tb = (np.asarray(hi) - o) / d
    t0 = np.nanmax(np.minimum(ta, tb), axis=1)
    t1 = np.nanmin(np.maximum(ta, tb), axis=1)
    return np.maximum(0.0, t1 - t0).reshape(camera.height, camera.width)


# --------------------------------------------------------------------------- analytic


@pytest.mark.parametrize("kind", KINDS)
def test_constant_cube_face_on_alpha_is_one_minus_exp_tau_l(kind, tmp_path):
    sigma, color = 0.4, (1.0, 0.6, 0.2)
    img, res = render(kind, np.full((3, 3, 3), 0.5), tmp_path, tf=TF.constant(color, sigma),
                      size=(16, 16), camera=face_on())
    inside = np.zeros((16, 16), bool)
    inside[4:12, 4:12] = True  # world [0, 2] -> pixels 4..11
    want = round(255 * (1 - math.exp(-sigma * 2.0)))
    assert (img[..., 3][inside] == want).all()
    assert (img[..., 3][~inside] == 0).all()
    assert (np.abs(img[inside][:, :3].astype(int) - [255, 153, 51]) <= 1).all()


@pytest.mark.parametrize("kind", ["tets", "bricks", "rays"])
def test_constant_cube_in_perspective_follows_each_rays_chord(kind, tmp_path):
    sigma = 0.7
    cam = face_on(24, 24, ortho=False)
    img, _ = render(kind, np.full((3, 3, 3), 1.0), tmp_path, tf=TF.constant((1, 1, 1), sigma),
                    size=(24, 24), camera=cam)
    length = box_lengths(cam, (0, 0, 0), (2, 2, 2))
    want = np.rint(255 * (1 - np.exp(-sigma * length)))
    hit = length > 0
    assert hit.sum() > 100
    assert (np.abs(img[..., 3].astype(int) - want) <= 1)[hit].all()
    assert (img[..., 3][~hit] == 0).all()


@pytest.mark.parametrize("kind", KINDS)
def test_linear_ramp_along_the_ray_gives_the_linear_closed_form(kind, tmp_path):
    # s = z: the ray enters at z = 2 (s = 2, white) and leaves at z = 0 (s = 0, black);
    # with constant sigma: C = (1 - T) - ((1 - T) / (sigma L) - T), alpha = 1 - T
    z = np.arange(3.0)[:, None, None] * np.ones((3, 3, 3))
    sigma, length = 0.9, 2.0
    tf = TF.from_points([[0, 0, 0, 0, sigma], [2, 1, 1, 1, sigma]])
    img, _ = render(kind, z, tmp_path, tf=tf, size=(16, 16), camera=face_on())
    tr = math.exp(-sigma * length)
    premult = (1 - tr) - ((1 - tr) / (sigma * length) - tr)
    px = img[4:12, 4:12].reshape(-1, 4).astype(int)
    assert (px[:, 3] == round(255 * (1 - tr))).all()
    assert (np.abs(px[:, :3] - 255 * premult / (1 - tr)) <= 1).all()


@pytest.mark.parametrize("kind", ["tets", "bricks", "rays"])
def test_supersampled_edge_pixels_average_their_samples(kind, tmp_path):
    # shift the view by half a pixel: the cube's left and bottom edges cut pixel
    # columns / rows in half, so with 2 x 2 samples half of each edge pixel is covered
    sigma = 0.5
    cam = Camera(eye=(1.125, 0.875, 10), target=(1.125, 0.875, 0), up=(0, 1, 0), width=16,
                 height=16, ortho=True, ortho_height=4, near=1, far=20)
    img, _ = render(kind, np.full((3, 3, 3), 0.5), tmp_path, tf=TF.constant((1, 1, 1), sigma),
                    size=(16, 16), supersample=2, camera=cam)
    a = 1 - math.exp(-sigma * 2.0)
    alpha = img[..., 3].astype(int)
    full, half, quarter = round(255 * a), round(255 * a / 2), round(255 * a / 4)
    # world x and y in [0, 2] -> image x and y in [3.5, 11.5]
    assert (np.abs(alpha[4:11, 4:11] - full) <= 1).all()
    for edge in (alpha[4:11, 3], alpha[4:11, 11], alpha[3, 4:11], alpha[11, 4:11]):
        assert (np.abs(edge - half) <= 1).all()
    for corner in (alpha[3, 3], alpha[3, 11], alpha[11, 3], alpha[11, 11]):
        assert abs(corner - quarter) <= 1
    assert alpha[:3].max() == 0 and alpha[:, :3].max() == 0
    assert alpha[12:].max() == 0 and alpha[:, 12:].max() == 0


# --------------------------------------------------------------------------- references


def _tf_res(tf, data_range, bounds):
    return tf.resolve(data_range, float(np.linalg.norm(bounds[1] - bounds[0])))


def test_reactor_matches_a_brute_force_ray_march(data_dir, tmp_path):
    """Tolerance: 3/255 per channel at any pixel, 0.5/255 on average (the
    reference's midpoint rule at ~0.01 world-unit steps differs from the
    exact integration by about 1/255 at most here)."""
    m = read_tetmesh(os.path.join(data_dir, "reactor_tets.vtu"), "Temp")
    tf = TF.preset("viridis")
    out = str(tmp_path / "reactor.png")
    opts = dict(tf=tf, size=(16, 12), azimuth=30, elevation=25, background="black")
    volume_render(m, out, engine="inline", **opts)
    _, plan = build_volume_job(m, out, **opts)
    res = _tf_res(tf, (m.scalar.min(), m.scalar.max()), m.bounds)
    ref = render_tets(plan.camera, m.points, m.tets, m.scalar, res, m.bounds, n=2000)
    diff = np.abs(read_png(out)[..., :3] / 255.0 - np.clip(ref[..., :3], 0, 1)) * 255
    assert ref[..., 3].max() > 0.5  # a real test: parts of the image are far from empty
    assert diff.max() <= 3.0 and diff.mean() <= 0.5


def smooth_field():
    z, y, x = np.mgrid[0:8, 0:9, 0:10].astype(float)
    return np.sin(x / 3.0) * np.cos(y / 4.0) + z / 8.0


SMOOTH_TF = TF.from_points([[-1, 0.1, 0.2, 0.9, 0.05], [0, 0.9, 0.9, 0.2, 0.4],
                            [1, 1, 0.2, 0.1, 0.8], [2, 1, 1, 1, 0.1]])


@pytest.mark.parametrize("method", ["bricks", "rays", "faces"])
def test_grid_matches_a_trilinear_ray_march(method, tmp_path):
    """Tolerance 3/255 per channel, 0.5/255 on average (bricks: trilinear at
    half-voxel steps; faces: the scalar taken linear between a voxel's faces)."""
    v = smooth_field()
    out = str(tmp_path / "g.png")
    opts = dict(tf=SMOOTH_TF, size=(20, 16), azimuth=30, elevation=25, background="black")
    volume_render(v, out, method=method, brick=4, engine="inline", **opts)
    _, plan = build_volume_job(v, out, **opts)
    b = np.array([[0, 0, 0], [9, 8, 7]], float)
    ref = render_grid(plan.camera, v, SMOOTH_TF.resolve(None, 1.0), b, n=2000)
    diff = np.abs(read_png(out)[..., :3] / 255.0 - np.clip(ref[..., :3], 0, 1)) * 255
    assert ref[..., 3].max() > 0.5
    assert diff.max() <= 3.0 and diff.mean() <= 0.5


def test_tets_of_voxels_and_the_structured_renderers_agree(tmp_path):
    # a linear field: all three are exact, so they agree to rounding
    z, y, x = np.mgrid[0:5, 0:6, 0:7].astype(float)
    lin = 0.3 * x - 0.2 * y + 0.25 * z
    tf = TF.from_points([[-1, 0, 0, 1, 0.1], [0.5, 0, 1, 0, 0.6], [2.5, 1, 0, 0, 0.3]])
    opts = dict(size=(24, 18), azimuth=40, elevation=30)
    imgs = {k: render(k, lin, tmp_path, f"{k}.png", tf=tf, brick=3, **opts)[0].astype(int)
            for k in KINDS}
    assert imgs["tets"][..., 3].max() > 100
    for k in ("bricks", "rays", "voxel-faces"):
        assert np.abs(imgs[k] - imgs["tets"]).max() <= 1
    # a smooth field: linear-in-tets vs trilinear differ a little
    v = smooth_field()
    a = render("tets", v, tmp_path, "t2.png", tf=SMOOTH_TF, **opts)[0].astype(int)
    b = render("bricks", v, tmp_path, "b2.png", tf=SMOOTH_TF, brick=4, **opts)[0].astype(int)
    assert np.abs(a - b).max() <= 4 and np.abs(a - b).mean() <= 0.5


# --------------------------------------------------------------------------- engines, tasks


def test_same_bytes_on_every_engine(engine, data_dir, tmp_path):
    from mrviz.io.tets import write_tets

    m = read_tetmesh(os.path.join(data_dir, "reactor_tets.vtu"), "Temp")
    grid = smooth_field()
    kd = str(tmp_path / "reactor.tets")
    write_tets(m, kd, 8000)
    for name, inp, kw in [("tets", m, {"faces_per_split": 50000, "method": "faces"}),
                          ("cells", kd, {}), ("mesh-cells", m, {}),
                          ("bricks", grid, {"brick": 4, "layers_per_split": 4,
                                            "method": "bricks"}),
                          ("rays", grid, {"method": "rays"})]:
        ref = str(tmp_path / f"{name}_inline.png")
        out = str(tmp_path / f"{name}_{engine}.png")
        opts = dict(size=(24, 16), azimuth=20, elevation=15, reducers=2, **kw)
        volume_render(inp, ref, engine="inline", **opts)
        volume_render(inp, out, engine=engine, workers=2, **opts)
        with open(ref, "rb") as f1, open(out, "rb") as f2:
            assert f1.read() == f2.read(), name


def test_same_image_for_one_and_many_tasks(data_dir, tmp_path):
    m = read_tetmesh(os.path.join(data_dir, "reactor_tets.vtu"), "Temp")
    opts = dict(size=(24, 16), azimuth=-30, elevation=10, engine="inline")
    a, ra = str(tmp_path / "a.png"), str(tmp_path / "b.png")
    volume_render(m, a, faces_per_split=1 << 20, reducers=1, method="faces", **opts)
    volume_render(m, ra, faces_per_split=3000, reducers=4, tile=8, method="faces", **opts)
    assert (read_png(a) == read_png(ra)).all()
    v = smooth_field()
    b1, b2, b3 = (str(tmp_path / f"g{i}.png") for i in range(3))
    volume_render(v, b1, brick=2, layers_per_split=100, reducers=1, **opts)
    volume_render(v, b2, brick=2, layers_per_split=2, reducers=3, tile=8, **opts)
    assert (read_png(b1) == read_png(b2)).all()
    # another brick size is another decomposition: same image up to rounding
    volume_render(v, b3, brick=5, **opts)
    assert np.abs(read_png(b1).astype(int) - read_png(b3).astype(int)).max() <= 1


# --------------------------------------------------------------------------- fast grid paths


TENT = TF.preset("tent")


@pytest.mark.parametrize("tf,scale,lookup", [(SMOOTH_TF, 1, "bilinear"), (TENT, 1, "bilinear"),
                                             (TF.preset("viridis"), 6, "nearest")],
                         ids=["smooth", "tent", "viridis-fine"])
def test_pre_integrated_table_agrees_with_the_exact_integrator(tf, scale, lookup, tmp_path):
    """The oracle is today's exact integrator on the same samples: within 1/255
    (steep transfer functions at coarse steps read the table bilinearly, smooth
    ones at fine steps at the nearest nodes)."""
    v = smooth_field()
    if scale > 1:  # a finer grid of the same field: small opacity per step
        z, y, x = np.mgrid[0:8 * scale, 0:9 * scale, 0:10 * scale].astype(float) / scale
        v = np.sin(x / 3.0) * np.cos(y / 4.0) + z / 8.0
    opts = dict(tf=tf, size=(40, 32), azimuth=30, elevation=25, background="black",
                engine="inline", method="rays")
    a, b = str(tmp_path / "table.png"), str(tmp_path / "exact.png")
    ra = volume_render(v, a, **opts)
    rb = volume_render(v, b, exact=True, **opts)
    assert ra.report["volume_render"]["integration"].startswith(
        f"pre-integrated table, {lookup}")
    assert rb.report["volume_render"]["integration"] == "exact"
    ia, ib = read_png(a).astype(int), read_png(b).astype(int)
    assert ib[..., :3].max() > 100
    assert np.abs(ia - ib).max() <= 1


def hollow_field(n=64, radius=6.0):
    """Zero but for a ball of radius ``radius`` in the middle of the cube
    0..n-1 (rising to 1 inside): most 8^3 blocks and their neighbours are empty."""
    z, y, x = np.mgrid[0:n, 0:n, 0:n].astype(float)
    r = np.sqrt((x - n / 2) ** 2 + (y - n / 2) ** 2 + (z - n / 2) ** 2)
    return np.clip((radius - r) / 2.0, 0.0, 1.0)


HOLLOW_TF = TF.from_points([[0, 1, 1, 1, 0.0], [0.2, 1, 1, 1, 0.0], [1, 1, 0.5, 0.2, 0.6]])


@pytest.mark.parametrize("method", ["rays", "bricks"])
def test_empty_space_is_skipped_and_the_image_is_the_reference(method, tmp_path):
    v = hollow_field()
    out = str(tmp_path / "h.png")
    opts = dict(tf=HOLLOW_TF, size=(24, 24), azimuth=20, elevation=10, background="black")
    res = volume_render(v, out, method=method, brick=4, engine="inline", **opts)
    _, plan = build_volume_job(v, out, **opts)
    n = v.shape[0]
    ref = render_grid(plan.camera, v, HOLLOW_TF.resolve(None, 1.0), np.array([[0] * 3,
                                                                                [n - 1] * 3]))
    diff = np.abs(read_png(out)[..., :3] / 255.0 - np.clip(ref[..., :3], 0, 1)) * 255
    assert ref[..., 3].max() > 0.5
    assert diff.max() <= 3.0 and diff.mean() <= 0.5
    # samples taken: far fewer than the rays' chords through the whole box need
    chords = box_lengths(plan.camera, (0, 0, 0), (n - 1,) * 3).sum()
    c = res.counters
    assert c["ray_samples"] < 0.5 * chords / plan.step
    est = res.report["volume_render"]["estimate"] if method == "bricks" else c
    assert 0 < est["blocks_transparent"] < est["blocks"]
    if method == "bricks":  # wholly transparent bricks are never read
        assert c["bricks_empty"] > 0


def test_skipping_empty_space_changes_nothing(tmp_path):
    """Exact integration with and without the empty-block flags: the segments a
    ray skips are exactly empty, so the pixels agree to rounding."""
    from mrviz.kernels import raycast

    v = hollow_field()
    out = str(tmp_path / "s.png")
    _, plan = build_volume_job(v, out, tf=HOLLOW_TF, size=(64, 64), azimuth=20, elevation=10)
    n = v.shape[0]
    g = plan.camera
    cam = plan.cam
    flat = np.ascontiguousarray(v).reshape(-1)
    res = HOLLOW_TF.resolve((0.0, 1.0), 1.0)
    from mrviz.kernels.preintegrate import build_table

    t = build_table(res.xs, res.rgb, res.sigma, 0.5)
    rects = np.array([[0, 64, 0, 64]], np.int64)
    args = (flat, n, n, n, 1.0, 0.0, cam, np.arange(3), np.ones(3), np.zeros(3), rects, 8, 3,
            g.width, g.height, 0.5, t.table.reshape(-1), t.table.shape[0], t.lo, t.inv_h,
            False, True, res.xs, res.rgb, res.sigma, 1e-9)
    nb = -(-(n - 1) // 8)
    keys_all, rgba_all, taken_all = raycast.cast_rays(*args, np.ones(nb ** 3, np.uint8),
                                                      nb, nb, nb, 8)
    from mrviz.jobs.volume_render import scan_samples
    from mrviz.kernels.preintegrate import opaque_cells

    bmin, bmax, _ = scan_samples(np.asarray(v), 1.0, 0.0, 8)
    flags = opaque_cells(bmin, bmax, res.xs, res.rgb, res.sigma)
    assert 0 < (flags == 0).sum() < flags.size
    keys, rgba, taken = raycast.cast_rays(*args, flags.reshape(-1), nb, nb, nb, 8)
    assert taken < 0.7 * taken_all
    a = dict(zip(keys_all.tolist(), rgba_all.tolist(), strict=True))
    b = dict(zip(keys.tolist(), rgba.tolist(), strict=True))
    assert len(a) > 20 and set(a) == set(b)
    assert max(abs(x - y) for k in a for x, y in zip(a[k], b[k], strict=True)) < 1e-6


@pytest.mark.parametrize("method", ["rays", "bricks"])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_voxels_are_transparent(method, bad, tmp_path):
    """A plane of NaN (or inf) across a constant cube, face on: the samples whose
    cell touches it (z in [k0 - 1, k0 + 1)) are not finite, and every segment
    that touches one is transparent, so each ray loses the 2.5 voxels between
    the finite samples at z = k0 + 1 and k0 - 1.5 (half-voxel steps)."""
    sigma, nz, k0 = 0.3, 9, 4
    v = np.full((nz, 3, 3), 0.5)
    v[k0] = bad
    cam = Camera(eye=(1, 1, 20), target=(1, 1, 0), up=(0, 1, 0), width=16, height=16,
                 ortho=True, ortho_height=4, near=1, far=40)
    img, res = render(method, v, tmp_path, tf=TF.constant((1, 1, 1), sigma), size=(16, 16),
                      camera=cam, brick=4)
    want = round(255 * (1 - math.exp(-sigma * (nz - 1 - 2.5))))
    assert (np.abs(img[4:12, 4:12, 3].astype(int) - want) <= 1).all()
    if method == "rays":
        assert res.counters["nonfinite_samples"] == 9


def test_threads_give_the_same_bytes(tmp_path):
    v = smooth_field()
    opts = dict(tf=SMOOTH_TF, size=(40, 36), azimuth=30, elevation=25, engine="inline",
                method="rays")
    a, b = str(tmp_path / "a.png"), str(tmp_path / "b.png")
    volume_render(v, a, workers=1, **opts)
    volume_render(v, b, workers=2, **opts)
    with open(a, "rb") as f1, open(b, "rb") as f2:
        assert f1.read() == f2.read()


def test_rays_end_early_once_opaque(tmp_path):
    # a dense constant cube: every ray stops after ~ln(1/TMIN)/sigma of its chord
    sigma = 40.0
    res = volume_render(np.full((33, 33, 33), 1.0), str(tmp_path / "d.png"),
                        tf=TF.constant((1, 1, 1), sigma), size=(16, 16), method="rays",
                        camera=Camera(eye=(16, 16, 100), target=(16, 16, 0), up=(0, 1, 0),
                                      width=16, height=16, ortho=True, ortho_height=64,
                                      near=1, far=200), engine="inline")
    c = res.counters
    # 8 x 8 rays see the cube; each needs ln(1e4) / 40 / 0.5 ~ 0.5 samples, not 64
    assert c["rays"] == 256 and c["ray_samples"] <= 64 * 3


def test_the_report_says_which_split_and_why(tmp_path):
    v = smooth_field()
    out = str(tmp_path / "c.png")
    r = volume_render(v, out, size=(16, 16), engine="inline")
    vr = r.report["volume_render"]
    assert vr["method"] == "rays" and "image space" in vr["method_choice"]
    # the rule: image space while the volume is at most RAYS_MAX_BUDGETS task budgets
    from mrviz.jobs.volume_render import RAYS_MAX_BUDGETS, GridVolume, _choose_method, _Input

    g = GridVolume((512, 512, 512), (1, 1, 1), (0, 0, 0), (0, 1, 2))
    budget = int(512**3 * 4 / RAYS_MAX_BUDGETS)
    assert _choose_method(_Input("grid", grid=g), budget)[0] == "rays"
    method, why = _choose_method(_Input("grid", grid=g), budget - 1)
    assert method == "bricks" and "sort-last" in why


def test_dzi_output_holds_the_same_pixels_as_png(tmp_path):
    v = smooth_field()
    png, dzi = str(tmp_path / "v.png"), str(tmp_path / "v.dzi")
    opts = dict(tf=SMOOTH_TF, size=(300, 200), brick=4, engine="inline", background="white")
    volume_render(v, png, **opts)
    volume_render(v, dzi, **opts)
    d = read_dzi_descriptor(dzi)
    assert (d["width"], d["height"]) == (300, 200)
    top = os.path.join(files_dir(dzi), "9")  # ceil(log2(300))
    tile = read_png(os.path.join(top, "0_0.png"))
    assert (tile[..., :3] == read_png(png)[:256, :256, :3]).all()


# --------------------------------------------------------------------------- bad input


def test_bad_input_is_one_clear_input_error(data_dir, tmp_path):
    reactor = os.path.join(data_dir, "reactor_tets.vtu")
    out = str(tmp_path / "o.png")
    with pytest.raises(InputError, match="no point scalar named 'Tmp'.*Pres, Temp, V"):
        volume_render(reactor, out, scalar="Tmp", engine="inline")
    tri = str(tmp_path / "tri.vtu")
    meshio.write(tri, meshio.Mesh(np.eye(3), [("triangle", np.array([[0, 1, 2]]))],
                                  point_data={"s": np.zeros(3)}))
    with pytest.raises(InputError, match="no tetrahedra"):
        volume_render(tri, out, scalar="s", engine="inline")
    bad_tf = tmp_path / "tf.json"
    bad_tf.write_text(json.dumps({"points": [[1, 0, 0, 0, 1], [0, 0, 0, 0, 1]]}))
    with pytest.raises(InputError, match=r"--tf: .*tf.json: scalar positions must be ascending"):
        volume_render(reactor, out, scalar="Temp", tf=str(bad_tf), engine="inline")
    with pytest.raises(InputError, match="unknown transfer function preset"):
        volume_render(reactor, out, scalar="Temp", tf="rainbow", engine="inline")
    with pytest.raises(InputError, match="no finite sample"):
        volume_render(np.full((3, 4, 5), np.nan), out, engine="inline")
    above = TF.from_points([[10, 1, 1, 1, 0.0], [11, 1, 1, 1, 2.0]])  # data are about -1..2
    with pytest.raises(InputError, match="no opacity over the data's range"):
        volume_render(smooth_field(), out, tf=above, engine="inline")
    with pytest.raises(InputError, match="bricks method needs a structured volume"):
        volume_render(reactor, out, scalar="Temp", method="bricks", engine="inline")
    with pytest.raises(InputError, match="must end in .png or .dzi"):
        volume_render(reactor, str(tmp_path / "o.jpg"), scalar="Temp", engine="inline")
    with pytest.raises(InputError, match="at least 2 samples"):
        volume_render(np.zeros((1, 4, 4)), out, engine="inline")


def test_cli_renders_and_reports_user_errors(data_dir, tmp_path, capsys):
    reactor = os.path.join(data_dir, "reactor_tets.vtu")
    out = str(tmp_path / "r.png")
    assert cli(["volume-render", reactor, "--scalar", "Temp", "--tf", "magma", "-o", out,
                "--size", "16x12", "--engine", "inline", "--no-progress"]) == 0
    assert read_png(out).shape == (12, 16, 4)
    assert "wrote" in capsys.readouterr().out
    assert cli(["volume-render", reactor, "--scalar", "Nope", "-o", out, "--engine",
                "inline"]) == 2
    err = capsys.readouterr().err
    assert "no point scalar named 'Nope'" in err and "Temp" in err and "Traceback" not in err
    npy = str(tmp_path / "v.npy")
    np.save(npy, smooth_field().astype(np.float32))
    assert cli(["volume-render", npy, "-o", out, "--size", "16x12", "--engine", "inline",
                "--method", "faces", "--no-progress"]) == 0


def test_a_volume_file_is_read_through_a_memory_map_with_the_same_bytes(tmp_path):
    v = smooth_field().astype(np.float32)
    npy = str(tmp_path / "v.npy")
    np.save(npy, v)
    opts = dict(tf=SMOOTH_TF, size=(24, 20), azimuth=30, elevation=25, engine="inline")
    for method in ("rays", "bricks"):
        a, b = str(tmp_path / f"a_{method}.png"), str(tmp_path / f"b_{method}.png")
        volume_render(v, a, method=method, brick=4, **opts)
        volume_render(npy, b, method=method, brick=4, **opts)
        assert (read_png(a) == read_png(b)).all(), method


# --------------------------------------------------------------------------- .tets, cells


def _reactor_tets(data_dir, tmp_path, leaf_cells):
    from mrviz.io.tets import write_tets

    m = read_tetmesh(os.path.join(data_dir, "reactor_tets.vtu"), "Temp")
    path = str(tmp_path / f"reactor_{leaf_cells}.tets")
    write_tets(m, path, leaf_cells)
    return m, path


def test_cells_of_kd_leaves_give_the_faces_oracles_image(data_dir, tmp_path):
    """Leaves of 4000 cells: many rays cross split planes with cells straddling
    them; the partials and passed-through fragments still give the exact image."""
    m, path = _reactor_tets(data_dir, tmp_path, 4000)
    # a fixed transfer function: the default (auto) is placed on the histogram of the
    # points, which a .tets stores once per leaf that uses them
    opts = dict(size=(64, 48), azimuth=30, elevation=25, background="black", engine="inline",
                tf="viridis")
    a, b = str(tmp_path / "faces.png"), str(tmp_path / "cells.png")
    volume_render(m, a, method="faces", **opts)
    res = volume_render(path, b, **opts)
    assert res.report["volume_render"]["method"] == "cells"
    c = res.counters
    assert c["fragments_passed"] > 0 and c["partials"] > 0
    assert c["fragments_shuffled"] < c["fragments_generated"] / 2
    ia, ib = read_png(a).astype(int), read_png(b).astype(int)
    assert ia[..., :3].max() > 60
    assert np.abs(ia - ib).max() <= 1


def test_cells_match_a_brute_force_ray_march(data_dir, tmp_path):
    m, path = _reactor_tets(data_dir, tmp_path, 6000)
    tf = TF.preset("viridis")
    out = str(tmp_path / "c.png")
    opts = dict(tf=tf, size=(16, 12), azimuth=30, elevation=25, background="black")
    volume_render(path, out, engine="inline", **opts)
    _, plan = build_volume_job(path, out, **opts)
    res = _tf_res(tf, (m.scalar.min(), m.scalar.max()), m.bounds)
    ref = render_tets(plan.camera, m.points, m.tets, m.scalar, res, m.bounds, n=2000)
    diff = np.abs(read_png(out)[..., :3] / 255.0 - np.clip(ref[..., :3], 0, 1)) * 255
    assert ref[..., 3].max() > 0.5
    assert diff.max() <= 3.0 and diff.mean() <= 0.5


def test_box_leaves_written_one_at_a_time_render_like_one_mesh(tmp_path):
    # a grid's tets written leaf by leaf as sub-boxes (faces shared on the planes)
    from mrviz.io.tets import TetsWriter

    v = smooth_field()
    whole = grid_to_tets(v)
    w = TetsWriter(str(tmp_path / "boxes.tets"), "values")
    nz, ny, nx = v.shape
    for k0 in (0, 4):
        for i0 in (0, 5):
            sub = v[k0:min(nz, k0 + 5), :, i0:min(nx, i0 + 6)]
            t = grid_to_tets(sub, origin=(i0, 0, k0))
            kk, jj, ii = np.meshgrid(np.arange(sub.shape[0]) + k0, np.arange(ny),
                                     np.arange(sub.shape[2]) + i0, indexing="ij")
            gid = ((kk * ny + jj) * nx + ii).ravel()
            assert (np.diff(gid) > 0).all()  # ascending global order, as the format wants
            w.add_leaf(t.points, t.scalar, t.tets)
    w.close()
    opts = dict(tf=SMOOTH_TF, size=(40, 32), azimuth=35, elevation=20, engine="inline")
    a, b = str(tmp_path / "whole.png"), str(tmp_path / "boxes.png")
    volume_render(whole, a, method="faces", **opts)
    res = volume_render(str(tmp_path / "boxes.tets"), b, **opts)
    assert res.counters["cells"] == len(whole.tets)
    assert np.abs(read_png(a).astype(int) - read_png(b).astype(int)).max() <= 1


def test_a_small_memory_budget_cuts_leaves_into_windows_with_the_same_image(data_dir, tmp_path):
    _, path = _reactor_tets(data_dir, tmp_path, 1 << 20)
    opts = dict(size=(256, 192), azimuth=30, elevation=25, engine="inline")
    a, b = str(tmp_path / "big.png"), str(tmp_path / "small.png")
    ra = volume_render(path, a, **opts)
    rb = volume_render(path, b, memory=16 << 20, **opts)
    assert rb.counters["leaf_windows"] > ra.counters["leaf_windows"] >= 1
    assert (read_png(a) == read_png(b)).all()


def test_a_leaf_dealt_to_several_tasks_in_row_bands_gives_the_same_bytes(data_dir, tmp_path,
                                                                        monkeypatch):
    """One leaf (the whole reactor): with 2 workers its sample rows go to 8
    tasks in interleaved bands; the image is the one task's, byte for byte,
    and the stored faces are the ones tet_faces finds."""
    import mrviz.jobs.volume_render as VR
    from mrviz.io.tetmesh import tet_faces
    from mrviz.io.tets import open_tets

    m, path = _reactor_tets(data_dir, tmp_path, 1 << 20)
    tf = open_tets(path)
    f, c, _ = tf.leaf_faces(0)
    pts, _, tets = tf.leaf(0)
    f2, c2, _ = tet_faces(pts, tets)
    assert (f == f2).all() and (c == c2).all()
    opts = dict(size=(96, 80), azimuth=30, elevation=25, engine="inline", workers=2)
    a, b = str(tmp_path / "bands.png"), str(tmp_path / "one.png")
    ra = volume_render(path, a, **opts)
    monkeypatch.setattr(VR, "LEAF_TASKS_PER_WORKER", 0)
    rb = volume_render(path, b, **opts)
    assert ra.report["volume_render"]["estimate"]["tasks_per_leaf"] == 8
    assert rb.report["volume_render"]["estimate"]["tasks_per_leaf"] == 1
    assert ra.counters["cells"] == rb.counters["cells"] == len(m.tets)
    assert ra.counters["fragments_generated"] == rb.counters["fragments_generated"]
    assert read_png(b)[..., :3].max() > 60
    assert (read_png(a) == read_png(b)).all()


def test_a_mesh_file_renders_with_cells_in_memory_or_through_a_temporary_tets(
        data_dir, tmp_path, monkeypatch):
    """A .vtu goes straight to the cells method: k-d leaves in memory, or in a
    temporary .tets (removed after the job) when the mesh is larger than the
    task budget; both give the faces oracle's image."""
    reactor = os.path.join(data_dir, "reactor_tets.vtu")
    opts = dict(scalar="Temp", size=(48, 40), azimuth=30, elevation=25, engine="inline",
                background="black")
    names = [str(tmp_path / f"{k}.png") for k in ("faces", "mem", "disk")]
    volume_render(reactor, names[0], method="faces", **opts)
    rm = volume_render(reactor, names[1], **opts)
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    import mrviz.jobs.volume_render as VR

    monkeypatch.setattr(VR, "_mesh_bytes", lambda mesh: 1 << 40)  # larger than any budget
    rd = volume_render(reactor, names[2], tmp_dir=str(scratch), **opts)
    assert rm.report["volume_render"]["method"] == rd.report["volume_render"]["method"] == "cells"
    assert "in memory" in rm.report["volume_render"]["method_choice"]
    assert "temporary .tets" in rd.report["volume_render"]["method_choice"]
    assert list(scratch.iterdir()) == []
    ref = read_png(names[0]).astype(int)
    assert ref[..., :3].max() > 60
    for n in names[1:]:
        assert np.abs(read_png(n).astype(int) - ref).max() <= 1


def test_tets_bad_input_is_one_clear_error(tmp_path):
    from mrviz.io.tets import open_tets

    with pytest.raises(InputError, match="no such .tets directory"):
        open_tets(str(tmp_path / "none.tets"))
    d = tmp_path / "bad.tets"
    d.mkdir()
    (d / "header.json").write_text("{\"format\": \"other\"}")
    with pytest.raises(InputError, match="not a .tets header"):
        volume_render(str(d), str(tmp_path / "o.png"), engine="inline")
    with pytest.raises(InputError, match="cells method renders tetrahedral meshes"):
        volume_render(smooth_field(), str(tmp_path / "o.png"), method="cells", engine="inline")
