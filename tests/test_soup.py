"""Triangle soup files: records, sidecar and splits."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from mrviz.errors import InputError
from mrviz.io.soup import SoupWriter, read_soup, soup_info, soup_source, write_soup
from mrviz.job import PlanInfo


def _tris(n, seed=0):
    return np.random.default_rng(seed).normal(size=(n, 3, 3)).astype(np.float32)


def test_records_are_36_little_endian_floats(tmp_path):
    p = str(tmp_path / "a.soup")
    t = _tris(5)
    write_soup(p, t)
    raw = np.fromfile(p, "<f4")
    assert os.path.getsize(p) == 5 * 36
    np.testing.assert_array_equal(raw, t.reshape(-1))
    meta = json.load(open(p + ".json"))
    assert meta["count"] == 5 and meta["record_bytes"] == 36
    np.testing.assert_allclose(meta["bounds"], [t.reshape(-1, 3).min(0), t.reshape(-1, 3).max(0)])


def test_scalar_records_are_48_bytes(tmp_path):
    p = str(tmp_path / "s.soup")
    t, s = _tris(4), np.arange(12, dtype=np.float32).reshape(4, 3)
    write_soup(p, t, s)
    raw = np.fromfile(p, "<f4").reshape(4, 12)
    np.testing.assert_array_equal(raw[:, :9], t.reshape(4, 9))
    np.testing.assert_array_equal(raw[:, 9:], s)
    t2, s2 = read_soup(p)
    np.testing.assert_array_equal(t2, t)
    np.testing.assert_array_equal(s2, s)
    assert soup_info(p).scalar_range == (0.0, 11.0)


def test_streaming_writer_bounds_skip_nonfinite(tmp_path):
    p = str(tmp_path / "w.soup")
    a, b = _tris(3, 1), _tris(2, 2)
    b[0, 0, 0] = np.nan
    b[1, 2, 1] = np.inf
    with SoupWriter(p) as w:
        w.write(a)
        w.write(b)
    pts = np.concatenate([a, b]).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(1)]
    info = soup_info(p)
    assert info.count == 5
    np.testing.assert_allclose(info.bounds, [pts.min(0), pts.max(0)])


def test_writer_error_leaves_nothing(tmp_path):
    p = str(tmp_path / "x.soup")
    with pytest.raises(RuntimeError), SoupWriter(p) as w:
        w.write(_tris(2))
        raise RuntimeError("boom")
    assert os.listdir(tmp_path) == []


def test_no_sidecar_scans_bounds(tmp_path):
    p = str(tmp_path / "raw.soup")
    t = _tris(7)
    t.tofile(p)
    info = soup_info(p)
    assert info.count == 7 and not info.scalar
    np.testing.assert_allclose(info.bounds, [t.reshape(-1, 3).min(0), t.reshape(-1, 3).max(0)])


def test_truncated_soup_is_an_input_error(tmp_path):
    p = str(tmp_path / "t.soup")
    write_soup(p, _tris(3))
    with open(p, "r+b") as f:
        f.truncate(3 * 36 - 5)
    with pytest.raises(InputError, match="whole number"):
        soup_info(p)
    with open(p, "r+b") as f:
        f.truncate(2 * 36)
    with pytest.raises(InputError, match="sidecar says 3"):
        soup_info(p)


def test_splits_cover_all_records(tmp_path):
    p = str(tmp_path / "sp.soup")
    t = _tris(100)
    write_soup(p, t)
    src = soup_source(p, split_bytes=36 * 7 + 5)
    splits = src.splits(PlanInfo(src.nbytes, 2, 1 << 29, None, 1 << 20))
    assert len(splits) == 15
    got = np.concatenate([s.read()["v"] for s in splits])
    np.testing.assert_array_equal(got, t)
