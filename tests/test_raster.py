"""Exact pixel patterns of the rasteriser, z-buffer, glass and supersampling kernels.

World coordinates of most tests are pixel units: ``(x, y, depth)`` with ``y``
down, through an orthographic matrix, so every expected pattern is worked out
by hand from pixel centres ``(i + 0.5, j + 0.5)``.
"""

from __future__ import annotations

import platform

import numpy as np
import pytest

from mrviz.camera import Camera
from mrviz.kernels import composite
from mrviz.kernels import raster as R

ZFAR = 100.0


def pixel_mvp(w, h):
    """Clip matrix for world = (pixel x, pixel y down, depth in [0, 100])."""
    m = np.zeros((4, 4))
    m[0, 0], m[0, 3] = 2.0 / w, -1.0
    m[1, 1], m[1, 3] = -2.0 / h, 1.0
    m[2, 2], m[2, 3] = 2.0 / ZFAR, -1.0
    m[3, 3] = 1.0
    return m


def flat(ambient=0.0, base=(200, 100, 50)):
    # light along the view axis hits z-constant triangles head-on: intensity 1
    return R.Shading(eye=(0, 0, 0), forward=(0, 0, 1), ortho=True, ambient=ambient, base=base)


def coverage(tris, w, h, **kw):
    keys, _, _, _ = R.rasterize(np.asarray(tris, np.float32), pixel_mvp(w, h), w, h,
                                flat(), **kw)
    return np.bincount(keys.astype(np.int64), minlength=w * h).reshape(h, w)


def quad(x0, y0, x1, y1, z=1.0, diag=0):
    a, b, c, d = (x0, y0, z), (x1, y0, z), (x1, y1, z), (x0, y1, z)
    return [[a, b, c], [a, c, d]] if diag == 0 else [[a, b, d], [b, c, d]]


@pytest.mark.parametrize("diag", [0, 1])
@pytest.mark.parametrize("flip", [False, True])
def test_two_triangle_square_edges_through_centres(diag, flip):
    # square from centre (2.5, 2.5) to centre (5.5, 5.5): the left and top edges
    # are included, the right and bottom ones not -> exactly the 3x3 block
    tris = np.array(quad(2.5, 2.5, 5.5, 5.5, diag=diag))
    if flip:  # other winding
        tris = tris[:, ::-1]
    cov = coverage(tris, 8, 8)
    want = np.zeros((8, 8), int)
    want[2:5, 2:5] = 1
    np.testing.assert_array_equal(cov, want)


def test_two_triangle_square_off_centres():
    cov = coverage(quad(2.0, 1.0, 6.0, 4.0), 8, 8)
    want = np.zeros((8, 8), int)
    want[1:4, 2:6] = 1
    np.testing.assert_array_equal(cov, want)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tessellated_quad_covers_each_pixel_once(seed):
    # a 12x12 grid of cells over [1.5, 13.5]^2 whose vertices sit on pixel
    # centres (the worst case for double draws), random diagonals, then the
    # interior vertices jittered on a 1/256 lattice
    rng = np.random.default_rng(seed)
    n = 13
    g = np.linspace(1.5, 13.5, n)
    vx, vy = np.meshgrid(g, g)
    if seed:
        jit = rng.integers(-100, 101, size=(2, n, n)) / 256.0
        jit[:, [0, -1], :] = 0
        jit[:, :, [0, -1]] = 0
        vx, vy = vx + jit[0], vy + jit[1]
    tris = []
    for j in range(n - 1):
        for i in range(n - 1):
            a = (vx[j, i], vy[j, i], 1.0)
            b = (vx[j, i + 1], vy[j, i + 1], 1.0)
            c = (vx[j + 1, i + 1], vy[j + 1, i + 1], 1.0)
            d = (vx[j + 1, i], vy[j + 1, i], 1.0)
            if rng.random() < 0.5:
                tris += [[a, b, c], [a, c, d]]
            else:
                tris += [[a, b, d], [b, c, d]]
    tris = np.array(tris)
    rng.shuffle(tris)
    cov = coverage(tris, 16, 16)
    want = np.zeros((16, 16), int)
    want[1:13, 1:13] = 1  # centres 1.5 .. 12.5 (13.5 is on the right/bottom edge)
    np.testing.assert_array_equal(cov, want)


def test_fan_around_a_pixel_centre_draws_it_once():
    c = (4.5, 4.5, 1.0)
    ang = np.linspace(0, 2 * np.pi, 9)[:-1] + 0.3
    ring = [(4.5 + 3 * np.cos(a), 4.5 + 3 * np.sin(a), 1.0) for a in ang]
    tris = [[c, ring[i], ring[(i + 1) % 8]] for i in range(8)]
    cov = coverage(tris, 9, 9)
    assert cov.max() == 1 and cov[4, 4] == 1


def test_nearer_triangle_wins_in_either_order():
    red = (255, 0, 0)
    near = np.array(quad(0, 0, 6, 6, z=10.0), np.float32)
    far = np.array(quad(2, 2, 8, 8, z=20.0), np.float32)
    mvp = pixel_mvp(8, 8)
    out = []
    for tris, cols in [((near, far), (red, (0, 0, 255))), ((far, near), ((0, 0, 255), red))]:
        zb, cb = None, None
        for t, col in zip(tris, cols, strict=True):
            zb, cb, _, _ = R.zbuffer_window(t, mvp, 8, 8, flat(base=col), zb=zb, cb=cb)
        out.append((zb.reshape(8, 8).copy(), R.unpack_rgba(cb).reshape(8, 8, 4).copy()))
    for zb, rgba in out:
        assert (zb[0:6, 0:6] == 10).all() and (zb[6:, 6:] == 20).all()
        assert (rgba[0:6, 0:6, 0] == 255).all() and (rgba[0:6, 0:6, 2] == 0).all()
        assert (rgba[6:, 6:, 2] == 255).all()
        assert np.isinf(zb[0, 7]) and np.isinf(zb[7, 0])


def _random_scene(n, w, h, seed):
    rng = np.random.default_rng(seed)
    c = rng.uniform(0, [w, h, ZFAR], size=(n, 1, 3))
    return (c + rng.normal(scale=[w / 5, h / 5, 3], size=(n, 3, 3))).astype(np.float32)


def test_order_independence_and_emit_matches_dense():
    w, h = 40, 30
    tris = _random_scene(300, w, h, 3)
    mvp = pixel_mvp(w, h)
    sh = R.Shading(eye=(0, 0, 0), forward=(0, 0, 1), ortho=True, ambient=0.2)
    ref_z, ref_c, nfrag, _ = R.zbuffer_window(tris, mvp, w, h, sh)
    rng = np.random.default_rng(0)
    for _ in range(3):
        p = rng.permutation(len(tris))
        z, c, nf, _ = R.zbuffer_window(tris[p], mvp, w, h, sh)
        np.testing.assert_array_equal(z, ref_z)
        np.testing.assert_array_equal(c, ref_c)
        assert nf == nfrag
        # back to front / front to back
    for key in (1, -1):
        order = np.argsort(key * tris[:, :, 2].mean(1))
        z, c, _, _ = R.zbuffer_window(tris[order], mvp, w, h, sh)
        np.testing.assert_array_equal(z, ref_z)
        np.testing.assert_array_equal(c, ref_c)
    keys, d, col, _ = R.rasterize(tris, mvp, w, h, sh)
    assert len(keys) == nfrag
    o = np.argsort(keys, kind="stable")
    keys, d, col = keys[o], d[o], col[o]
    win = R.nearest_per_key(keys, d, col)
    z = np.full(w * h, np.inf, np.float32)
    c = np.zeros(w * h, np.uint32)
    z[keys[win].astype(np.int64)] = d[win]
    c[keys[win].astype(np.int64)] = col[win]
    np.testing.assert_array_equal(z, ref_z)
    np.testing.assert_array_equal(c, ref_c)


def test_window_and_tiled_keys():
    w, h, t = 40, 30, 8
    tris = _random_scene(100, w, h, 5)
    mvp = pixel_mvp(w, h)
    sh = flat()
    keys, d, _, _ = R.rasterize(tris, mvp, w, h, sh)
    kt, dt, _, _ = R.rasterize(tris, mvp, w, h, sh, tile=t)
    ntx = -(-w // t)
    tid, loc = kt // (t * t), kt % (t * t)
    x = (tid % ntx) * t + loc % t
    y = (tid // ntx) * t + loc // t
    np.testing.assert_array_equal(np.sort(y * w + x), np.sort(keys))
    win = (8, 16, 24, 30)
    kw, _, _, _ = R.rasterize(tris, mvp, w, h, sh, window=win)
    kx, ky = keys % w, keys // w
    inside = (kx >= 8) & (kx < 24) & (ky >= 16) & (ky < 30)
    np.testing.assert_array_equal(np.sort(kw), np.sort(keys[inside]))
    # dense window -> tile-ordered emission is sorted and matches the nearest per key
    zb, cb, _, _ = R.zbuffer_window(tris, mvp, w, h, sh, window=(8, 8, 40, 24))
    ek, ed, ec = R.emit_window(zb, cb, np.array([8, 8, 40, 24]), t, ntx, w)
    assert (np.diff(ek.astype(np.int64)) > 0).all()
    tid, loc = ek // (t * t), ek % (t * t)
    ex = (tid % ntx) * t + loc % t
    ey = (tid // ntx) * t + loc // t
    assert ex.min() >= 8 and ey.min() >= 8 and ey.max() < 24


def test_large_triangle_seen_through_a_small_window():
    # a triangle thousands of samples wide whose box in a 40 x 60 window is
    # small: coverage is the hand-computed half plane x + y < 4000.7 of the
    # sample centres, i + j <= 3999
    w = h = 4096
    tris = np.array([[(0.5, 0.5, 1.0), (4000.2, 0.5, 1.0), (0.5, 4000.2, 1.0)]], np.float32)
    win = (1980, 1970, 2020, 2030)
    zb, _, nf, _ = R.zbuffer_window(tris, pixel_mvp(w, h), w, h, flat(), window=win)
    j, i = np.mgrid[1970:2030, 1980:2020]
    want = i + j <= 3999
    np.testing.assert_array_equal(np.isfinite(zb).reshape(want.shape), want)
    assert nf == want.sum()


def test_nonfinite_triangles_are_skipped_and_counted():
    tris = np.array(quad(0, 0, 8, 8) * 2, np.float32)
    tris[2, 0, 0] = np.nan
    tris[3, 1, 2] = np.inf
    keys, _, _, skipped = R.rasterize(tris, pixel_mvp(8, 8), 8, 8, flat())
    assert skipped == 2 and len(keys) == 64


def test_glass_two_planes_analytic():
    a = 0.4
    red, blue = (255, 0, 0), (0, 0, 255)
    mvp = pixel_mvp(4, 4)
    k1, d1, c1, _ = R.rasterize(np.array(quad(0, 0, 4, 4, z=5.0), np.float32), mvp, 4, 4,
                                flat(base=red))
    k2, d2, c2, _ = R.rasterize(np.array(quad(0, 0, 4, 4, z=9.0), np.float32), mvp, 4, 4,
                                flat(base=blue))
    for first in (0, 1):  # emission order must not matter
        parts = [(k2, d2, c2), (k1, d1, c1)] if first else [(k1, d1, c1), (k2, d2, c2)]
        keys = np.concatenate([p[0] for p in parts])
        dep = np.concatenate([p[1] for p in parts])
        col = np.concatenate([p[2] for p in parts])
        o = np.argsort(keys, kind="stable")
        out = composite.blend_colors(keys[o].astype(np.int64), dep[o], col[o], 16, a, 0)
        want = [a, 0, (1 - a) * a, 1 - (1 - a) ** 2]
        np.testing.assert_allclose(out, np.tile(want, (16, 1)), rtol=1e-6)
    # k-buffer of 1 keeps the front plane only
    o = np.argsort(np.concatenate([k2, k1]), kind="stable")
    keys = np.concatenate([k2, k1])[o]
    dep, col = np.concatenate([d2, d1])[o], np.concatenate([c2, c1])[o]
    idx = R.knearest_per_key(keys, dep, col, 1)
    assert (dep[idx] == 5.0).all() and len(idx) == 16
    out = composite.blend_colors(keys[idx].astype(np.int64), dep[idx], col[idx], 16, a, 0)
    np.testing.assert_allclose(out[0], [a, 0, 0, a], rtol=1e-6)


def test_supersample_edge_pixel_is_covered_fraction():
    # triangle below the line x + y = 8.1 (pixels); at 4x4 supersampling the
    # sub-pixel centres of pixel (3, 4) are (3 + (i + .5)/4, 4 + (j + .5)/4),
    # covered when i + j <= 3: 10 of 16. Pixel (2, 4) is fully inside and
    # (4, 4) has sums >= 8.25: empty.
    k = 4
    s = 8.1 * k
    tris = np.array([[(0, 0, 1), (s, 0, 1), (0, s, 1)]], np.float32)
    zb, cb, _, _ = R.zbuffer_window(tris, pixel_mvp(8 * k, 8 * k), 8 * k, 8 * k, flat())
    img = R.supersample_average(R.opaque_rgba(zb, cb).reshape(8 * k, 8 * k, 4), k)
    assert img.shape == (8, 8, 4)
    np.testing.assert_allclose(img[4, 3, 3], 10 / 16)
    np.testing.assert_allclose(img[4, 2, 3], 1.0)
    np.testing.assert_allclose(img[4, 4, 3], 0.0)
    # colour is premultiplied by coverage
    np.testing.assert_allclose(img[4, 3, 0], 10 / 16 * 200 / 255, rtol=1e-6)
    rgba = R.to_uint8_rgba(img)
    assert tuple(rgba[4, 3]) == (200, 100, 50, round(255 * 10 / 16))


def _raycast_depth(cam, tris, xs, ys):
    """Brute force: nearest Moller-Trumbore hit of every pixel-centre ray."""
    o, dirs = cam.ray(xs, ys)
    v0, v1, v2 = tris[:, 0].astype(np.float64), tris[:, 1], tris[:, 2]
    e1, e2 = v1 - v0, v2 - v0
    out = np.full(len(xs), np.inf)
    for i in range(len(xs)):
        p = np.cross(dirs[i], e2)
        det = np.einsum("ij,ij->i", e1, p)
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1 / np.where(ok, det, 1), 0)
        s = o[i] - v0
        u = np.einsum("ij,ij->i", s, p) * inv
        q = np.cross(s, e1)
        v = (q @ dirs[i]) * inv
        t = np.einsum("ij,ij->i", e2, q) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        d = t * (dirs[i] @ cam.forward)
        hit &= d >= cam.near
        if hit.any():
            out[i] = d[hit].min()
    return out


def test_near_plane_clipping_matches_raycast():
    # a large floor triangle passing under and behind the eye, and a wall the
    # eye is close to: parts of both are behind the near plane
    cam = Camera(eye=(0, 1, 0), target=(0, 0.6, -3), up=(0, 1, 0), width=24, height=16,
                 fov=70, near=0.5, far=50)
    tris = np.array([[(-20, 0, 10), (20, 0, 10), (0, 0, -30)],
                     [(-1, -1, -0.3), (1, -1, -0.8), (0, 3, -0.55)]], np.float32)
    sh = R.Shading(cam.eye, cam.forward, ambient=0.3)
    zb, _, _, _ = R.zbuffer_window(tris, cam.matrix(), 24, 16, sh)
    ys, xs = np.mgrid[0:16, 0:24] + 0.5
    ref = _raycast_depth(cam, tris, xs.ravel(), ys.ravel())
    both = np.isfinite(ref) & np.isfinite(zb)
    assert (np.isfinite(ref) != np.isfinite(zb)).sum() <= 2  # samples on an edge
    assert both.sum() > 200
    # vertices are snapped to 1/256 pixel: the depth error is about the depth
    # change over 1/512 pixel, ~1e-4 relative on this grazing floor close by and
    # ~1e-3 near its horizon (10 depth units per pixel there)
    np.testing.assert_allclose(zb[both], ref[both], rtol=1e-3)
    close = both & (ref < 3)
    assert close.sum() > 100
    np.testing.assert_allclose(zb[close], ref[close], rtol=2e-4)
    # clipped triangles keep their face colour (with ambient 1: the base colour),
    # and a degenerate one (a segment through the near plane) draws nothing
    lit = R.Shading(cam.eye, cam.forward, ambient=1.0, base=(200, 100, 50))
    seg = np.array([[(0.3, 0.7, 5), (0.3, 0.7, -5), (0.3, 0.7, 0)]], np.float32)
    for t in (tris, np.concatenate([tris, seg])):
        z1, c1, _, _ = R.zbuffer_window(t, cam.matrix(), 24, 16, lit)
        np.testing.assert_array_equal(z1, zb)
        assert set(c1[np.isfinite(z1)].tolist()) == {int(R.pack_rgba(200, 100, 50))}
        _, _, col, _ = R.rasterize(t, cam.matrix(), 24, 16, lit)
        assert set(col.tolist()) == {int(R.pack_rgba(200, 100, 50))}


@pytest.mark.parametrize("k, bg", [(1, None), (3, None), (4, (10, 200, 30))])
def test_fused_resolve_equals_numpy_average_then_convert(k, bg):
    rng = np.random.default_rng(k)
    side = 12 * k
    a = rng.random((side * side, 1)) * (rng.random((side * side, 1)) < 0.7)
    pm = np.concatenate([rng.random((side * side, 3)) * a, a], 1).astype(np.float32)
    th, tw = 11, 9
    ref = R.to_uint8_rgba(R.supersample_average(pm.reshape(side, side, 4)[:th * k, :tw * k], k),
                          bg)
    got = R.resolve_uint8(pm, side, k, th, tw, np.asarray(bg or (0, 0, 0), np.float64),
                          bg is not None)
    np.testing.assert_array_equal(got, ref)


def test_back_face_culling_follows_the_normal_towards_the_eye():
    # counter-clockwise seen from +z: normal (b - a) x (c - a) = +z points at the eye
    cam = Camera(eye=(0, 0, 5), target=(0, 0, 0), up=(0, 1, 0), width=16, height=16, fov=40,
                 near=0.1, far=20)
    front = np.array([[(-1, -1, 0), (1, -1, 0), (0, 1, 0)]], np.float32)
    back = front[:, ::-1].copy()
    drawn = {}
    for cull in ("none", "back", "front"):
        sh = R.Shading(cam.eye, cam.forward, cull=cull)
        for name, tris in (("front", front), ("back", back)):
            zb, _, nf, _ = R.zbuffer_window(tris, cam.matrix(), 16, 16, sh)
            keys, _, _, _ = R.rasterize(tris, cam.matrix(), 16, 16, sh)
            assert len(keys) == nf == np.isfinite(zb).sum()
            drawn[cull, name] = nf
    assert drawn["none", "front"] == drawn["none", "back"] > 20
    assert drawn["back", "front"] == drawn["none", "front"] and drawn["back", "back"] == 0
    assert drawn["front", "back"] == drawn["none", "back"] and drawn["front", "front"] == 0
    with pytest.raises(ValueError):
        R.Shading(cam.eye, cam.forward, cull="sideways")


def test_layered_meshes_in_any_order_give_the_nearest_fragment():
    # eight layers, each a mesh of small triangles with jittered depths, drawn in
    # random, far-to-near and near-to-far order: the z-buffer equals the nearest
    # of all emitted fragments, and every covered sample was counted once per layer
    w, h = 150, 140
    rng = np.random.default_rng(7)
    tris = []
    for layer in range(8):
        g = np.arange(-4.0, w + 8, 4.0)
        gy = np.arange(-4.0, h + 8, 4.0)
        vx, vy = np.meshgrid(g, gy)
        vz = 10.0 + 10 * layer + rng.uniform(-4, 4, vx.shape)
        v = np.stack([vx, vy, vz], -1)
        a, b, c, d = v[:-1, :-1], v[:-1, 1:], v[1:, 1:], v[1:, :-1]
        tris += [np.stack([a, b, c], -2).reshape(-1, 3, 3),
                 np.stack([a, c, d], -2).reshape(-1, 3, 3)]
    tris = np.concatenate(tris).astype(np.float32)
    mvp = pixel_mvp(w, h)
    sh = R.Shading(eye=(0, 0, 0), forward=(0, 0, 1), ortho=True, ambient=0.2)
    keys, d, col, _ = R.rasterize(tris, mvp, w, h, sh)
    o = np.lexsort((col, d, keys))
    keys, d, col = keys[o], d[o], col[o]
    first = np.r_[True, keys[1:] != keys[:-1]]
    ref_z = np.full(w * h, np.inf, np.float32)
    ref_c = np.zeros(w * h, np.uint32)
    ref_z[keys[first].astype(np.int64)] = d[first]
    ref_c[keys[first].astype(np.int64)] = col[first]
    zmean = tris[:, :, 2].mean(1)
    for order in (rng.permutation(len(tris)), np.argsort(-zmean), np.argsort(zmean)):
        z, cc, nf, _ = R.zbuffer_window(tris[order], mvp, w, h, sh)
        np.testing.assert_array_equal(z, ref_z)
        np.testing.assert_array_equal(cc, ref_c)
    assert nf == len(keys)


@pytest.mark.skipif(platform.machine() not in ("x86_64", "AMD64"),
                    reason="checks x86-64 packed instructions in the compiled setup loop")
def test_setup_batch_loop_is_vectorised():
    """The triangle setup is one loop written to be vectorised; a read after a
    write of the same iteration once kept it scalar (2.5x slower) unnoticed.
    Compiled afresh (numba gives no assembly of cached code), its loop must use
    packed float64 divisions (``divpd``/``vdivpd``), not only scalar ones."""
    from numba import njit

    from mrviz.kernels import raster_setup as S

    fn = njit(nogil=True, error_model="numpy")(S.setup_batch.py_func)
    F = np.zeros(S.NROWS * S.ST)
    fn(F, 4, np.zeros(S.NP), False, 0, 0, 8, 8, S.CULL_NONE)
    asm = fn.inspect_asm(fn.signatures[0])
    assert "divpd" in asm, "setup_batch's loop is not vectorised"
