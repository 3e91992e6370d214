"""Blob pieces: the record layout read back through numpy's own field access."""

import numpy as np

from mrviz.blobs import blob_dtype, pack_blobs, unpack_blobs


def test_pieces_have_head_size_payload_and_zero_padding():
    rng = np.random.default_rng(0)
    dt = blob_dtype(16)
    lengths = [0, 1, 16, 17, 40]
    blobs = [rng.integers(0, 256, n).astype(np.uint8) for n in lengths]
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    keys = np.array([5, 3, 9, 9, 1], np.uint64)
    b = pack_blobs(keys, np.concatenate(blobs), offsets, dt)
    pieces = [max(1, -(-n // 16)) for n in lengths]  # ceil, one piece for an empty blob
    assert len(b) == sum(pieces)
    np.testing.assert_array_equal(b.keys, np.repeat(keys, pieces))
    r = 0
    for blob, m in zip(blobs, pieces, strict=True):
        for j in range(m):
            part = blob[16 * j:16 * (j + 1)]
            assert b.values["head"][r] == (j == 0)
            assert b.values["size"][r] == len(part)
            data = np.frombuffer(b.values["data"][r], np.uint8)
            np.testing.assert_array_equal(data[:len(part)], part)
            assert not data[len(part):].any()
            r += 1
    k, data, off = unpack_blobs(b)
    np.testing.assert_array_equal(k, keys)
    np.testing.assert_array_equal(off, offsets)
    np.testing.assert_array_equal(data, np.concatenate(blobs))
