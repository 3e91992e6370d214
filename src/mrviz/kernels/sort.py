"""Stable sorting of uint64 keys and gathering of structured records.

numpy's stable sort of uint64 is a timsort (about 1.4 s for 8 M random keys
here); the engine sorts every shuffled record, so it uses an LSD radix sort
instead: 11-bit digits, one histogram pass for all digits, and digits on which
all keys agree skipped (keys of one range partition share their high bits).
"""

from __future__ import annotations

import numba
import numpy as np

_BITS = 11
_RADIX = 1 << _BITS
_PASSES = 6  # 6 * 11 = 66 >= 64 bits


@numba.njit(cache=True, nogil=True)
def _radix_argsort(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = keys.shape[0]
    mask = np.uint64(_RADIX - 1)
    hist = np.zeros((_PASSES, _RADIX), np.int64)
    for i in range(n):
        k = keys[i]
        for p in range(_PASSES):
            hist[p, (k >> np.uint64(p * _BITS)) & mask] += 1
    kcur = keys.copy()
    icur = np.arange(n).astype(np.int64)
    ktmp = np.empty_like(kcur)
    itmp = np.empty_like(icur)
    offs = np.empty(_RADIX, np.int64)
    for p in range(_PASSES):
        h = hist[p]
        trivial = False
        for d in range(_RADIX):
            if h[d] == n:
                trivial = True
                break
            if h[d] != 0:
                break
        if trivial:
            continue
        total = 0
        for d in range(_RADIX):
            offs[d] = total
            total += h[d]
        shift = np.uint64(p * _BITS)
        for i in range(n):
            k = kcur[i]
            d = (k >> shift) & mask
            pos = offs[d]
            offs[d] = pos + 1
            ktmp[pos] = k
            itmp[pos] = icur[i]
        kcur, ktmp = ktmp, kcur
        icur, itmp = itmp, icur
    return kcur, icur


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
    if len(keys) < 2048:
        order = np.argsort(keys, kind="stable")
        return keys[order], order
    return _radix_argsort(np.ascontiguousarray(keys, dtype=np.uint64))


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
