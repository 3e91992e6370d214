"""Mesh files: PLY (binary and ASCII), OBJ and STL in; binary PLY out.

Readers give a :class:`Mesh`: vertices ``(n, 3)`` float32 and triangular faces
``(m, 3)`` int64 (polygons are fan-triangulated), plus per-vertex normals and a
per-vertex scalar when the file has them. :func:`mesh_to_soup` streams a mesh
file into a triangle soup without building the whole soup in memory next to
the mesh.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass

import numba
import numpy as np

from mrviz.errors import InputError
from mrviz.io.atomic import atomic_path

MESH_EXTENSIONS = (".ply", ".obj", ".stl")

#: PLY vertex properties taken as the per-vertex scalar, in order of preference.
SCALAR_NAMES = ("scalar", "value", "s", "intensity", "quality", "confidence")


@dataclass
class Mesh:
    """An indexed triangle mesh.

    Attributes
    ----------
    vertices : numpy.ndarray, shape (n, 3), float32
    faces : numpy.ndarray, shape (m, 3), int64
    normals : numpy.ndarray, shape (n, 3), float32, or None
    scalars : numpy.ndarray, shape (n,), float32, or None
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None = None
    scalars: np.ndarray | None = None

    def triangles(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Vertex coordinates of faces ``start:stop``, shape (k, 3, 3) float32."""
        return self.vertices[self.faces[start:stop]]


# --------------------------------------------------------------------------- writing


#: Bytes of the header of every PLY mrviz writes: padded (inside its comment
#: line) to a fixed size, so a streaming writer can reserve it, write the
#: vertices behind it and fill in the counts when it knows them.
PLY_HEADER_BYTES = 512
#: PLY face record: ``list uchar int vertex_indices`` with three indices.
PLY_FACE_DTYPE = np.dtype([("n", "u1"), ("i", "<i4", (3,))])


def ply_vertex_dtype(normals: bool) -> np.dtype:
    """PLY vertex record: ``x y z`` (and ``nx ny nz``) little-endian float32."""
    names = ["x", "y", "z"] + (["nx", "ny", "nz"] if normals else [])
    return np.dtype([(n, "<f4") for n in names])


def ply_header(n_vertices: int, n_faces: int, normals: bool) -> bytes:
    """The binary little-endian PLY header of ``n_vertices`` vertices (with or
    without normals) and ``n_faces`` triangles, exactly :data:`PLY_HEADER_BYTES` long."""
    if n_vertices >= 2**31:
        raise ValueError("too many vertices for int32 PLY indices")
    body = [f"element vertex {int(n_vertices)}"]
    body += [f"property float {n}" for n in ply_vertex_dtype(normals).names]
    body += [f"element face {int(n_faces)}", "property list uchar int vertex_indices",
             "end_header"]
    head, comment = "ply\nformat binary_little_endian 1.0\n", "comment written by mrviz"
    tail = "\n" + "\n".join(body) + "\n"
    pad = PLY_HEADER_BYTES - len(head) - len(comment) - len(tail)
    return (head + comment + " " * pad + tail).encode("ascii")


def copy_range(src: str, dst, offset: int, nbytes: int) -> None:
    """Append ``nbytes`` of file ``src`` from ``offset`` to the open file ``dst``
    (in the kernel where it can: ``copy_file_range``)."""
    dst.flush()
    with open(src, "rb") as s:
        left = nbytes
        try:
            while left > 0:
                n = os.copy_file_range(s.fileno(), dst.fileno(), min(left, 1 << 30),
                                       offset + nbytes - left)
                if n == 0:
                    raise OSError(f"{src}: shorter than its part tables say")
                left -= n
        except (AttributeError, OSError) as e:
            if isinstance(e, OSError) and "shorter" in str(e):
                raise
            s.seek(offset + nbytes - left)
            while left > 0:
                data = s.read(min(16 << 20, left))
                if not data:
                    raise OSError(f"{src}: shorter than its part tables say") from None
                dst.write(data)
                left -= len(data)
    dst.seek(0, os.SEEK_END)


def write_ply(
    path: str,
    vertices: np.ndarray,
    faces: np.ndarray,
    normals: np.ndarray | None = None,
) -> None:
    """Write a binary little-endian PLY file atomically.

    Parameters
    ----------
    path : str
    vertices : numpy.ndarray, shape (n, 3)
        Written as float32 ``x y z``.
    faces : numpy.ndarray, shape (m, 3), integer
        Vertex indices, written as ``list uchar int vertex_indices``.
    normals : numpy.ndarray, shape (n, 3), optional
        Written as float32 ``nx ny nz``.
    """
    vertices = np.asarray(vertices)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must have shape (n, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must have shape (m, 3), got {faces.shape}")
    n, m = len(vertices), len(faces)
    if m and (faces.min() < 0 or faces.max() >= n):
        raise ValueError("face indices out of range of the vertices")
    if normals is not None:
        normals = np.asarray(normals)
        if normals.shape != vertices.shape:
            raise ValueError(f"normals must have shape {vertices.shape}, got {normals.shape}")
    header = ply_header(n, m, normals is not None)  # checks the vertex count
    vrec = np.empty((n, 3 if normals is None else 6), "<f4")
    vrec[:, :3] = vertices
    if normals is not None:
        vrec[:, 3:] = normals
    frec = np.empty(m, PLY_FACE_DTYPE)
    frec["n"] = 3
    frec["i"] = faces
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(header)
        vrec.tofile(f)
        frec.tofile(f)


# --------------------------------------------------------------------------- PLY

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


@dataclass
class _PlyElement:
    name: str
    count: int
    props: list  # (name, type) or (name, count_type, item_type) for lists

    def scalar_dtype(self, endian: str) -> np.dtype | None:
        if any(len(p) == 3 for p in self.props):
            return None
        return np.dtype([(p[0], endian + p[1]) for p in self.props])


@dataclass
class _PlyHeader:
    fmt: str  # "ascii", "<" or ">"
    elements: list
    data_offset: int


def _parse_ply_header(path: str, f) -> _PlyHeader:
    magic = f.readline(16)
    if magic.strip() != b"ply":
        raise InputError(f"{path}: not a PLY file (no 'ply' magic line)")
    fmt = None
    elements: list[_PlyElement] = []
    while True:
        raw = f.readline(_PLY_MAX_HEADER)
        if not raw:
            raise InputError(f"{path}: PLY header has no end_header line")
        if f.tell() > _PLY_MAX_HEADER:
            raise InputError(f"{path}: PLY header longer than {_PLY_MAX_HEADER >> 10} KiB "
                             "(not a PLY header)")
        line = raw.decode("ascii", "replace").strip()
        if not line or line.startswith(("comment", "obj_info")):
            continue
        parts = line.split()
        try:
            if parts[0] == "format":
                fmt = {"ascii": "ascii", "binary_little_endian": "<",
                       "binary_big_endian": ">"}[parts[1]]
            elif parts[0] == "element":
                if int(parts[2]) < 0:
                    raise ValueError(parts[2])
                elements.append(_PlyElement(parts[1], int(parts[2]), []))
            elif parts[0] == "property":
                if parts[1] == "list":
                    elements[-1].props.append(
                        (parts[4], _PLY_TYPES[parts[2]], _PLY_TYPES[parts[3]]))
                else:
                    elements[-1].props.append((parts[2], _PLY_TYPES[parts[1]]))
            elif parts[0] == "end_header":
                break
            else:
                raise KeyError(parts[0])
        except (KeyError, IndexError, ValueError):
            raise InputError(f"{path}: bad PLY header line {line!r}") from None
    if fmt is None:
        raise InputError(f"{path}: PLY header has no format line")
    hdr = _PlyHeader(fmt, elements, f.tell())
    _check_ply_counts(path, hdr, os.fstat(f.fileno()).st_size)
    return hdr


#: A PLY header is a few hundred bytes; more is not a PLY file.
_PLY_MAX_HEADER = 1 << 20


def _check_ply_counts(path: str, hdr: _PlyHeader, size: int) -> None:
    """Refuse element counts the file is too small to hold, before anything is
    allocated: a binary record takes at least its scalar bytes (a list at least
    its count field), an ASCII record at least two bytes per value."""
    have = size - hdr.data_offset
    need = 0
    for el in hdr.elements:
        if hdr.fmt == "ascii":
            per = 2 * len(el.props)
        else:
            per = sum(np.dtype(p[1]).itemsize for p in el.props)
        need += el.count * per
        if need > have:
            raise InputError(
                f"{path}: PLY header claims {el.count:,} {el.name} records, which need at "
                f"least {need:,} bytes, but the file has {have:,} after its header "
                "(truncated or corrupt file)")


@numba.njit(cache=True, nogil=True)
def _scan_lists(buf, pos, count, csize, cbig, isize):
    """Byte offset of each list record of a binary PLY element with one list
    property (count of ``csize`` bytes); returns
    (starts (count,), lengths (count,), end position)."""
    starts = np.empty(count, np.int64)
    lens = np.empty(count, np.int64)
    for i in range(count):
        if pos + csize > len(buf):
            return starts, lens, -1
        c = 0
        for b in range(csize):
            byte = buf[pos + (csize - 1 - b if cbig else b)]
            c |= np.int64(byte) << (8 * b)
        starts[i] = pos + csize
        lens[i] = c
        pos += csize + c * isize
    return starts, lens, pos


def _fan(polys: list[np.ndarray]) -> np.ndarray:
    out = [p[:, [0, k, k + 1]] for p in polys for k in range(1, p.shape[1] - 1)]
    if not out:
        return np.empty((0, 3), np.int64)
    return np.concatenate(out).astype(np.int64)


def _faces_from_lists(idx: np.ndarray, lens: np.ndarray) -> np.ndarray:
    """Fan-triangulate flat list items ``idx`` with lengths ``lens``."""
    offs = np.concatenate([[0], np.cumsum(lens)])
    polys = []
    for k in np.unique(lens):
        if k < 3:
            continue
        sel = np.flatnonzero(lens == k)
        rows = offs[sel][:, None] + np.arange(k)[None, :]
        polys.append(idx[rows])
    return _fan(polys)


def _read_ply_binary(path: str, f, hdr: _PlyHeader) -> dict:
    e = hdr.fmt
    out: dict = {}
    buf = None
    pos = hdr.data_offset
    for el in hdr.elements:
        dt = el.scalar_dtype(e)
        if dt is not None:
            f.seek(pos)
            data = np.fromfile(f, dtype=dt, count=el.count)
            if len(data) != el.count:
                raise InputError(f"{path}: PLY file is truncated in element '{el.name}'")
            out[el.name] = data
            pos += dt.itemsize * el.count
            continue
        lists = [p for p in el.props if len(p) == 3]
        if len(lists) != 1 or len(el.props) != 1:
            raise InputError(
                f"{path}: PLY element '{el.name}' mixes list and other properties "
                "(not supported)")
        name, ctype, itype = lists[0]
        # Fast path: every list has length 3.
        fdt = np.dtype([("n", e + ctype), ("i", e + itype, (3,))])
        f.seek(pos)
        data = np.fromfile(f, dtype=fdt, count=el.count)
        if len(data) == el.count and (data["n"] == 3).all():
            out[el.name] = data["i"].astype(np.int64)
            pos += fdt.itemsize * el.count
            continue
        if buf is None:
            f.seek(0)
            buf = np.frombuffer(f.read(), dtype=np.uint8)
        csize, isize = np.dtype(ctype).itemsize, np.dtype(itype).itemsize
        starts, lens, end = _scan_lists(buf, pos, el.count, csize, e == ">", isize)
        if end < 0 or end > len(buf):
            raise InputError(f"{path}: PLY file is truncated in element '{el.name}'")
        total = int(lens.sum())
        idx = np.empty(total, np.int64)
        item = np.dtype(e + itype)
        k = 0
        for s, n in zip(starts.tolist(), lens.tolist(), strict=True):
            idx[k:k + n] = np.frombuffer(buf, dtype=item, count=n, offset=s)
            k += n
        out[el.name] = (idx, lens)
        pos = end
    return out


def _read_ply_ascii(path: str, f, hdr: _PlyHeader) -> dict:
    f.seek(hdr.data_offset)
    tokens = f.read().split()
    out: dict = {}
    t = 0
    for el in hdr.elements:
        dt = el.scalar_dtype("<")
        if dt is not None:
            k = len(el.props) * el.count
            if t + k > len(tokens):
                raise InputError(f"{path}: PLY file is truncated in element '{el.name}'")
            try:
                vals = np.array(tokens[t:t + k], dtype=np.float64).reshape(el.count, -1)
            except ValueError:
                raise InputError(f"{path}: bad number in PLY element '{el.name}'") from None
            rec = np.empty(el.count, dt)
            for j, p in enumerate(el.props):
                rec[p[0]] = vals[:, j]
            out[el.name] = rec
            t += k
            continue
        if len(el.props) != 1:
            raise InputError(
                f"{path}: PLY element '{el.name}' mixes list and other properties "
                "(not supported)")
        idx, lens = [], np.empty(el.count, np.int64)
        try:
            for i in range(el.count):
                n = int(tokens[t])
                lens[i] = n
                idx.extend(int(x) for x in tokens[t + 1:t + 1 + n])
                t += 1 + n
        except (IndexError, ValueError):
            raise InputError(f"{path}: PLY element '{el.name}' is truncated or malformed") \
                from None
        out[el.name] = (np.asarray(idx, np.int64), lens)
    return out


def read_ply(path: str) -> Mesh:
    """Read a PLY mesh (ASCII, binary little- or big-endian)."""
    with open(path, "rb") as f:
        hdr = _parse_ply_header(path, f)
        if hdr.fmt == "ascii":
            data = _read_ply_ascii(path, f, hdr)
        else:
            data = _read_ply_binary(path, f, hdr)
    if "vertex" not in data:
        raise InputError(f"{path}: PLY file has no vertex element")
    v = data["vertex"]
    names = v.dtype.names
    if not {"x", "y", "z"} <= set(names):
        raise InputError(f"{path}: PLY vertices have no x, y, z properties")
    verts = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float32)
    normals = None
    if {"nx", "ny", "nz"} <= set(names):
        normals = np.stack([v["nx"], v["ny"], v["nz"]], axis=1).astype(np.float32)
    scalars = next((v[s].astype(np.float32) for s in SCALAR_NAMES if s in names), None)
    faces = data.get("face", np.empty((0, 3), np.int64))
    if isinstance(faces, tuple):
        faces = _faces_from_lists(*faces)
    _check_faces(path, faces, len(verts))
    return Mesh(verts, faces, normals, scalars)


def _check_faces(path: str, faces: np.ndarray, n: int) -> None:
    if len(faces) and (faces.min() < 0 or faces.max() >= n):
        raise InputError(f"{path}: face refers to a vertex that does not exist (of {n})")


# --------------------------------------------------------------------------- OBJ


def read_obj(path: str) -> Mesh:
    """Read the vertices and faces of a Wavefront OBJ file (other records
    ignored), streamed by :mod:`mrviz.io.mesh_text`."""
    from mrviz.io.mesh_text import read_obj_arrays

    verts, faces = read_obj_arrays(path)
    _check_faces(path, faces, len(verts))
    return Mesh(verts, faces)


# --------------------------------------------------------------------------- STL

_STL_DTYPE = np.dtype([("n", "<f4", (3,)), ("v", "<f4", (3, 3)), ("attr", "<u2")])


def _stl_is_binary(path: str) -> tuple[bool, int]:
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        head = f.read(84)
    if len(head) >= 84:
        n = int(np.frombuffer(head, "<u4", 1, 80)[0])
        if size == 84 + 50 * n:
            return True, n
    if head.lstrip().startswith(b"solid"):
        return False, 0
    raise InputError(f"{path}: not an STL file (size does not match a binary STL, no 'solid')")


def iter_stl(path: str, chunk: int = 1 << 20) -> Iterator[np.ndarray]:
    """Yield the triangles of an STL file, shape (k, 3, 3) float32, in chunks."""
    binary, n = _stl_is_binary(path)
    if binary:
        with open(path, "rb") as f:
            f.seek(84)
            for _ in range(0, n, chunk):
                rec = np.fromfile(f, dtype=_STL_DTYPE, count=chunk)
                yield np.ascontiguousarray(rec["v"])
        return
    from mrviz.io.mesh_text import iter_ascii_stl

    yield from iter_ascii_stl(path)


def read_stl(path: str) -> Mesh:
    """Read an STL file (binary or ASCII). STL has no shared vertices: every
    triangle gets its own three."""
    tris = np.concatenate(list(iter_stl(path)) or [np.empty((0, 3, 3), np.float32)])
    m = len(tris)
    return Mesh(tris.reshape(-1, 3), np.arange(3 * m, dtype=np.int64).reshape(m, 3))


# --------------------------------------------------------------------------- dispatch


def mesh_format(path: str) -> str:
    ext = os.path.splitext(str(path))[1].lower()
    if ext not in MESH_EXTENSIONS:
        raise InputError(f"{path}: unknown mesh format '{ext}' (use .ply, .obj or .stl)")
    return ext[1:]


def read_mesh(path: str) -> Mesh:
    """Read a PLY, OBJ or STL mesh (chosen by extension).

    Raises
    ------
    InputError
        Missing, unreadable or malformed file.
    """
    path = str(path)
    fmt = mesh_format(path)
    if not os.path.isfile(path):
        raise InputError(f"{path}: no such file")
    return {"ply": read_ply, "obj": read_obj, "stl": read_stl}[fmt](path)


#: ``shading``: ``auto`` (smooth, split at creases of more than
#: :data:`FEATURE_ANGLE`, or the file's own normals), ``smooth`` (averaged at
#: every vertex, or the file's normals), ``flat`` (every face its own normal).
SHADINGS = ("auto", "smooth", "flat")
#: Degrees between two faces beyond which their shared edge is a crease
#: (VTK's ``vtkPolyDataNormals`` default).
FEATURE_ANGLE = 30.0


def weld(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Faces re-indexed so that vertices at the same position are one
    (an STL file repeats every vertex in every triangle).

    Returns
    -------
    faces : numpy.ndarray, shape (m, 3), int64
        Indices into ``unique``.
    unique : numpy.ndarray, shape (k, 3), float32
    """
    v = np.ascontiguousarray(vertices, np.float32) + np.float32(0.0)  # -0.0 -> 0.0
    key = v.view(np.dtype((np.void, 12))).ravel()
    uniq, inverse = np.unique(key, return_inverse=True)
    return inverse.reshape(-1)[faces].astype(np.int64), uniq.view(np.float32).reshape(-1, 3)


def corner_normals(vertices: np.ndarray, faces: np.ndarray,
                   feature_angle: float = FEATURE_ANGLE) -> np.ndarray:
    """Per-corner unit normals, split at creases sharper than ``feature_angle``
    (180 or more: smooth everywhere), each the angle-weighted mean of the face
    normals around its vertex (:mod:`mrviz.kernels.normals`); vertices are
    welded by position first.

    Parameters
    ----------
    vertices : numpy.ndarray, shape (n, 3)
    faces : numpy.ndarray, shape (m, 3), integer

    Returns
    -------
    numpy.ndarray, shape (m, 3, 3), float32
        ``[f, k]``: the normal at corner ``k`` of face ``f`` (zero where undefined).
    """
    from mrviz.kernels.normals import crease_corner_normals

    faces = np.asarray(faces, np.int64)
    m = len(faces)
    if m == 0:
        return np.zeros((0, 3, 3), np.float32)
    welded, _ = weld(vertices, faces)
    t = np.asarray(vertices, np.float64)[faces]  # (m, 3, 3)
    fn = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    length = np.linalg.norm(fn, axis=1, keepdims=True)
    good = np.isfinite(fn).all(axis=1) & (length[:, 0] > 0)
    fn = np.where(good[:, None], fn / np.where(length > 0, length, 1.0), 0.0)
    # the angle of each corner: between its two edges
    e1 = np.roll(t, -1, axis=1) - t
    e2 = np.roll(t, 1, axis=1) - t
    cosang = np.einsum("fkc,fkc->fk", e1, e2) / np.maximum(
        np.linalg.norm(e1, axis=2) * np.linalg.norm(e2, axis=2), 1e-300)
    angle = np.nan_to_num(np.arccos(np.clip(cosang, -1.0, 1.0))).ravel()
    ids = welded.ravel()
    order = np.argsort(ids, kind="stable")
    starts = np.concatenate([[0], np.cumsum(np.bincount(ids, minlength=int(ids.max()) + 1))])
    out = np.empty((3 * m, 3), np.float32)
    cos = -2.0 if feature_angle >= 180.0 else float(np.cos(np.radians(feature_angle)))
    crease_corner_normals(np.ascontiguousarray(fn), (order // 3).astype(np.int64),
                          np.ascontiguousarray(angle[order]), starts.astype(np.int64), cos, out)
    result = np.empty_like(out)
    result[order] = out
    return result.reshape(m, 3, 3)


def shading_normals(mesh: Mesh, shading: str = "auto") -> np.ndarray | None:
    """The per-corner normals a render of ``mesh`` uses (:data:`SHADINGS`),
    shape (m, 3, 3) float32, or None for flat shading."""
    if shading not in SHADINGS:
        raise InputError(f"--shading: choose {', '.join(SHADINGS)}, got {shading!r}")
    if shading == "flat" or len(mesh.faces) == 0:
        return None
    if mesh.normals is not None:
        return mesh.normals[mesh.faces]
    return corner_normals(mesh.vertices, mesh.faces,
                          FEATURE_ANGLE if shading == "auto" else 180.0)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted per-vertex normals, shape (n, 3) float32 (zero where undefined)."""
    v = vertices.astype(np.float64)
    fn = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    fn[~np.isfinite(fn).all(axis=1)] = 0.0
    acc = np.zeros_like(v)
    for k in range(3):
        np.add.at(acc, faces[:, k], fn)
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    np.divide(acc, norm, out=acc, where=norm > 0)
    return acc.astype(np.float32)


def mesh_to_soup(src: str, dst: str, chunk: int = 1 << 20, scalar: bool | None = None) -> int:
    """Convert a mesh file to a triangle soup (plus sidecar), streaming.

    The soup is written ``chunk`` triangles at a time: the indexed mesh is held
    once, never the whole soup beside it (STL is streamed record by record).

    Parameters
    ----------
    src : str
        ``.ply``, ``.obj`` or ``.stl``.
    dst : str
        The soup file.
    scalar : bool, optional
        Write the per-vertex scalar (48-byte records); default: when the mesh has one.

    Returns
    -------
    int
        Triangles written.
    """
    from mrviz.io.soup import SoupWriter

    fmt = mesh_format(src)
    if fmt == "stl":
        if not os.path.isfile(src):
            raise InputError(f"{src}: no such file")
        with SoupWriter(dst, scalar=False) as w:
            for tris in iter_stl(src, chunk):
                w.write(tris)
        return w.count
    mesh = read_mesh(src)
    use_scalar = mesh.scalars is not None if scalar is None else scalar
    if use_scalar and mesh.scalars is None:
        raise InputError(f"{src}: mesh has no per-vertex scalar")
    with SoupWriter(dst, scalar=use_scalar) as w:
        for s in range(0, len(mesh.faces), chunk):
            f = mesh.faces[s:s + chunk]
            w.write(mesh.vertices[f], mesh.scalars[f] if use_scalar else None)
    return w.count
