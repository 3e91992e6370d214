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


def test_auto_reads_the_files_histogram(tmp_path, monkeypatch):
    """The default is placed on the histogram of the file's values, read by the
    command (it was once given none, and placed its shells at 0.25, 0.5, 0.75):
    a uint8 scan on a dark background gets mr-default, int16 Hounsfield units
    ct-auto, each resolved on the file's range; a grid the driver does not scan
    (image-space rays, larger than VISIBLE_SCAN_BYTES) records the range its
    task found."""
    from mrviz.api import volume_render
    from mrviz.jobs import volume_render as vr

    g = np.indices((24, 24, 24)).astype(np.float64) - 11.5
    r = np.sqrt((g ** 2).sum(0))
    mri = np.where(r < 10, np.clip(60 + 8 * r, 0, 255), np.abs(np.sin(r * 7)) * 3).round()
    np.save(tmp_path / "mri.npy", mri.astype(np.uint8))
    ct = np.where(r < 10, 40.0, -1000.0)
    ct[r < 5] = 1200.0
    np.save(tmp_path / "ct.npy", ct.astype(np.int16))
    opts = dict(size=(32, 32), engine="inline")

    def tf_of(name):
        res = volume_render(str(tmp_path / f"{name}.npy"), str(tmp_path / f"{name}.png"),
                            **opts, overwrite=True)
        return res.report["volume_render"]["tf"]

    rep = tf_of("mri")
    assert rep["name"] == "auto (mr-default)"
    assert rep["range"] == [float(mri.min()), float(mri.max())]
    want = P.choose("auto", lambda: histogram([mri])).resolve(
        (float(mri.min()), float(mri.max())), float(np.sqrt(3) * 23))
    np.testing.assert_allclose(np.array(rep["points"])[:, 0], want.xs, atol=1e-6)
    rep = tf_of("ct")
    assert rep["name"] == "auto (ct-auto)" and rep["range"] == [-1000.0, 1200.0]
    monkeypatch.setattr(vr, "VISIBLE_SCAN_BYTES", 0)
    rep2 = tf_of("ct")
    assert rep2 == rep


def test_the_readmes_transfer_function_file(tmp_path):
    """The README's example file loads as the table says: data units, opacity
    per world unit, linear between points and constant beyond; "name" is kept."""
    import os
    import re

    from mrviz.kernels.transfer import load

    text = open(os.path.join(os.path.dirname(__file__), "..", "README.md")).read()
    block = re.search(r"A transfer function of your own.*?```json\n(.*?)```", text, re.S).group(1)
    doc = json.loads(block)
    doc["name"] = "mine"
    (tmp_path / "my.json").write_text(json.dumps(doc))
    tf = load(str(tmp_path / "my.json"))
    assert tf.name == "mine"
    r = tf.resolve((0.0, 248.0), 400.0)  # per world unit: the diagonal changes nothing
    rgb, sigma = r(np.array([-5.0, 30.0, 90.0, 120.0, 200.0]))
    np.testing.assert_allclose(sigma, [0.0, 0.25, 2.75, 5.0, 5.0])
    np.testing.assert_allclose(rgb[1], [0.45, 0.25, 0.2])
    np.testing.assert_allclose(rgb[4], [1.0, 0.95, 0.9])
