"""Streaming parsers of the text mesh formats: Wavefront OBJ and ASCII STL.

The file is read in blocks of :data:`BLOCK` bytes cut at a line end. A numba
pass over each block's bytes classifies the lines, parses the face indices
itself (integers, exact) and copies the three coordinate fields of every
vertex line into one space-separated buffer, which numpy converts to floats in
C (``numpy.fromstring``, the same decimal-to-binary rounding as ``float()``).
So time grows with the file's size and memory with the mesh, never with a
Python object per line.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator

import numba
import numpy as np

from mrviz.errors import InputError

BLOCK = 16 << 20  # bytes of text parsed at a time

_NL, _CR, _SP, _TAB, _SLASH, _MINUS, _PLUS = 10, 13, 32, 9, 47, 45, 43
# error codes of the kernels
_OK, _BAD_VERTEX, _BAD_FACE = 0, 1, 2


def _blocks(path: str, block: int) -> Iterator[tuple[np.ndarray, int]]:
    """The file as uint8 blocks that end at a line end (the last may not),
    each with the number of lines before it."""
    lines = 0
    carry = b""
    with open(path, "rb") as f:
        while True:
            data = f.read(block)
            if not data:
                if carry:
                    yield np.frombuffer(carry, np.uint8), lines
                return
            data = carry + data
            cut = data.rfind(b"\n") + 1
            if cut == 0:  # one line longer than a block: keep reading
                carry = data
                continue
            carry = data[cut:]
            buf = np.frombuffer(data, np.uint8, cut)
            yield buf, lines
            lines += int(np.count_nonzero(buf == _NL))


def _floats(text: np.ndarray, count: int) -> np.ndarray | None:
    """``count`` numbers from the space-separated bytes ``text`` as float32,
    or None when a field is not a number."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # older numpy warns and stops at a bad field
            vals = np.fromstring(text.tobytes(), dtype=np.float32, sep=" ")
    except ValueError:  # newer numpy raises
        return None
    return vals if len(vals) == count else None


@numba.njit(cache=True, nogil=True)
def _is_space(c) -> bool:
    return c == _SP or c == _TAB or c == _CR


@numba.njit(cache=True, nogil=True)
def _copy_fields(buf, i, end, out, o, n):
    """Copy the next ``n`` whitespace-separated fields of ``buf[i:end]`` to
    ``out[o:]``, each followed by a space; returns (new o, fields copied)."""
    got = 0
    while got < n:
        while i < end and _is_space(buf[i]):
            i += 1
        if i >= end:
            break
        while i < end and not _is_space(buf[i]):
            out[o] = buf[i]
            o += 1
            i += 1
        out[o] = _SP
        o += 1
        got += 1
    return o, got


@numba.njit(cache=True, nogil=True)
def _obj_block(buf, nv0, faces_out, count_only):
    """One pass over a block of OBJ text.

    Parameters
    ----------
    buf : uint8 (n,)
        Whole lines of the file.
    nv0 : int
        Vertices before this block (for negative, relative face indices).
    faces_out : int64 (m, 3)
        Where the fan-triangulated faces go (ignored with ``count_only``).
    count_only : bool
        First pass: only count vertices and triangles.

    Returns
    -------
    (vertices, triangles, coordinate text (uint8), its length, error, error line)
    """
    n = len(buf)
    vtext = np.empty(0 if count_only else n + 1, np.uint8)
    vlen = 0
    nv = 0
    nt = 0
    line = 0
    i = 0
    while i < n:
        end = i
        while end < n and buf[end] != _NL:
            end += 1
        if end - i >= 2 and (buf[i + 1] == _SP or buf[i + 1] == _TAB):
            kind = buf[i]
            if kind == 118:  # 'v'
                if not count_only:
                    vlen, got = _copy_fields(buf, i + 2, end, vtext, vlen, 3)
                    if got < 3:
                        return nv, nt, vtext, vlen, _BAD_VERTEX, line
                nv += 1
            elif kind == 102:  # 'f'
                j = i + 2
                k = 0
                first = 0
                prev = 0
                while True:
                    while j < end and _is_space(buf[j]):
                        j += 1
                    if j >= end:
                        break
                    neg = False
                    if buf[j] == _MINUS or buf[j] == _PLUS:
                        neg = buf[j] == _MINUS
                        j += 1
                    digits = 0
                    val = 0
                    while j < end and 48 <= buf[j] <= 57:
                        val = val * 10 + (buf[j] - 48)
                        digits += 1
                        j += 1
                    if digits == 0 or val == 0 or (
                            j < end and not _is_space(buf[j]) and buf[j] != _SLASH):
                        return nv, nt, vtext, vlen, _BAD_FACE, line
                    while j < end and not _is_space(buf[j]):  # /vt/vn
                        j += 1
                    idx = nv0 + nv - val if neg else val - 1
                    if k == 0:
                        first = idx
                    elif k >= 2:
                        if not count_only:
                            faces_out[nt, 0] = first
                            faces_out[nt, 1] = prev
                            faces_out[nt, 2] = idx
                        nt += 1
                    prev = idx
                    k += 1
        line += 1
        i = end + 1
    return nv, nt, vtext, vlen, _OK, line


def read_obj_arrays(path: str, block: int = BLOCK) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and fan-triangulated faces of a Wavefront OBJ file (other
    records ignored), streamed.

    Returns
    -------
    vertices : numpy.ndarray, shape (n, 3), float32
    faces : numpy.ndarray, shape (m, 3), int64
        Polygons fanned around their first vertex, in file order; faces with
        fewer than three vertices are dropped.
    """
    verts: list[np.ndarray] = []
    faces: list[np.ndarray] = []
    nv = 0
    for buf, lines in _blocks(path, block):
        bv, bt, _, _, err, at = _obj_block(buf, nv, np.empty((0, 3), np.int64), True)
        if err == _OK:
            out = np.empty((bt, 3), np.int64)
            bv, bt, text, tlen, err, at = _obj_block(buf, nv, out, False)
        if err == _BAD_FACE:
            raise InputError(f"{path}: bad face line in OBJ file (line {lines + at + 1})")
        if err == _BAD_VERTEX:
            raise InputError(f"{path}: bad vertex line in OBJ file (line {lines + at + 1})")
        xyz = _floats(text[:tlen], 3 * bv)
        if xyz is None:
            raise InputError(f"{path}: bad vertex line in OBJ file (a coordinate is not a "
                             f"number, near line {lines + 1})")
        verts.append(xyz.reshape(-1, 3))
        faces.append(out)
        nv += bv
    v = np.concatenate(verts) if verts else np.empty((0, 3), np.float32)
    f = np.concatenate(faces) if faces else np.empty((0, 3), np.int64)
    return v, f


@numba.njit(cache=True, nogil=True)
def _stl_block(buf):
    """The three fields after every ``vertex`` keyword of a block of ASCII
    STL text, as space-separated bytes; returns (vertices, text, length,
    error line or -1)."""
    n = len(buf)
    out = np.empty(n + 1, np.uint8)
    o = 0
    nv = 0
    line = 0
    i = 0
    while i < n:
        end = i
        while end < n and buf[end] != _NL:
            end += 1
        j = i
        while j < end and _is_space(buf[j]):
            j += 1
        if (end - j > 6 and buf[j] == 118 and buf[j + 1] == 101 and buf[j + 2] == 114
                and buf[j + 3] == 116 and buf[j + 4] == 101 and buf[j + 5] == 120
                and _is_space(buf[j + 6])):  # "vertex "
            o, got = _copy_fields(buf, j + 7, end, out, o, 3)
            if got < 3:
                return nv, out, o, line
            nv += 1
        line += 1
        i = end + 1
    return nv, out, o, -1


def iter_ascii_stl(path: str, block: int = BLOCK) -> Iterator[np.ndarray]:
    """Triangles of an ASCII STL file, shape (k, 3, 3) float32, block by block."""
    rest = np.empty((0, 3), np.float32)
    for buf, lines in _blocks(path, block):
        nv, text, tlen, bad = _stl_block(buf)
        if bad >= 0:
            raise InputError(f"{path}: bad vertex line in ASCII STL (line {lines + bad + 1})")
        xyz = _floats(text[:tlen], 3 * nv)
        if xyz is None:
            raise InputError(f"{path}: bad vertex line in ASCII STL (a coordinate is not a "
                             f"number, near line {lines + 1})")
        pts = np.concatenate([rest, xyz.reshape(-1, 3)]) if len(rest) else xyz.reshape(-1, 3)
        whole = len(pts) - len(pts) % 3
        rest = pts[whole:]
        if whole:
            yield pts[:whole].reshape(-1, 3, 3)
    if len(rest):
        raise InputError(f"{path}: ASCII STL has a facet without three vertices")
