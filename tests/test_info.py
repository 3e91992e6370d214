"""``mrviz info``: every input format, its numbers checked against numpy's
(histogram, range) and against what the files were written with."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mrviz.cli import main
from mrviz.kernels.histogram import Histogram, histogram, otsu


def _info(capsys, path, *extra) -> dict:
    assert main(["info", str(path), "--json", *extra]) == 0
    return json.loads(capsys.readouterr().out)


def test_volume_info_matches_numpy(tmp_path, capsys):
    rng = np.random.default_rng(3)
    # two materials and a background: three modes
    a = np.where(rng.random((20, 24, 28)) < 0.6, rng.normal(10, 2, (20, 24, 28)),
                 np.where(rng.random((20, 24, 28)) < 0.5, rng.normal(60, 4, (20, 24, 28)),
                          rng.normal(120, 5, (20, 24, 28)))).astype(np.float32)
    a[0, 0, :3] = np.nan
    p = tmp_path / "v.raw"
    a.tofile(p)
    (tmp_path / "v.raw.json").write_text(json.dumps(
        {"shape": [20, 24, 28], "dtype": "float32", "order": "zyx", "spacing": [2, 1, 0.5],
         "origin": [9, 8, 7]}))
    d = _info(capsys, p)
    finite = a[np.isfinite(a)]
    counts, edges = np.histogram(finite, bins=256, range=(finite.min(), finite.max()))
    assert d["kind"] == "volume" and d["shape"] == [28, 24, 20] and d["dtype"] == "float32"
    assert d["spacing"] == [0.5, 1, 2] and d["origin"] == [7, 8, 9]
    assert d["bounds"] == [[7, 8, 9], [7 + 27 * 0.5, 8 + 23, 9 + 19 * 2]]
    assert d["values"]["min"] == float(finite.min()) and d["values"]["max"] == float(finite.max())
    assert d["values"]["count"] == finite.size and d["values"]["nonfinite"] == 3
    assert d["histogram"]["counts"] == counts.tolist()
    np.testing.assert_allclose(d["histogram"]["edges"], edges, rtol=1e-6)  # numpy's: float32
    # the three modes, and Otsu's threshold between the background and the rest
    assert [round(m / 10) for m in d["modes"]] == [1, 6, 12]
    assert 15 < d["otsu"] < 55
    assert d["isovalues"][0] == pytest.approx(d["otsu"]) and len(d["isovalues"]) == 2
    assert 65 < d["isovalues"][1] < 115
    assert d["up"] == "z" and "convention" in d["up_from"]
    # the text form says the same
    assert main(["info", str(p)]) == 0
    text = capsys.readouterr().out
    assert "28 x 24 x 20 voxels (x, y, z), float32" in text and "--levels" in text


def test_otsu_against_skimage():
    """Overlapping classes: scikit-image's threshold (within a bin). Classes
    with empty bins between them score the same at every threshold in the gap:
    scikit-image takes the first (the lower class's foot), mrviz the gap's
    middle, which the raw values give."""
    from skimage.filters import threshold_otsu

    rng = np.random.default_rng(5)
    v = np.concatenate([rng.normal(40, 12, 5000), rng.normal(80, 12, 2000)])
    h = histogram([v])
    width = (h.hi - h.lo) / 256
    assert abs(otsu(h) - threshold_otsu(hist=(h.counts, h.centers))) <= width * 1.01
    v = np.concatenate([rng.normal(20, 5, 5000), rng.normal(90, 10, 2000)])
    h = histogram([v])
    width = (h.hi - h.lo) / 256
    lower, upper = v[v < 50].max(), v[v > 50].min()
    assert upper - lower > 5 * width  # a real gap
    t = otsu(h)
    assert abs(t - (lower + upper) / 2) <= width * 1.01
    assert lower <= threshold_otsu(hist=(h.counts, h.centers)) + width <= t


def test_mesh_soup_tetmesh_and_image_info(tmp_path, capsys, data_dir):
    import os

    d = _info(capsys, os.path.join(data_dir, "flange.stl"))
    assert d["kind"] == "mesh" and d["triangles"] == 6468
    assert d["up"] in ("z", "-z") and d["commands"].startswith("mrviz render")
    d = _info(capsys, os.path.join(data_dir, "terrain.stl"))
    assert d["up"] == "z" and "flat" in d["up_from"]
    d = _info(capsys, os.path.join(data_dir, "reactor_tets.vtu"), "--scalar", "Temp")
    assert d["kind"] == "tetmesh" and d["tetrahedra"] == 44832 and d["scalar"] == "Temp"
    import meshio

    temp = np.asarray(meshio.read(os.path.join(data_dir, "reactor_tets.vtu"))
                      .point_data["Temp"], np.float64)
    assert d["values"]["min"] == temp.min() and d["values"]["max"] == temp.max()
    assert d["histogram"]["counts"] == np.histogram(temp, 256, (temp.min(), temp.max()))[0] \
        .tolist()
    assert set(d["scalars"]) == {"AsH3", "CH4", "GaMe3", "H2", "Pres", "Temp", "V"}
    d = _info(capsys, os.path.join(data_dir, "t1_head_256.nii.gz"))
    assert d["shape"] == [256, 256, 256] and (d["up"], d["front"]) == ("-y", "z")
    # a soup and an image
    from mrviz.io.soup import write_soup

    write_soup(str(tmp_path / "t.soup"), np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]],
                                                  np.float32))
    d = _info(capsys, tmp_path / "t.soup")
    assert d["kind"] == "soup" and d["triangles"] == 1 and d["bounds"] == [[0, 0, 0], [1, 1, 0]]
    from PIL import Image

    Image.new("RGBA", (7, 5)).save(tmp_path / "i.png")
    d = _info(capsys, tmp_path / "i.png")
    assert d["kind"] == "image" and d["size"] == [7, 5] and d["report"] is None


def test_info_refuses_what_it_cannot_read(tmp_path, capsys):
    (tmp_path / "x.bin").write_bytes(np.random.default_rng(0).bytes(1000))
    assert main(["info", str(tmp_path / "x.bin")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "binary data of no known format" in err


def test_histogram_quantiles():
    h = Histogram(np.array([10, 0, 30, 60]), np.array([0.0, 1, 2, 3, 4]), 100)
    assert h.quantile(0.1) == pytest.approx(1.0)
    assert h.quantile(0.5) == pytest.approx(3 + 10 / 60)
    # the bins reaching above 2.5: 30 + 60 values, the middle 15 into the last bin
    assert h.quantile(0.5, above=2.5) == pytest.approx(3 + 15 / 60)
