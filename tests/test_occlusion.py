"""Occlusion culling of triangle groups (kernels/raster_occlusion.py, raster.zbuffer_groups).

The truth is the plain z-buffer of every triangle (raster.zbuffer_window): the
culled draw must give the same depth and colour bytes and the same count of
non-finite triangles, while skipping a good share of a scene built to hide
most of its triangles (so the culling path is the one tested).
"""

from __future__ import annotations

import numpy as np
import pytest

from mrviz.camera import Camera
from mrviz.kernels import raster as R
from mrviz.kernels import raster_occlusion as O

W, H = 96, 64


def _blobs(rng, n_blobs, per, centre_lo, centre_hi, radius):
    """Small random triangles in compact clusters (groups get small boxes)."""
    c = rng.uniform(centre_lo, centre_hi, (n_blobs, 1, 1, 3))
    v = c + rng.normal(0.0, radius, (n_blobs, per, 3, 3))
    return v.reshape(-1, 3, 3).astype(np.float32)


def _scene(seed):
    """A wall near the eye hiding most of many small triangles behind it; some in
    front of it and beside it; triangles through the near plane and behind the
    eye; large ones; out of the window; non-finite; degenerate."""
    rng = np.random.default_rng(seed)
    # the wall leaves the left of the image open, where more triangles show
    wall = np.array([[(-1.5, -20, 4), (20, -20, 4), (20, 20, 4)],
                     [(-1.5, -20, 4), (20, 20, 4), (-1.5, 20, 4)]], np.float32)
    behind = _blobs(rng, 60, 40, (0, -3, 6), (4, 3, 14), 0.15)
    beside = _blobs(rng, 10, 40, (-8, -3, 10), (-5, 3, 14), 0.15)
    # groups half behind the wall's edge (x / z = -0.375 from the eye), half beside it
    edge = _blobs(rng, 40, 40, (0, -3, 6), (0, 3, 14), 0.1)
    edge[..., 0] += (-0.375 * edge[..., 2].mean(axis=1, keepdims=True)
                     + rng.uniform(-0.2, 0.2, (len(edge), 1))).astype(np.float32)
    front = _blobs(rng, 6, 20, (-1, -1, 2), (1, 1, 3.5), 0.1)
    through = rng.uniform(-3, 3, (20, 3, 3)).astype(np.float32)  # crosses z = 0 (the eye)
    large = rng.uniform(-8, 8, (6, 3, 3)).astype(np.float32)
    large[..., 2] = rng.uniform(5, 20, (6, 3))
    outside = _blobs(rng, 4, 30, (40, 40, 8), (60, 60, 9), 0.2)
    bad = rng.uniform(0, 1, (5, 3, 3)).astype(np.float32) + np.float32(8)
    bad[0, 1, 2] = np.nan
    bad[1, 0, 0] = np.inf
    bad[2, 2, 1] = -np.inf
    degen = np.repeat(behind[:3, :1], 3, axis=1)
    tris = np.concatenate([behind, beside, edge, wall, front, through, large, outside, bad, degen])
    return tris[rng.permutation(len(tris))]


def _normals(tris, seed):
    rng = np.random.default_rng(seed)
    n = rng.normal(size=tris.shape).astype(np.float32)
    n[::7] = 0.0  # zero vertex normals fall back to the face normal
    return n


CAMERAS = {
    "perspective": Camera(eye=(0, 0, 0), target=(0, 0, 10), up=(0, 1, 0), width=W, height=H,
                          fov=60, near=0.5, far=40),
    "orthographic": Camera(eye=(0, 0, -1), target=(0, 0, 10), up=(0, 1, 0), width=W, height=H,
                           ortho=True, ortho_height=9.0, near=0.1, far=40),
    "oblique": Camera(eye=(9, 5, -3), target=(0, 0, 9), up=(0, 1, 0), width=W, height=H,
                      fov=50, near=0.5, far=60),
}


@pytest.mark.parametrize("cam", sorted(CAMERAS))
@pytest.mark.parametrize("normals", [False, True])
@pytest.mark.parametrize("cull", ["none", "back", "front"])
def test_culled_draw_has_the_plain_bytes(cam, normals, cull):
    cam = CAMERAS[cam]
    tris = _scene(1)
    vn = _normals(tris, 2) if normals else None
    sh = R.Shading(cam.eye, cam.forward, ortho=cam.ortho, ambient=0.2, cull=cull)
    mvp = cam.matrix()
    zr, cr, _, skipped = R.zbuffer_window(tris, mvp, W, H, sh, vn)
    groups = R.SpatialGroups(tris, vn)
    zb, cb, _, sk, culled = R.zbuffer_groups(groups, mvp, W, H, sh)
    assert np.isfinite(zr).sum() > 1000
    assert zb.tobytes() == zr.tobytes()
    assert cb.tobytes() == cr.tobytes()
    assert sk == skipped == 3
    if cam is CAMERAS["perspective"]:  # the wall hides most of the scene
        assert culled > 0.15 * len(tris)


def test_culling_against_what_the_buffer_already_holds_and_in_a_window():
    cam = CAMERAS["perspective"]
    tris = _scene(3)
    sh = R.Shading(cam.eye, cam.forward, ambient=0.3)
    mvp = cam.matrix()
    # the buffer already holds the first half (as a map task's earlier chunk); a window
    # that cuts the wall
    win = (10, 7, 81, 50)
    half = len(tris) // 2
    zr, cr, _, _ = R.zbuffer_window(tris[:half], mvp, W, H, sh, window=win)
    zb, cb = zr.copy(), cr.copy()
    R.zbuffer_window(tris[half:], mvp, W, H, sh, window=win, zb=zr, cb=cr)
    _, _, _, _, culled = R.zbuffer_groups(R.SpatialGroups(tris[half:]), mvp, W, H, sh,
                                          window=win, zb=zb, cb=cb)
    assert zb.tobytes() == zr.tobytes()
    assert cb.tobytes() == cr.tobytes()
    assert culled > 0.15 * (len(tris) - half)


def test_a_group_is_kept_when_any_of_its_triangles_can_win():
    # one group of far triangles, one of them reaching in front of the wall at a
    # corner: the group's box bound is nearer than the wall, so it is drawn
    cam = CAMERAS["orthographic"]
    sh = R.Shading(cam.eye, cam.forward, ortho=True, ambient=1.0)
    wall = np.array([[(-9, -9, 5), (9, -9, 5), (9, 9, 5)],
                     [(-9, -9, 5), (9, 9, 5), (-9, 9, 5)]], np.float32)
    rng = np.random.default_rng(5)
    far = (rng.uniform(-0.2, 0.2, (O.GROUP - 1, 3, 3)) + (1, 1, 8)).astype(np.float32)
    poke = np.array([[(0.5, 0.5, 8), (1.5, 0.5, 8), (1.0, 1.5, 2.0)]], np.float32)
    mvp = cam.matrix()
    zb = np.full(W * H, np.inf, np.float32)
    cb = np.zeros(W * H, np.uint32)
    R.zbuffer_window(wall, mvp, W, H, sh, zb=zb, cb=cb)
    zr, cr = zb.copy(), cb.copy()
    group = np.concatenate([far, poke])
    R.zbuffer_window(group, mvp, W, H, sh, zb=zr, cb=cr)
    assert (zr < 6).any()  # the poke shows (the wall is at eye depth 6)
    *_, culled = R.zbuffer_groups(R.SpatialGroups(group), mvp, W, H, sh, zb=zb, cb=cb)
    assert culled == 0
    assert zb.tobytes() == zr.tobytes() and cb.tobytes() == cr.tobytes()
    # without the poke the whole group is hidden and skipped
    zb2 = np.full(W * H, np.inf, np.float32)
    cb2 = np.zeros(W * H, np.uint32)
    R.zbuffer_window(wall, mvp, W, H, sh, zb=zb2, cb=cb2)
    before = zb2.tobytes(), cb2.tobytes()
    *_, culled = R.zbuffer_groups(R.SpatialGroups(far), mvp, W, H, sh, zb=zb2, cb=cb2)
    assert culled == len(far)
    assert (zb2.tobytes(), cb2.tobytes()) == before


def _screen_to_world(cam, sx, sy, z):
    """World points at depth plane ``z`` that an orthographic ``cam`` maps to
    samples ``(sx, sy)`` (arrays)."""
    m = cam.matrix()

    def screen(p):
        c = m @ np.array([p[0], p[1], z, 1.0])
        return np.array([(c[0] / c[3] + 1) * W / 2, (1 - c[1] / c[3]) * H / 2])

    o = screen((0.0, 0.0))
    a = np.stack([screen((1.0, 0.0)) - o, screen((0.0, 1.0)) - o], axis=1)
    xy = np.linalg.solve(a, np.stack([np.ravel(sx) - o[0], np.ravel(sy) - o[1]]))
    return np.stack([xy[0], xy[1], np.full(xy.shape[1], z)], axis=1)


@pytest.mark.parametrize("axis", [0, 1])
@pytest.mark.parametrize("side", ["low", "high"])
def test_a_group_peeking_past_a_tile_aligned_occluder_is_drawn(axis, side):
    # a wall covering whole culling tiles up to a tile boundary, and one group of
    # far triangles straddling that boundary: only its rectangle's outer tiles
    # are open, so a rectangle one tile too small would cull it
    cam = CAMERAS["orthographic"]
    sh = R.Shading(cam.eye, cam.forward, ortho=True, ambient=1.0)
    mvp = cam.matrix()
    size = (W, H)[axis]
    b = 6 * O.OCC_TILE  # a tile boundary (samples); the wall's edge just past it
    edge = b + 0.2 if side == "low" else b - 0.2
    lo, hi = (-5.0, edge) if side == "low" else (edge, size + 5.0)
    other = (-5.0, (H, W)[axis] + 5.0)
    box = [(lo, other[0]), (hi, other[0]), (hi, other[1]), (lo, other[1])]
    if axis == 1:
        box = [(b, a) for a, b in box]
    c = _screen_to_world(cam, [p[0] for p in box], [p[1] for p in box], 5.0)
    wall = np.array([[c[0], c[1], c[2]], [c[0], c[2], c[3]]], np.float32)
    rng = np.random.default_rng(11)
    n = O.GROUP // 2
    u = rng.uniform(edge - 1.5, edge + 1.5, n)  # across the boundary
    v = rng.uniform(20.0, 40.0, n)
    sx, sy = (u, v) if axis == 0 else (v, u)
    centres = _screen_to_world(cam, sx, sy, 8.0)
    group = (centres[:, None, :] + rng.normal(0, 0.15, (n, 3, 3))).astype(np.float32)
    zb = np.full(W * H, np.inf, np.float32)
    cb = np.zeros(W * H, np.uint32)
    R.zbuffer_window(wall, mvp, W, H, sh, zb=zb, cb=cb)
    zr, cr = zb.copy(), cb.copy()
    R.zbuffer_window(group, mvp, W, H, sh, zb=zr, cb=cr)
    assert (zr != zb).sum() > 5  # the group shows past the wall
    R.zbuffer_groups(R.SpatialGroups(group), mvp, W, H, sh, zb=zb, cb=cb)
    assert zb.tobytes() == zr.tobytes() and cb.tobytes() == cr.tobytes()



@pytest.mark.parametrize("engine", ["inline", "local"])
def test_orbit_culls_the_far_side_and_keeps_the_single_renders(engine, data_dir, tmp_path):
    """``render --orbit`` of a soup in Morton order (``convert --order morton``:
    each map task holds a compact part of the bunny, not a sparse sample of all
    of it): the views share one spatial sort of each chunk and skip the groups
    hidden behind the bunny's near side; each image is still the single render
    of its view, byte for byte."""
    import csv
    import os

    import mrviz
    from mrviz.io.meshes import read_mesh
    from mrviz.io.soup import write_soup

    m = read_mesh(os.path.join(data_dir, "bunny.obj"))
    soup = str(tmp_path / "bunny.soup")
    write_soup(str(tmp_path / "faces.soup"), m.vertices[m.faces].astype(np.float32))
    mrviz.reorder(str(tmp_path / "faces.soup"), soup, engine="inline")
    out = str(tmp_path / "o.cdb")
    res = mrviz.render(soup, out, size=(240, 200), orbit=3, engine=engine, workers=2)
    assert res.counters["triangles_culled"] > 0.02 * 3 * len(m.faces)
    with open(os.path.join(out, "data.csv"), newline="", encoding="utf-8") as f:
        header, *rows = list(csv.reader(f))
    assert header[0] == "phi" and header[-1] == "FILE" and len(rows) == 3
    for r in rows:
        single = str(tmp_path / f"s{r[0]}.png")
        mrviz.render(soup, single, size=(240, 200), azimuth=float(r[0]), engine="inline")
        with open(os.path.join(out, r[-1]), "rb") as a, open(single, "rb") as b:
            assert a.read() == b.read(), r
