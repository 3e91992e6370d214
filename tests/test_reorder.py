"""Reordering a soup along the Morton curve: a permutation, in curve order,
the same bytes on every engine, the same picture with a smaller shuffle."""

from __future__ import annotations

import numpy as np
import pytest

from mrviz.api import render, reorder
from mrviz.cli import main as cli
from mrviz.io.soup import read_soup, soup_info, write_soup


def morton_reference(c: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> list[int]:
    """Bit-by-bit interleaving of 21-bit grid coordinates (x lowest)."""
    q = np.clip((c - lo) * ((1 << 21) - 1) / (hi - lo), 0, (1 << 21) - 1).astype(np.int64)
    out = []
    for x, y, z in q:
        code = 0
        for b in range(21):
            code |= ((int(x) >> b) & 1) << (3 * b) | ((int(y) >> b) & 1) << (3 * b + 1) \
                | ((int(z) >> b) & 1) << (3 * b + 2)
        out.append(code)
    return out


def _shuffled_scene(path, n=4000, seed=5):
    rng = np.random.default_rng(seed)
    c = rng.uniform(-1, 1, size=(n, 1, 3))
    tris = (c + rng.normal(scale=0.05, size=(n, 3, 3))).astype(np.float32)
    write_soup(str(path), tris)
    return tris


def test_reorder_is_a_permutation_in_morton_order(engine, tmp_path):
    tris = _shuffled_scene(tmp_path / "in.soup")
    out = str(tmp_path / f"{engine}.soup")
    res = reorder(str(tmp_path / "in.soup"), out, engine=engine, workers=2, reducers=3,
                  split_bytes=36 * 700)
    got, _ = read_soup(out)
    assert res.counters["triangles"] == len(tris)
    key = lambda a: np.sort(a.reshape(len(a), -1).view("V36").ravel())  # noqa: E731
    assert (key(got) == key(tris)).all()  # every triangle exactly once
    info = soup_info(out, scan=False)
    lo, hi = (np.asarray(b, np.float64) for b in info.bounds)
    codes = morton_reference(got.astype(np.float64).mean(axis=1), lo, hi)
    assert all(a <= b for a, b in zip(codes, codes[1:], strict=False))
    ref = str(tmp_path / "ref.soup")
    if engine != "inline":
        reorder(str(tmp_path / "in.soup"), ref, engine="inline", reducers=3,
                split_bytes=36 * 700)
        assert open(out, "rb").read() == open(ref, "rb").read()


def test_reorder_spills_and_keeps_the_bytes(tmp_path):
    _shuffled_scene(tmp_path / "in.soup", n=60000)
    reorder(str(tmp_path / "in.soup"), str(tmp_path / "a.soup"), engine="inline")
    reorder(str(tmp_path / "in.soup"), str(tmp_path / "b.soup"), engine="local", workers=2,
            reducers=1, memory=16 << 20, split_bytes=36 * 5000)
    assert open(tmp_path / "a.soup", "rb").read() == open(tmp_path / "b.soup", "rb").read()


def test_morton_order_renders_the_same_picture_with_a_smaller_shuffle(tmp_path, capsys):
    _shuffled_scene(tmp_path / "in.soup", n=20000)
    assert cli(["convert", str(tmp_path / "in.soup"), "-o", str(tmp_path / "m.soup"),
                "--order", "morton", "--engine", "inline"]) == 0
    assert "20,000 triangles in morton order" in capsys.readouterr().out
    kw = dict(size=(256, 256), engine="inline", split_bytes=36 * 2000, tile=32)
    a = render(str(tmp_path / "in.soup"), str(tmp_path / "a.png"), **kw)
    b = render(str(tmp_path / "m.soup"), str(tmp_path / "b.png"), **kw)
    assert open(tmp_path / "a.png", "rb").read() == open(tmp_path / "b.png", "rb").read()
    shuffled = a.report["steps"][0]["map"]["bytes_out"]
    ordered = b.report["steps"][0]["map"]["bytes_out"]
    assert ordered < 0.7 * shuffled


def test_reorder_refuses_bad_input(tmp_path):
    from mrviz.errors import InputError

    with pytest.raises(InputError, match="no such file"):
        reorder(str(tmp_path / "missing.soup"), str(tmp_path / "o.soup"))
    _shuffled_scene(tmp_path / "in.soup", n=10)
    with pytest.raises(InputError, match="order"):
        reorder(str(tmp_path / "in.soup"), str(tmp_path / "o.soup"), order="hilbert")
