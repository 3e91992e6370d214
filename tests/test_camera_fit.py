"""The camera's fit to points: the pruned bisection gives the plain bisection's bits."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mrviz.camera import FIT_MARGIN, _fit_points


def plain_fit(c, back, upv, tan_v, aspect):
    """The perspective fit as first written: closed-form distance, then a
    60-step bisection over every point for each centring offset."""
    f = -back / np.linalg.norm(back)
    s = np.cross(f, upv)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    center = (c.min(axis=0) + c.max(axis=0)) / 2.0
    rel = c - center
    x, y, z = rel @ s, rel @ u, rel @ f
    cx, cy = (x.max() + x.min()) / 2.0, (y.max() + y.min()) / 2.0
    target = center + cx * s + cy * u
    x, y = x - cx, y - cy
    radius = float(np.linalg.norm(rel, axis=1).max())
    th, tv = tan_v * aspect * FIT_MARGIN, tan_v * FIT_MARGIN

    def least(p, t):
        return (float(np.max(p - t * z)) + float(np.max(-p - t * z))) / (2 * t)

    dist = max(least(x, th), least(y, tv), float(np.max(-z)) + 1e-3 * radius, 1e-6)
    depth = dist + z

    def centred(p):
        lo, hi = float(p.min()), float(p.max())
        for _ in range(60):
            e = (lo + hi) / 2.0
            q = (p - e) / depth
            lo, hi = (e, hi) if q.max() + q.min() > 0 else (lo, e)
        return (lo + hi) / 2.0

    return dist, target + centred(x) * s + centred(y) * u


@pytest.mark.parametrize("n", [8, 300, 50_000])
def test_fit_points_equals_the_plain_bisection(n):
    rng = np.random.default_rng(n)
    for trial in range(9):
        az, el = rng.uniform(0, 2 * math.pi), rng.uniform(-1.4, 1.4)
        c = rng.normal(size=(n, 3)) * rng.uniform(0.01, 10, 3) + rng.uniform(-100, 100, 3)
        if trial % 3 == 1:
            c = c ** 3  # skewed clouds: the extremes are few far points
        if trial % 3 == 2:  # deep along the view: near and far points take turns as extremes
            c = rng.normal(size=(n, 3)) * (1.0, 1.0, 40.0)
            az, el = 0.0, 0.0
        back = np.array([math.sin(az) * math.cos(el), math.sin(el), math.cos(az) * math.cos(el)])
        tan_v, aspect = math.tan(math.radians(rng.uniform(10, 60)) / 2), rng.uniform(0.5, 2)
        dist, target, _ = _fit_points(c, back, np.array([0.0, 1.0, 0.0]), tan_v, aspect, False)
        want_dist, want_target = plain_fit(c, back, np.array([0.0, 1.0, 0.0]), tan_v, aspect)
        assert dist == want_dist
        np.testing.assert_array_equal(target, want_target)
