"""PNG writing and DZI pyramids, checked against whole-image downsampling."""

from __future__ import annotations

import os

import numpy as np
import pytest
from PIL import Image

from mrviz.io.image import (
    TileStore,
    adler32_combine,
    build_pyramid,
    encode_png_strip,
    files_dir,
    level_size,
    max_level,
    read_dzi_descriptor,
    read_png,
    write_dzi,
    write_png,
    write_png_strips,
)


def test_png_roundtrip_and_atomic(tmp_path):
    img = np.random.default_rng(0).integers(0, 256, (7, 5, 4), dtype=np.uint8)
    p = str(tmp_path / "a.png")
    write_png(p, img)
    np.testing.assert_array_equal(np.asarray(Image.open(p)), img)
    np.testing.assert_array_equal(read_png(p), img)
    assert os.listdir(tmp_path) == ["a.png"]
    with pytest.raises(TypeError):
        write_png(str(tmp_path / "b.png"), img.astype(np.float32))
    assert os.listdir(tmp_path) == ["a.png"]


def test_dzi_levels_geometry():
    assert max_level(1, 1) == 0
    assert max_level(300, 200) == 9  # 2**9 = 512 >= 300
    assert level_size(300, 200, 9) == (300, 200)
    assert level_size(300, 200, 8) == (150, 100)
    assert level_size(300, 200, 7) == (75, 50)
    assert level_size(300, 200, 6) == (38, 25)
    assert level_size(300, 200, 0) == (1, 1)


def _halve(img):
    """Independent whole-image 2x2 box filter with edge replication (opaque images)."""
    h, w = img.shape[:2]
    a = img.astype(np.float64)
    if h % 2:
        a = np.concatenate([a, a[-1:]], 0)
    if w % 2:
        a = np.concatenate([a, a[:, -1:]], 1)
    return a.reshape(a.shape[0] // 2, 2, a.shape[1] // 2, 2, -1).mean((1, 3))


def test_dzi_pyramid_matches_whole_image_downsampling(tmp_path):
    rng = np.random.default_rng(1)
    h, w, t = 90, 147, 32
    img = rng.integers(0, 256, (h, w, 4), dtype=np.uint8)
    img[..., 3] = 255
    dzi = str(tmp_path / "pic.dzi")
    write_dzi(dzi, img, tile=t)
    meta = read_dzi_descriptor(dzi)
    assert meta == {"width": w, "height": h, "tile": t, "overlap": 0, "format": "png"}
    files = files_dir(dzi)
    assert sorted(os.listdir(files), key=int) == [str(i) for i in range(max_level(w, h) + 1)]
    ref = img.astype(np.float64)
    for level in range(max_level(w, h), -1, -1):
        lw, lh = level_size(w, h, level)
        assert ref.shape[:2] == (lh, lw)
        got = np.zeros((lh, lw, 4))
        ncols, nrows = -(-lw // t), -(-lh // t)
        names = set(os.listdir(os.path.join(files, str(level))))
        assert names == {f"{c}_{r}.png" for c in range(ncols) for r in range(nrows)}
        for r in range(nrows):
            for c in range(ncols):
                tile = read_png(os.path.join(files, str(level), f"{c}_{r}.png"))
                got[r * t:r * t + tile.shape[0], c * t:c * t + tile.shape[1]] = tile
        # each level rounds to uint8 once more than the float reference
        assert np.abs(got - ref).max() <= max_level(w, h) - level + 0.5
        ref = _halve(ref)
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".")]


def test_missing_tiles_are_transparent(tmp_path):
    files = str(tmp_path / "x_files")
    store = TileStore(files, 64, 64, 32)
    full = np.full((32, 32, 4), 255, np.uint8)
    store.write(store.top, 1, 1, full)  # only the bottom-right quarter
    build_pyramid(files, 64, 64, 32)
    top = read_png(os.path.join(files, str(store.top), "0_0.png"))
    assert top.shape == (32, 32, 4) and (top == 0).all()
    parent = read_png(os.path.join(files, str(store.top - 1), "0_0.png"))
    assert (parent[16:, 16:] == 255).all() and (parent[:16, :, 3] == 0).all()
    assert not [f for f in os.listdir(files) if f.startswith(".")]


@pytest.mark.parametrize("channels", [3, 4])
def test_png_from_independent_strips_is_one_valid_zlib_stream(tmp_path, channels):
    """Strips compressed apart and joined decode, by zlib itself (which checks
    the combined Adler-32) and by Pillow, to the image's own filtered rows."""
    import struct
    import zlib

    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (41, 29, channels)).astype(np.uint8)
    img[10:30] = 200  # runs that compress
    cuts = [0, 1, 17, 18, 41]
    strips = [encode_png_strip(img[a:b]) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]
    path = str(tmp_path / "s.png")
    write_png_strips(path, 29, 41, channels, strips)
    np.testing.assert_array_equal(np.asarray(Image.open(path))[..., :channels], img)
    raw = open(path, "rb").read()
    pos, idat = 8, b""
    while pos < len(raw):
        n, kind = struct.unpack(">I4s", raw[pos:pos + 8])
        data = raw[pos + 8:pos + 8 + n]
        assert struct.unpack(">I", raw[pos + 8 + n:pos + 12 + n])[0] == zlib.crc32(kind + data)
        if kind == b"IDAT":
            idat += data
        pos += 12 + n
    rows = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(41, 1 + 29 * channels)
    assert (rows[:, 0] == 1).all()  # Sub filter: undo it by a running sum per channel
    un = np.cumsum(rows[:, 1:].reshape(41, 29, channels).astype(np.int64), axis=1) % 256
    np.testing.assert_array_equal(un.astype(np.uint8), img)
    with pytest.raises(ValueError, match="strips hold"):
        write_png_strips(str(tmp_path / "short.png"), 29, 41, channels, strips[:2])
    assert not os.path.exists(tmp_path / "short.png")
    assert adler32_combine(zlib.adler32(b"ab" * 999), zlib.adler32(b"xyz"), 3) == \
        zlib.adler32(b"ab" * 999 + b"xyz")
