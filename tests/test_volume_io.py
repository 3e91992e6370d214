"""Volume readers: raw + sidecar, .npy, NIfTI; slab reads; clear errors."""

from __future__ import annotations

import gzip
import json
import os

import nibabel as nib
import numpy as np
import pytest
from conftest import DATA, unavailable

from mrviz.errors import InputError
from mrviz.io import volume as vio
from mrviz.io.volume import open_volume, write_raw

HEAD = os.path.join(DATA, "t1_head_256.nii.gz")


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("MRVIZ_CACHE", str(tmp_path / "cache"))


def sample(dtype, shape=(7, 5, 6), seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = rng.normal(100, 40, shape)
    return np.clip(a, 0, 250).astype(dtype)


@pytest.mark.parametrize("dtype", ["uint8", "<i2", ">i2", "<u2", ">u2", "<f4", ">f8"])
def test_raw_sidecar_roundtrip_every_dtype_and_byte_order(tmp_path, dtype):
    a = sample(dtype)
    p = str(tmp_path / "v.raw")
    write_raw(p, a, spacing=(0.5, 1, 2), origin=(1, 2, 3))
    assert os.path.getsize(p) == a.nbytes  # exactly the voxels, nothing else
    v = open_volume(p)
    assert v.shape == (7, 5, 6) and v.spacing == (0.5, 1, 2) and v.origin == (1, 2, 3)
    s = v.read_slab(2, 5)
    assert s.dtype.isnative and s.dtype == np.dtype(dtype).newbyteorder("=")
    np.testing.assert_array_equal(s, a[2:5])
    np.testing.assert_array_equal(v.read_slab(0, 7), a)
    assert v.data_range() == (float(a.min()), float(a.max()))
    # the sidecar's own path opens the same volume
    assert open_volume(p + ".json") == v


def test_slab_read_touches_only_its_slices(tmp_path, monkeypatch):
    a = sample("<f4", (40, 8, 9))
    p = str(tmp_path / "v.raw")
    write_raw(p, a)
    v = open_volume(p)
    counts = []
    real = np.fromfile

    def spy(f, dtype=float, count=-1, **kw):
        counts.append(count)
        return real(f, dtype=dtype, count=count, **kw)

    monkeypatch.setattr(vio.np, "fromfile", spy)
    np.testing.assert_array_equal(v.read_slab(10, 13), a[10:13])
    assert counts == [3 * 8 * 9]


def test_npy_c_and_fortran_order(tmp_path):
    a = sample("<u2", (6, 5, 4))
    pc, pf = str(tmp_path / "c.npy"), str(tmp_path / "f.npy")
    np.save(pc, a)
    np.save(pf, np.asfortranarray(a))
    vc, vf = open_volume(pc), open_volume(pf)
    assert vc.axes == "zyx" and vc.shape == (6, 5, 4)
    np.testing.assert_array_equal(vc.read_slab(1, 4), a[1:4])
    # Fortran order: the file's slowest axis is a's last (x), read as the C array a.T
    assert vf.axes == "xyz" and vf.shape == (4, 5, 6)
    np.testing.assert_array_equal(vf.read_slab(0, 4), a.T)
    assert vf.world_permutation() == ([0, 1, 2][::-1], True)
    assert vc.world_permutation() == ([0, 1, 2], False)


def nifti(tmp_path, name, data, zooms=(1.0, 1.0, 1.0), slope=None):
    img = nib.Nifti1Image(data, np.diag([*zooms, 1.0]))
    img.header.set_zooms(zooms)
    if slope is not None:
        img.header.set_slope_inter(*slope)
    p = str(tmp_path / name)
    nib.save(img, p)
    return p


@pytest.mark.parametrize("name", ["v.nii", "v.nii.gz"])
def test_nifti_slabs_match_nibabel(tmp_path, capsys, name):
    data = sample(np.int16, (9, 7, 5))  # (i, j, k)
    p = nifti(tmp_path, name, data, zooms=(0.9, 1.1, 2.0))
    v = open_volume(p)
    err = capsys.readouterr().err
    if name.endswith(".gz"):
        assert "decompressing" in err and v.path.startswith(str(tmp_path / "cache"))
        open_volume(p)  # reused: said once only
        assert "decompressing" not in capsys.readouterr().err
    else:
        assert err == "" and v.path == os.path.abspath(p)
    truth = np.asarray(nib.load(p).dataobj)
    assert v.shape == (5, 7, 9) and v.axes == "zyx"
    assert v.spacing == pytest.approx((0.9, 1.1, 2.0))
    np.testing.assert_array_equal(v.read_slab(1, 3), truth.T[1:3])


def test_nifti_scaling_is_applied(tmp_path):
    data = sample(np.uint8, (4, 4, 4))
    p = nifti(tmp_path, "s.nii", data, slope=(0.5, 10.0))
    v = open_volume(p)
    np.testing.assert_allclose(v.read_slab(0, 4), np.asarray(nib.load(p).dataobj).T)
    assert v.read_slab(0, 1).dtype == np.float32


def test_real_head_volume():
    if not os.path.exists(HEAD):
        unavailable(f"real data not found: {HEAD}")
    v = open_volume(HEAD)
    truth = np.asarray(nib.load(HEAD).dataobj)
    assert v.shape == truth.shape[::-1] and np.dtype(v.dtype) == np.uint8
    np.testing.assert_array_equal(v.read_slab(100, 104), truth.T[100:104])


# --------------------------------------------------------------------------- errors


def test_wrong_sidecar_shape_for_the_file_size(tmp_path):
    p = tmp_path / "v.raw"
    np.zeros((4, 4, 4), np.uint16).tofile(p)
    (tmp_path / "v.raw.json").write_text(json.dumps({"shape": [4, 4, 5], "dtype": "uint16"}))
    with pytest.raises(InputError, match=r"v.raw: sidecar shape \[4, 4, 5\] of uint16 needs 160 "
                                         r"bytes but the file has 128"):
        open_volume(str(p))


@pytest.mark.parametrize("dtype", ["int32", "complex64", "bool", "int64"])
def test_unsupported_dtype(tmp_path, dtype):
    p = tmp_path / "v.raw"
    a = np.zeros((2, 2, 2), dtype)
    a.tofile(p)
    (tmp_path / "v.raw.json").write_text(json.dumps({"shape": [2, 2, 2], "dtype": dtype}))
    with pytest.raises(InputError, match="unsupported voxel dtype"):
        open_volume(str(p))
    np.save(tmp_path / "v.npy", a)
    with pytest.raises(InputError, match="unsupported voxel dtype"):
        open_volume(str(tmp_path / "v.npy"))


def test_other_bad_inputs(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        open_volume(str(tmp_path / "missing.nii"))
    (tmp_path / "x.dat").write_bytes(b"1234")
    with pytest.raises(InputError, match="unknown volume format"):
        open_volume(str(tmp_path / "x.dat"))
    (tmp_path / "x.dat.json").write_text("{not json")
    with pytest.raises(InputError, match="unreadable volume sidecar"):
        open_volume(str(tmp_path / "x.dat"))
    (tmp_path / "x.dat.json").write_text(json.dumps({"dtype": "uint8"}))
    with pytest.raises(InputError, match="no 'shape'"):
        open_volume(str(tmp_path / "x.dat"))
    (tmp_path / "x.dat.json").write_text(json.dumps({"shape": [1, 2, 2], "dtype": "uint8",
                                                     "axes": "xxy"}))
    with pytest.raises(InputError, match='"axes" must be "zyx"'):
        open_volume(str(tmp_path / "x.dat"))
    np.save(tmp_path / "flat.npy", np.zeros((3, 3)))
    with pytest.raises(InputError, match="3-D"):
        open_volume(str(tmp_path / "flat.npy"))
    # a truncated .nii.gz: the header is fine, the voxels end early
    p = nifti(tmp_path, "t.nii", sample(np.float32, (8, 8, 8)))
    raw = open(p, "rb").read()
    with gzip.open(tmp_path / "t.nii.gz", "wb") as f:
        f.write(raw[: len(raw) // 2])
    with pytest.raises(InputError, match="t.nii.gz"):
        open_volume(str(tmp_path / "t.nii.gz"))
