"""Transfer functions and the emission-absorption integrator against closed forms
and an independent numerical quadrature."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.integrate import quad

from mrviz.kernels import transfer as TF
from mrviz.kernels import volume_integrate as VI
from mrviz.kernels.composite import blend_premultiplied


def integrate(tf, s0, s1, length, acc=None):
    r = tf.resolve(None, 1.0) if isinstance(tf, TF.TransferFunction) else tf
    acc = np.array([0.0, 0.0, 0.0, 1.0]) if acc is None else acc
    VI.segment(float(s0), float(s1), float(length), r.xs, r.rgb, r.sigma, acc)
    return acc


def reference(tf, s0, s1, length):
    """Brute-force quadrature of C = int c sigma exp(-int sigma) dt, alpha = 1 - T."""
    r = tf.resolve(None, 1.0)

    def s(t):
        return s0 + (s1 - s0) * t / length

    def sig(t):
        return float(np.interp(s(t), r.xs, r.sigma))

    brk = sorted(t for t in ((x - s0) / (s1 - s0) * length for x in r.xs) if 0 < t < length) \
        if s1 != s0 else []

    def tau(t):
        return quad(sig, 0, t, points=[b for b in brk if b < t] or None, limit=200)[0]

    col = [quad(lambda t, c=c: float(np.interp(s(t), r.xs, r.rgb[:, c])) * sig(t)
                * math.exp(-tau(t)), 0, length, points=brk or None, limit=200)[0]
           for c in range(3)]
    return np.array(col + [math.exp(-tau(length))])


def test_constant_slab_alpha_is_one_minus_exp_tau_l():
    for sigma, length in [(0.4, 2.0), (3.0, 0.01), (1e-6, 1.0), (7.0, 1.5)]:
        acc = integrate(TF.constant((1.0, 0.5, 0.25), sigma), 0.3, 0.3, length)
        alpha = -math.expm1(-sigma * length)  # 1 - exp(-sigma L), accurately
        assert acc[3] == pytest.approx(1 - alpha, rel=1e-12, abs=1e-300)
        np.testing.assert_allclose(acc[:3], np.array([1.0, 0.5, 0.25]) * alpha, rtol=1e-12)


def test_linear_colour_ramp_closed_form():
    # colour 0 -> 1 over the segment, sigma constant:
    # C = (1 - T) / (sigma L) - T  (integration by parts), alpha = 1 - exp(-sigma L)
    sigma, length = 1.3, 2.0
    tf = TF.from_points([[0.0, 0, 0, 0, sigma], [1.0, 1, 1, 1, sigma]])
    acc = integrate(tf, 0.0, 1.0, length)
    tr = math.exp(-sigma * length)
    assert acc[3] == pytest.approx(tr, rel=1e-13)
    np.testing.assert_allclose(acc[:3], (1 - tr) / (sigma * length) - tr, rtol=1e-9)


def test_linear_opacity_ramp_closed_form():
    # sigma 0 -> k linearly, constant colour: T = exp(-k L / 2), C = c (1 - T)
    k, length = 2.5, 1.7
    tf = TF.from_points([[0.0, 0.2, 0.4, 0.6, 0.0], [1.0, 0.2, 0.4, 0.6, k]])
    acc = integrate(tf, 0.0, 1.0, length)
    tr = math.exp(-k * length / 2)
    assert acc[3] == pytest.approx(tr, rel=1e-13)
    np.testing.assert_allclose(acc[:3], np.array([0.2, 0.4, 0.6]) * (1 - tr), rtol=1e-12)


@pytest.mark.parametrize("s0, s1, length", [(-0.2, 1.4, 2.0), (1.4, -0.2, 2.0), (0.1, 0.7, 0.3),
                                            (0.35, 0.31, 5.0), (0.5, 0.9, 40.0)])
def test_piecewise_tf_matches_quadrature(s0, s1, length):
    tf = TF.from_points([[0, 0, 0, 0, 0.5], [0.3, 1, 0.2, 0, 3.0], [0.6, 0.3, 0.9, 0.1, 0.2],
                         [1, 0.1, 1, 0.5, 1.0]])
    np.testing.assert_allclose(integrate(tf, s0, s1, length), reference(tf, s0, s1, length),
                               rtol=1e-8, atol=1e-12)


def test_segments_compose_front_to_back():
    # integrating [a, m] then [m, b] equals [a, b] (the scalar is linear along both)
    tf = TF.from_points([[0, 1, 0, 0, 0.1], [0.5, 0, 1, 0, 4.0], [1, 0, 0, 1, 0.5]])
    whole = integrate(tf, 0.0, 1.0, 3.0)
    parts = integrate(tf, 0.0, 0.37, 3.0 * 0.37)
    integrate(tf, 0.37, 1.0, 3.0 * 0.63, parts)
    np.testing.assert_allclose(parts, whole, rtol=1e-10)


def test_opaque_segment_terminates_at_tmin_or_better():
    acc = integrate(TF.constant((1, 1, 1), 1e4), 0, 0, 1.0)
    assert acc[3] < VI.TMIN
    assert acc[0] == pytest.approx(1.0, abs=1e-9)


def test_partials_blend_over_in_depth_order():
    # front: (0.2, 0, 0, a=0.5), back: (0, 0.3, 0, a=0.6), given back first
    local = np.array([3, 3], np.int64)
    depth = np.array([2.0, 1.0], np.float32)
    rgba = np.array([[0, 0.3, 0, 0.6], [0.2, 0, 0, 0.5]], np.float32)
    out = blend_premultiplied(local, depth, rgba, 4, 0.0)
    np.testing.assert_allclose(out[3], [0.2, 0.5 * 0.3, 0, 1 - 0.5 * 0.4], rtol=1e-6)
    assert (out[:3] == 0).all()


def test_presets_resolve_to_data_units_and_per_diagonal_opacity():
    r = TF.preset("gray").resolve((10.0, 30.0), diagonal=4.0)
    assert r.xs[0] == 10.0 and r.xs[-1] == 30.0
    assert r.sigma[-1] == pytest.approx(TF.PRESET_DENSITY / 4.0)
    rgb, sig = r(np.array([20.0]))
    assert sig[0] == pytest.approx(TF.PRESET_DENSITY / 8.0)
    assert rgb[0, 0] == pytest.approx(0.5, abs=1 / 255)
    for name in TF.PRESETS:
        TF.preset(name)
    with pytest.raises(ValueError, match="unknown transfer function preset"):
        TF.preset("nope")


def test_json_file_loading(tmp_path):
    p = tmp_path / "tf.json"
    p.write_text(json.dumps({"points": [[0, 0, 0, 0, 0], [1, 1, 1, 1, 2]], "scalar": "normalized",
                             "range": [5, 7], "length": "world"}))
    r = TF.get(str(p)).resolve((0.0, 100.0), 10.0)
    np.testing.assert_allclose(r.xs, [5, 7])
    np.testing.assert_allclose(r.sigma, [0, 2])


@pytest.mark.parametrize("text, match", [
    ("{not json", "not valid JSON"),
    ("[1, 2]", "expected an object"),
    ('{"points": [[0, 1, 1]]}', "rows"),
    ('{"points": [[1, 0, 0, 0, 1], [0, 0, 0, 0, 1]]}', "ascending"),
    ('{"points": [[0, 2, 0, 0, 1]]}', "0..1"),
    ('{"points": [[0, 0, 0, 0, -1]]}', ">= 0"),
    ('{"points": [[0, 0, 0, 0, 1]], "scalar": "log"}', "scalar"),
    ('{"points": [[0, 0, 0, 0, 1]], "colour": 1}', "unknown keys"),
    ('{"points": [[0, 0, 0, 0, "x"]]}', "points"),
])
def test_malformed_json_names_the_file_and_the_problem(tmp_path, text, match):
    p = tmp_path / "bad.json"
    p.write_text(text)
    with pytest.raises(ValueError, match=match) as e:
        TF.load(str(p))
    assert str(e.value).startswith(str(p))
    with pytest.raises(ValueError, match="no such file"):
        TF.load(str(tmp_path / "missing.json"))
