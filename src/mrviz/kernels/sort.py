"""Stable sorting of uint64 keys and gathering of structured records.

numpy's stable sort of uint64 is a timsort (about 1.4 s for 8 M random keys
here), but its default ``np.sort`` of a plain uint64 array is a vectorised
quicksort (x86-simd-sort on AVX-512) more than ten times faster. The engine
sorts every shuffled record stably, so :func:`argsort_keys` packs each key's
leading bits (relative to the smallest key) with the record's index into one
uint64 and sorts that: the index makes the order stable, and the rare records
whose truncated keys tie are put in full-key order afterwards.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def _unpack(packed: np.ndarray, idx_bits: int, keys: np.ndarray, order: np.ndarray,
            sorted_keys: np.ndarray) -> int:
    """Indices out of the packed sort; fix runs of equal truncated keys by a
    stable insertion sort on the full keys. Returns the number of runs fixed."""
    n = packed.shape[0]
    mask = (np.uint64(1) << np.uint64(idx_bits)) - np.uint64(1)
    for i in range(n):
        j = np.int64(packed[i] & mask)
        order[i] = j
        sorted_keys[i] = keys[j]
    fixed = 0
    i = 0
    sh = np.uint64(idx_bits)
    while i < n - 1:
        if (packed[i] >> sh) != (packed[i + 1] >> sh):
            i += 1
            continue
        lo = i
        while i < n - 1 and (packed[i] >> sh) == (packed[i + 1] >> sh):
            i += 1
        hi = i + 1
        fixed += 1
        for a in range(lo + 1, hi):  # insertion sort: stable, runs are tiny
            k, o = sorted_keys[a], order[a]
            b = a - 1
            while b >= lo and sorted_keys[b] > k:
                sorted_keys[b + 1] = sorted_keys[b]
                order[b + 1] = order[b]
                b -= 1
            sorted_keys[b + 1] = k
            order[b + 1] = o
        i = hi
    return fixed


def argsort_keys(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Stable sort of uint64 keys.

    Parameters
    ----------
    keys : numpy.ndarray, shape (n,), uint64

    Returns
    -------
    sorted_keys : numpy.ndarray, shape (n,), uint64
    order : numpy.ndarray, shape (n,), int64
        ``keys[order] == sorted_keys``; equal keys keep their input order.
    """
    keys = np.ascontiguousarray(keys, dtype=np.uint64)
    n = len(keys)
    if n < 2 or not (keys[1:] < keys[:-1]).any():  # already in order (one map run, equal keys)
        return keys.copy(), np.arange(n, dtype=np.int64)
    idx_bits = int(n - 1).bit_length()
    kmin = keys.min()
    span_bits = int(keys.max() - kmin).bit_length()
    shift = max(0, span_bits - (64 - idx_bits))
    packed = keys - kmin
    if shift:
        packed >>= np.uint64(shift)
    packed <<= np.uint64(idx_bits)
    packed |= np.arange(n, dtype=np.uint64)
    packed.sort()
    order = np.empty(n, np.int64)
    sorted_keys = np.empty(n, np.uint64)
    _unpack(packed, idx_bits, keys, order, sorted_keys)
    return sorted_keys, order


@numba.njit(cache=True, nogil=True)
def _gather_rows(src: np.ndarray, order: np.ndarray, dst: np.ndarray) -> None:
    w = src.shape[1]
    for i in range(order.shape[0]):
        k = order[i]
        for j in range(w):
            dst[i, j] = src[k, j]


def gather(values: np.ndarray, order: np.ndarray) -> np.ndarray:
    """``values[order]`` for a 1-D structured (or plain) array, without numpy's
    slow per-element path for wide records.

    Parameters
    ----------
    values : numpy.ndarray, shape (n,)
    order : numpy.ndarray, shape (m,), integer

    Returns
    -------
    numpy.ndarray, shape (m,), same dtype as ``values``
    """
    item = values.dtype.itemsize
    if item == 0 or len(order) < 4096 or not values.flags.c_contiguous:
        return values[order]
    if item % 8 == 0:
        word, width = np.uint64, item // 8
    elif item % 4 == 0:
        word, width = np.uint32, item // 4
    else:
        word, width = np.uint8, item
    src = values.view(word).reshape(len(values), width)
    out = np.empty(len(order), values.dtype)
    _gather_rows(src, np.asarray(order, np.int64), out.view(word).reshape(len(order), width))
    return out


@numba.njit(cache=True, nogil=True)
def _scatter_rows(pid: np.ndarray, nparts: int, keys: np.ndarray, src: np.ndarray,
                  keys_out: np.ndarray, dst: np.ndarray) -> np.ndarray:
    n = pid.shape[0]
    w = src.shape[1]
    bounds = np.zeros(nparts + 1, np.int64)
    for i in range(n):
        bounds[pid[i] + 1] += 1
    for p in range(nparts):
        bounds[p + 1] += bounds[p]
    pos = bounds[:-1].copy()
    for i in range(n):
        p = pid[i]
        j = pos[p]
        pos[p] = j + 1
        keys_out[j] = keys[i]
        for c in range(w):
            dst[j, c] = src[i, c]
    return bounds


def _rows(values: np.ndarray) -> np.ndarray:
    item = values.dtype.itemsize
    for word in (np.uint64, np.uint32, np.uint8):
        size = np.dtype(word).itemsize
        if item % size == 0:
            return values.view(word).reshape(len(values), item // size)
    raise AssertionError  # pragma: no cover


def partition_scatter(pid: np.ndarray, nparts: int, keys: np.ndarray,
                      values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Group records by partition id, stably, in one counting-sort pass.

    Parameters
    ----------
    pid : numpy.ndarray, shape (n,), int64
        Partition of each record, in ``[0, nparts)``.
    keys : numpy.ndarray, shape (n,), uint64
    values : numpy.ndarray, shape (n,), structured

    Returns
    -------
    keys_out, values_out : numpy.ndarray, shape (n,)
        Records of partition ``p`` at ``bounds[p]:bounds[p+1]``, in input order.
    bounds : numpy.ndarray, shape (nparts + 1,), int64
    """
    keys_out = np.empty_like(keys)
    values_out = np.empty(len(values), values.dtype)
    if values.dtype.itemsize == 0 or not values.flags.c_contiguous:
        order = np.argsort(pid, kind="stable")
        bounds = np.zeros(nparts + 1, np.int64)
        np.cumsum(np.bincount(pid, minlength=nparts), out=bounds[1:])
        return keys[order], values[order], bounds
    bounds = _scatter_rows(np.asarray(pid, np.int64), nparts, keys, _rows(values), keys_out,
                           _rows(values_out))
    return keys_out, values_out, bounds


@numba.njit(cache=True, nogil=True)
def _scatter_into(pid: np.ndarray, keys: np.ndarray, src: np.ndarray, pos: np.ndarray,
                  keys_out: np.ndarray, dst: np.ndarray) -> None:
    w = src.shape[1]
    for i in range(pid.shape[0]):
        p = pid[i]
        j = pos[p]
        pos[p] = j + 1
        keys_out[j] = keys[i]
        for c in range(w):
            dst[j, c] = src[i, c]


def partition_scatter_batches(pids: list[np.ndarray], nparts: int, keys: list[np.ndarray],
                              values: list[np.ndarray]
                              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`partition_scatter` of the concatenation of several batches, without
    making the concatenation: each record is copied once, straight into place.

    Parameters
    ----------
    pids, keys, values : list of numpy.ndarray
        Per batch, as for :func:`partition_scatter` (values C-contiguous, one dtype).

    Returns
    -------
    keys_out, values_out, bounds
        As :func:`partition_scatter` of the batches concatenated in order.
    """
    n = sum(len(k) for k in keys)
    counts = np.zeros(nparts, np.int64)
    for pid in pids:
        counts += np.bincount(pid, minlength=nparts)
    bounds = np.zeros(nparts + 1, np.int64)
    np.cumsum(counts, out=bounds[1:])
    keys_out = np.empty(n, keys[0].dtype)
    values_out = np.empty(n, values[0].dtype)
    pos = bounds[:-1].copy()
    dst = _rows(values_out)
    for pid, k, v in zip(pids, keys, values, strict=True):
        if len(k):
            _scatter_into(np.asarray(pid, np.int64), k, _rows(v), pos, keys_out, dst)
    return keys_out, values_out, bounds
