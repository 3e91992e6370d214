"""Variable-length values (blobs) carried as fixed-size records.

The engines move :class:`~mrviz.job.Batch` records of one fixed dtype. A value
that is a byte string of any length — a sparse tile block, a partial image —
is cut into *pieces* of ``payload`` bytes, each one record with the blob's key::

    head  uint32   1 on the first piece of a blob, else 0
    size  uint32   payload bytes used in this piece (the last one is short)
    data  V<payload>

Every engine sorts a partition stably by key with ties in map-task order, then
emission order, and cuts reduce chunks only between key groups; the pieces of
one blob therefore arrive together and in order, and no engine needs to know
what a blob is. A blob costs ``ceil(len / payload)`` records: the padding is
less than one piece per blob.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from numba import njit

from mrviz.job import Batch

#: Default piece size: 1 KiB records, padding under 1 KiB per blob.
DEFAULT_PAYLOAD = 1016


def blob_dtype(payload: int = DEFAULT_PAYLOAD) -> np.dtype:
    """The record dtype of blob pieces of ``payload`` bytes (a multiple of 8)."""
    if payload <= 0 or payload % 8:
        raise ValueError(f"blob payload must be a positive multiple of 8, got {payload}")
    return np.dtype([("head", "<u4"), ("size", "<u4"), ("data", f"V{payload}")])


@njit(cache=True, nogil=True)
def _pack(data, offsets, payload, out):
    """Pieces into ``out``: rows of whole records, ``head`` and ``size`` as
    little-endian words in bytes 0..7, the payload from byte 8, the unused rest
    of a short piece zeroed (so equal blobs give equal bytes)."""
    r = 0
    for b in range(offsets.shape[0] - 1):
        lo, hi = offsets[b], offsets[b + 1]
        first = True
        while first or lo < hi:
            n = min(payload, hi - lo)
            h = 1 if first else 0
            for i in range(4):
                out[r, i] = (h >> (8 * i)) & 255
                out[r, 4 + i] = (n >> (8 * i)) & 255
            for i in range(n):  # loops, not slice copies: numba compiles a slice copy
                out[r, 8 + i] = data[lo + i]  # with seconds of error-message code
            for i in range(8 + n, out.shape[1]):
                out[r, i] = 0
            lo += n
            r += 1
            first = False


@njit(cache=True, nogil=True)
def _unpack(raw, size, out):
    """Concatenate the used payload of every record row into ``out``."""
    pos = 0
    for r in range(raw.shape[0]):
        n = size[r]
        for i in range(n):
            out[pos + i] = raw[r, 8 + i]
        pos += n


def pack_blobs(keys: np.ndarray, data: np.ndarray, offsets: np.ndarray,
               dtype: np.dtype) -> Batch:
    """Blobs ``data[offsets[i]:offsets[i + 1]]`` with keys ``keys[i]`` as pieces.

    Parameters
    ----------
    keys : numpy.ndarray, shape (m,), uint64
    data : numpy.ndarray, shape (nbytes,), uint8
        The blobs one after another.
    offsets : numpy.ndarray, shape (m + 1,), int64
    dtype : numpy.dtype
        A :func:`blob_dtype`.

    Returns
    -------
    Batch
        One record per piece, the pieces of a blob consecutive.
    """
    payload = dtype["data"].itemsize
    offsets = np.asarray(offsets, np.int64)
    lengths = np.diff(offsets)
    pieces = np.maximum(1, -(-lengths // payload))
    n = int(pieces.sum())
    values = np.empty(n, dtype)
    raw = values.view(np.uint8).reshape(n, dtype.itemsize)
    _pack(np.ascontiguousarray(data, np.uint8), offsets, payload, raw)
    return Batch(np.repeat(np.asarray(keys, np.uint64), pieces), values)


def unpack_blobs(batch: Batch) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The blobs of a batch of pieces, in record order.

    Returns
    -------
    keys : numpy.ndarray, shape (m,), uint64
        One key per blob.
    data : numpy.ndarray, shape (nbytes,), uint8
    offsets : numpy.ndarray, shape (m + 1,), int64
        Blob ``i`` is ``data[offsets[i]:offsets[i + 1]]``.
    """
    v = batch.values
    n = len(v)
    if n == 0:
        return np.empty(0, np.uint64), np.empty(0, np.uint8), np.zeros(1, np.int64)
    item = v.dtype.itemsize
    raw = np.ascontiguousarray(v).view(np.uint8).reshape(n, item)
    size = v["size"].astype(np.int64)
    data = np.empty(int(size.sum()), np.uint8)
    _unpack(raw, size, data)
    starts = np.flatnonzero(v["head"])
    if len(starts) == 0 or starts[0] != 0:
        raise ValueError("blob pieces out of order: the first piece is not a head")
    ends = np.concatenate([np.cumsum(size)[starts[1:] - 1], [int(size.sum())]])
    offsets = np.concatenate([[0], ends]).astype(np.int64)
    return batch.keys[starts], data, offsets


def blob_groups(batch: Batch) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """``(key, data, offsets)`` per distinct key of a key-sorted batch of pieces:
    the key's blobs are ``data[offsets[i]:offsets[i + 1]]``, in arrival order."""
    keys, data, offsets = unpack_blobs(batch)
    if len(keys) == 0:
        return
    cuts = np.concatenate([[0], np.flatnonzero(np.diff(keys)) + 1, [len(keys)]])
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        lo, hi = int(offsets[a]), int(offsets[b])
        yield int(keys[a]), data[lo:hi], offsets[a:b + 1] - lo
