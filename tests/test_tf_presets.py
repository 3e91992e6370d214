"""Transfer-function presets: their control points resolved on CT and MRI
ranges against what they promise (and numpy's and scikit-image's numbers for
the histogram-placed ones), the default's choice, and the job report's record."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mrviz.cli import main
from mrviz.kernels import tf_presets as P
from mrviz.kernels.histogram import histogram, suggest_levels

DIAG = 400.0  # a head's bounding-box diagonal, mm


def ct_values(seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.normal(-1000, 10, 40000), rng.normal(-90, 10, 4000),
                           rng.normal(40, 10, 30000), rng.normal(1200, 60, 6000)]).round()


def mri_values(seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    v = np.concatenate([np.abs(rng.normal(0, 2, 40000)), rng.normal(70, 8, 30000),
                        rng.normal(110, 8, 25000), rng.normal(200, 10, 500)])
    return np.clip(v, 0, 255).round()


def resolved(name, values):
    tf = P.choose(name, lambda: histogram([values]))
    return tf.resolve((float(values.min()), float(values.max())), DIAG), tf


def test_ct_presets_in_hounsfield_units():
    v = ct_values()
    bone, _ = resolved("ct-bone", v)
    hu = np.arange(-1024, 3072, 1.0)
    rgb, sigma = bone(hu)
    assert (sigma[hu <= 150] == 0).all() and (sigma[hu >= 300] > 0).all()
    assert (np.diff(sigma[(hu >= 150) & (hu <= 1500)]) >= 0).all()  # denser with density
    assert sigma[hu == 1500][0] == pytest.approx(P.DENSE / DIAG)
    np.testing.assert_allclose(rgb[hu == 1500][0], [1.0, 0.98, 0.94])  # ivory
    soft, _ = resolved("ct-soft-tissue", v)
    _, s = soft(np.array([-1000.0, -400, 40, 1000]))
    assert s[0] == 0 and 0 < s[1] < s[3] and 0 < s[2] < s[3]
    angio, _ = resolved("ct-angio", v)
    _, s = angio(np.array([0.0, 300, 1000]))
    assert s[0] == 0 and s[1] > s[2] > 0  # vessels denser than bone


def test_mri_presets_are_placed_on_the_histogram():
    from skimage.filters import threshold_otsu

    v = mri_values()
    h = histogram([v])
    width = (h.hi - h.lo) / 256
    t = threshold_otsu(hist=(h.counts, h.centers))
    tissue = v[v >= t]
    r, _ = resolved("mr-default", v)
    span = np.percentile(tissue, 99.5) - t
    _, s = r(np.array([t - 0.06 * span, t + 0.1 * span, np.percentile(tissue, 99.5)]))
    assert s[0] == 0 and 0 < s[1] < s[2]
    assert r.xs[-2] == pytest.approx(np.percentile(tissue, 99.5), abs=2 * width)
    assert r.xs[0] == pytest.approx(t - 0.05 * span, abs=2 * width)
    a, _ = resolved("mr-angio", v)
    assert a.xs[0] == pytest.approx(np.percentile(tissue, 97), abs=2 * width)
    _, s = a(np.array([np.percentile(tissue, 90), np.percentile(tissue, 99.95)]))
    assert s[0] == 0 and s[1] > 0


def test_auto_chooses_by_the_histogram():
    assert P.choose("auto", lambda: histogram([ct_values()])).name == "auto (ct-auto)"
    assert P.choose("auto", lambda: histogram([mri_values()])).name == "auto (mr-default)"
    rng = np.random.default_rng(1)
    cfd = np.concatenate([rng.normal(300, 5, 20000), rng.normal(600, 40, 8000),
                          rng.normal(900, 10, 3000)])  # a temperature field, kelvin
    tf = P.choose("auto", lambda: histogram([cfd]))
    assert tf.name == "auto (bands)"
    r = tf.resolve((cfd.min(), cfd.max()), DIAG)
    levels = suggest_levels(histogram([cfd]))
    # a shell at each suggested isovalue, the outer (lower, nearer the ambient) lighter
    peaks = [float(r(np.array([x]))[1][0]) for x in levels]
    assert len(levels) >= 2 and all(p > 0 for p in peaks)
    assert peaks == sorted(peaks)
    _, between = r(np.array([(levels[0] + levels[1]) / 2]))
    assert between[0] == 0


def test_every_preset_builds_and_is_listed(capsys):
    v = mri_values()
    for name in P.names():
        tf = P.choose(name, lambda: histogram([v]))
        assert np.isfinite(tf.points).all()
    assert main(["volume-render", "--list-tf"]) == 0
    text = capsys.readouterr().out
    for name in P.names():
        assert f"  {name} " in text
    assert '"points": [[s, r, g, b, opacity], ...]' in text
    with pytest.raises(ValueError, match="--list-tf describes them"):
        P.choose("bone")


def test_the_report_records_the_scalar_the_resolved_tf_and_the_range(tmp_path, capsys):
    rng = np.random.default_rng(2)
    g = np.indices((16, 18, 20)).astype(np.float32)
    a = (np.exp(-((g - 8) ** 2).sum(0) / 30) * 100 + rng.normal(0, 1, g.shape[1:])) \
        .astype(np.float32)
    np.save(tmp_path / "v.npy", a)
    out = tmp_path / "a.png"
    common = ["--size", "48x40", "--engine", "inline", "--no-progress"]
    assert main(["volume-render", str(tmp_path / "v.npy"), "-o", str(out), *common]) == 0
    rep = json.load(open(str(out) + ".report.json"))["volume_render"]["tf"]
    assert rep["name"].startswith("auto (") and rep["scalar"] == "voxel values"
    assert rep["range"] == [float(a.min()), float(a.max())]
    # the recorded function, given back as a file, makes the same picture
    (tmp_path / "tf.json").write_text(json.dumps({"points": rep["points"]}))
    again = tmp_path / "b.png"
    assert main(["volume-render", str(tmp_path / "v.npy"), "-o", str(again), "--tf",
                 str(tmp_path / "tf.json"), *common]) == 0
    assert again.read_bytes() == out.read_bytes()
