"""Brute-force reference renderers for the volume tests (numpy / scipy only).

They share nothing with mrviz's kernels: rays come from ``Camera.ray``, the
field is located by barycentric coordinates over the same tetrahedra (or by
``scipy.ndimage.map_coordinates`` on a grid), and the optical model is
integrated with a fine midpoint rule.
"""

from __future__ import annotations

import numpy as np


def march(scalar, inside, dt, xs, rgb, sigma):
    """Emission-absorption by the midpoint rule over samples at midpoints.

    Parameters
    ----------
    scalar : (n,) scalars at the midpoints of n steps of length dt
    inside : (n,) bool, steps inside the mesh

    Returns
    -------
    (4,) premultiplied r, g, b, alpha
    """
    sig = np.interp(scalar, xs, sigma) * inside
    col = np.stack([np.interp(scalar, xs, rgb[:, c]) for c in range(3)], axis=1)
    a = -np.expm1(-sig * dt)
    tr = np.concatenate([[1.0], np.cumprod(1 - a)[:-1]])
    c = (tr[:, None] * a[:, None] * col).sum(0)
    return np.r_[c, 1 - np.prod(1 - a)]


class TetLocator:
    """Barycentric coordinates of ray points in every tetrahedron (numpy)."""

    def __init__(self, points, tets, scalar):
        p = np.asarray(points, np.float64)
        t = np.asarray(tets, np.int64)
        self.p0 = p[t[:, 0]]
        m = np.stack([p[t[:, 1]] - self.p0, p[t[:, 2]] - self.p0, p[t[:, 3]] - self.p0], axis=2)
        ok = np.abs(np.linalg.det(m)) > 1e-14
        self.p0, m, t = self.p0[ok], m[ok], t[ok]
        self.minv = np.linalg.inv(m)
        self.s = np.asarray(scalar, np.float64)[t]  # (T, 4)

    def ray(self, o, d, n, t0, t1):
        """Scalars and inside flags at n midpoints of [t0, t1] along o + t d."""
        # barycentric (l1, l2, l3) = Minv (o + t d - p0); l0 = 1 - sum
        a = np.einsum("tij,tj->ti", self.minv, o - self.p0)
        b = np.einsum("tij,j->ti", self.minv, d)
        a = np.c_[1 - a.sum(1), a]
        b = np.c_[-b.sum(1), b]
        with np.errstate(divide="ignore", invalid="ignore"):
            tc = -a / b
        lo = np.where(b > 0, tc, -np.inf).max(1)
        hi = np.where(b < 0, tc, np.inf).min(1)
        never = ((b == 0) & (a < 0)).any(1)
        hit = np.flatnonzero((hi > lo) & ~never)
        dt = (t1 - t0) / n
        t = t0 + (np.arange(n) + 0.5) * dt
        s = np.zeros(n)
        inside = np.zeros(n, bool)
        for k in hit:
            sel = (t >= lo[k]) & (t < hi[k])
            if sel.any():
                lam = a[k][None, :] + t[sel, None] * b[k][None, :]
                s[sel] = lam @ self.s[k]
                inside[sel] = True
        return s, inside, dt


def _t_range(camera, o, bounds):
    """Ray parameters covering the bounding sphere of ``bounds`` from ray origins ``o``."""
    b = np.asarray(bounds, np.float64)
    c, r = b.mean(0), np.linalg.norm(b[1] - b[0]) / 2
    dist = np.linalg.norm(o - c, axis=1)
    return np.maximum(0.0, dist - r * 1.01), dist + r * 1.01


def render_tets(camera, points, tets, scalar, res, bounds, n=2000):
    """(h, w, 4) premultiplied image of a tet mesh by ray marching pixel centres."""
    loc = TetLocator(points, tets, scalar)
    w, h = camera.width, camera.height
    ys, xs = np.mgrid[0:h, 0:w]
    o, d = camera.ray(xs.ravel() + 0.5, ys.ravel() + 0.5)
    t0, t1 = _t_range(camera, o, bounds)
    out = np.zeros((h * w, 4))
    for r in range(h * w):
        s, inside, dt = loc.ray(o[r], d[r], n, t0[r], t1[r])
        if inside.any():
            out[r] = march(s, inside, dt, res.xs, res.rgb, res.sigma)
    return out.reshape(h, w, 4)


def render_grid(camera, values, res, bounds, n=2000, spacing=(1.0, 1.0, 1.0)):
    """(h, w, 4) premultiplied image of a grid ``values[z, y, x]`` (sample
    ``[k, j, i]`` at ``spacing * (i, j, k)``) by trilinear ray marching."""
    from scipy.ndimage import map_coordinates

    v = np.asarray(values, np.float64)
    sp = np.asarray(spacing, np.float64)
    hi = (np.array(v.shape[::-1]) - 1) * sp
    w, h = camera.width, camera.height
    ys, xs = np.mgrid[0:h, 0:w]
    o, d = camera.ray(xs.ravel() + 0.5, ys.ravel() + 0.5)
    t0, t1 = _t_range(camera, o, bounds)
    out = np.zeros((h * w, 4))
    for r in range(h * w):
        dt = (t1[r] - t0[r]) / n
        t = t0[r] + (np.arange(n) + 0.5) * dt
        p = o[r][None, :] + t[:, None] * d[r][None, :]
        inside = ((p >= 0) & (p <= hi)).all(1)
        if not inside.any():
            continue
        idx = (p / sp)[:, ::-1].T  # (z, y, x) index coordinates
        s = map_coordinates(v, idx, order=1, mode="nearest")
        out[r] = march(s, inside, dt, res.xs, res.rgb, res.sigma)
    return out.reshape(h, w, 4)
