"""The raw-volume sidecar and --axes: a volume of known asymmetric shape must
come out with the right proportions, whichever way its files list the axes.

The truth is the box's world size, computed here by hand from the voxel
counts and spacings; the check is the aspect ratio of its silhouette in a
rendered PNG (orthographic views along z and along x)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from mrviz.cli import main
from mrviz.errors import InputError
from mrviz.io.volume import SIDECAR_KEYS, open_volume

# the grid a[z, y, x]: 6 x 10 x 18 voxels, spacing z 3, y 1, x 0.25
NZ, NY, NX = 6, 10, 18
SZ, SY, SX = 3.0, 1.0, 0.25


def box() -> np.ndarray:
    """1 inside, 0 on the outer layer of voxels: the 0.5 isosurface is a box
    from half a voxel to n - 1.5 voxels along each axis."""
    a = np.zeros((NZ, NY, NX), np.float32)
    a[1:-1, 1:-1, 1:-1] = 1.0
    return a


# world extents of the 0.5 isosurface: n - 2 voxels along each axis
EXTENT = {"x": (NX - 2) * SX, "y": (NY - 2) * SY, "z": (NZ - 2) * SZ}


def silhouette_aspect(png) -> float:
    """Width / height of the bounding box of the non-transparent pixels."""
    a = np.asarray(Image.open(png))[..., 3]
    ys, xs = np.nonzero(a > 0)
    return (xs.max() - xs.min() + 1) / (ys.max() - ys.min() + 1)


def render(tmp_path, volume, name, *extra, azimuth=0.0) -> float:
    out = tmp_path / f"{name}.png"
    rc = main(["isosurface", str(volume), "--levels", "0.5", "--render", str(out),
               "--size", "200x200", "--ortho", "--azimuth", str(azimuth), "--elevation", "0",
               "--up", "y", "--engine", "inline", "--no-progress", *extra])
    assert rc == 0
    return silhouette_aspect(out)


def write(tmp_path, name, data: np.ndarray, meta: dict):
    p = tmp_path / name
    data.tofile(p)
    (tmp_path / (name + ".json")).write_text(json.dumps(meta))
    return p


def check_proportions(tmp_path, volume, name, *extra) -> None:
    # looking down -z: x across, y up; looking along -x (azimuth 90): z across
    front = render(tmp_path, volume, name + "-front", *extra)
    side = render(tmp_path, volume, name + "-side", *extra, azimuth=90.0)
    tol = 0.06  # a pixel or two of 200
    assert front == pytest.approx(EXTENT["x"] / EXTENT["y"], rel=tol)
    assert side == pytest.approx(EXTENT["z"] / EXTENT["y"], rel=tol)


@pytest.mark.parametrize("key", ["order", "axes"])
def test_sidecar_listing_slowest_first(tmp_path, key):
    p = write(tmp_path, "zyx.raw", box(), {"shape": [NZ, NY, NX], "dtype": "float32",
                                           "spacing": [SZ, SY, SX], key: "zyx"})
    check_proportions(tmp_path, p, "zyx")


def test_sidecar_listing_fastest_first(tmp_path):
    p = write(tmp_path, "xyz.raw", box(), {"shape": [NX, NY, NZ], "dtype": "<f4",
                                           "spacing": [SX, SY, SZ], "order": "xyz",
                                           "origin": [5, -2, 7]})
    check_proportions(tmp_path, p, "xyz")
    v = open_volume(str(p))
    assert v.origin == (5, -2, 7) and v.shape == (NZ, NY, NX)


def test_axes_option_overrides_the_sidecar(tmp_path):
    # the sidecar lists x first but says nothing; --axes xyz tells
    p = write(tmp_path, "v.raw", box(), {"shape": [NX, NY, NZ], "dtype": "float32"})
    check_proportions(tmp_path, p, "opt", "--axes", "xyz", "--spacing", str(SX), str(SY),
                      str(SZ))


def test_npy_axes_names_the_array_axes(tmp_path):
    p = tmp_path / "xyz.npy"
    np.save(p, box().transpose(2, 1, 0).copy())  # a[x, y, z]
    check_proportions(tmp_path, p, "npy", "--axes", "xyz", "--spacing", str(SX), str(SY),
                      str(SZ))


def test_big_endian_scaled_int16(tmp_path):
    stored = (box() * 100 - 1024).astype(">i2")
    p = write(tmp_path, "ct.raw", stored, {"shape": [NZ, NY, NX], "dtype": "int16",
                                           "byte_order": "big", "slope": 0.5,
                                           "intercept": 512.0})
    v = open_volume(str(p))
    want = stored.astype(np.float64) * 0.5 + 512.0
    np.testing.assert_allclose(v.read_slab(0, NZ), want)
    assert v.data_range() == (want.min(), want.max())


# --------------------------------------------------------------------------- refusals


def test_unknown_key_names_it_and_the_known_ones(tmp_path):
    p = write(tmp_path, "v.raw", box(), {"shape": [NZ, NY, NX], "dtype": "float32",
                                         "spaceing": [1, 1, 1]})
    with pytest.raises(InputError) as e:
        open_volume(str(p))
    msg = str(e.value)
    assert "'spaceing'" in msg and all(k in msg for k in SIDECAR_KEYS)


def test_anisotropic_spacing_without_order_is_refused(tmp_path):
    p = write(tmp_path, "v.raw", box(), {"shape": [NZ, NY, NX], "dtype": "float32",
                                         "spacing": [SZ, SY, SX]})
    with pytest.raises(InputError, match='does not say their order: add "order": "zyx"'):
        open_volume(str(p))
    # isotropic: nothing to misread
    (tmp_path / "v.raw.json").write_text(json.dumps({"shape": [NZ, NY, NX], "dtype": "float32",
                                                     "spacing": [2, 2, 2]}))
    assert open_volume(str(p)).spacing == (2, 2, 2)


@pytest.mark.parametrize("meta, match", [
    ({"order": "yxz"}, '"order" must be "zyx"'),
    ({"order": "zyx", "axes": "xyz"}, "disagree"),
    ({"dtype": "<i2", "byte_order": "big"}, "little-endian but byte_order says 'big'"),
    ({"byte_order": "middle"}, "byte_order must be"),
    ({"slope": 0}, "slope must not be 0"),
    ({"intercept": "x"}, "intercept must be a finite number"),
    ({"up": "w"}, "up must be x, y or z"),
    ({"order": "zyx", "spacing": [1, -1, 1]}, "spacing must be positive"),
])
def test_bad_sidecar_values(tmp_path, meta, match):
    full = {"shape": [NZ, NY, NX], "dtype": "int16", **meta}
    p = write(tmp_path, "v.raw", box().astype(np.int16), full)
    with pytest.raises(InputError, match=match):
        open_volume(str(p))


def test_axes_refused_for_nifti_and_bad_for_npy(tmp_path, capsys):
    import nibabel as nib

    nib.save(nib.Nifti1Image(box(), np.eye(4)), tmp_path / "b.nii")
    rc = main(["isosurface", str(tmp_path / "b.nii"), "--levels", "0.5", "-o",
               str(tmp_path / "o"), "--axes", "xyz", "--engine", "inline"])
    assert rc == 2 and "NIfTI header fixes the axis order" in capsys.readouterr().err
    np.save(tmp_path / "b.npy", box())
    with pytest.raises(InputError, match="permutation"):
        open_volume(str(tmp_path / "b.npy"), axes="xyy")


def test_nifti_orientation_gives_up_and_front(tmp_path):
    import nibabel as nib

    # i -> L, j -> I, k -> A (the orientation of the real head scan)
    aff = np.array([[-1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])
    img = nib.Nifti1Image(box(), aff)
    nib.save(img, tmp_path / "o.nii")
    assert nib.aff2axcodes(aff) == ("L", "I", "A")
    v = open_volume(str(tmp_path / "o.nii"))
    assert (v.up, v.front) == ("-y", "z")
    nib.save(nib.Nifti1Image(box(), np.eye(4)), tmp_path / "ras.nii")
    v = open_volume(str(tmp_path / "ras.nii"))
    assert (v.up, v.front) == ("z", "y")
