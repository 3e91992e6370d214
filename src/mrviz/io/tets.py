"""The splittable tetrahedral-mesh format (``.tets``): cells grouped by space.

A ``.tets`` output is a directory::

    header.json   format, scalar name, counts, bounds, scalar range, and per
                  leaf: cell and point counts, byte offsets, the bounding box
                  of its cells
    points.f64    every leaf's own points, (m, 3) float64, leaf after leaf
    scalar.f64    the point scalar, (m,) float64, in the same order
    cells.i32     every leaf's tetrahedra as local point indices, (n, 4) int32
    faces.i32     every leaf's faces, (f, 5) int32: three local point indices
                  and the two local cells the face separates (``-1`` none),
                  as :func:`mrviz.io.tetmesh.tet_faces` finds them

The cells are cut into *leaves* by a k-d decomposition of their centroids
(median splits along the longest axis, as ParaView's D3 redistributes a mesh),
so a leaf is a compact piece of space and a map task reads only its own leaf
by byte range: the driver reads the header, never the mesh. A point shared by
cells of two leaves is stored in both. Within a leaf the points are in
ascending order of their global index, so the faces two leaves share get the
same vertex order (and bit-identical fragments) in both.

:class:`TetsWriter` streams leaves into the files (a synthetic mesh larger
than memory is written leaf by leaf); :func:`write_tets` cuts an in-memory
mesh; :func:`open_tets` reads the header and :meth:`TetsFile.leaf` one leaf,
:meth:`TetsFile.leaf_faces` its faces (found once, when the leaf is written:
a render reads them instead of finding them again in every task).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

import numpy as np

from mrviz.errors import InputError

FORMAT = "mrviz-tets"
VERSION = 2
EXTENSION = ".tets"
#: Default most cells in one leaf.
LEAF_CELLS = 1 << 17


@dataclass(frozen=True)
class Leaf:
    """Where one leaf lives in the files.

    Attributes
    ----------
    cells, points : int
    cell_offset, point_offset : int
        Index (rows) of its first cell and point in ``cells.i32`` and ``points.f64``.
    lo, hi : tuple of float
        Bounding box of its cells.
    """

    cells: int
    points: int
    cell_offset: int
    point_offset: int
    lo: tuple
    hi: tuple
    faces: int = 0
    face_offset: int = 0
    degenerate: int = 0


@dataclass
class TetsFile:
    """An opened ``.tets`` directory (its header; picklable, small)."""

    path: str
    scalar_name: str
    leaves: list[Leaf]
    bounds: np.ndarray
    scalar_range: tuple
    source: str = ""

    @property
    def cells(self) -> int:
        return int(sum(lf.cells for lf in self.leaves))

    @property
    def nbytes(self) -> int:
        return int(sum(lf.cells * 16 + lf.faces * 20 + lf.points * 32 for lf in self.leaves))

    @property
    def boxes(self) -> np.ndarray:
        """Leaf bounding boxes, shape (L, 2, 3)."""
        return np.array([[lf.lo, lf.hi] for lf in self.leaves], np.float64).reshape(-1, 2, 3)

    def leaf(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points (m, 3) float64, scalar (m,) float64 and local tets (n, 4)
        int64 of leaf ``i``, each read by one byte range."""
        lf = self.leaves[i]
        pts = _read(self.path, "points.f64", np.float64, lf.point_offset * 3, lf.points * 3)
        sca = _read(self.path, "scalar.f64", np.float64, lf.point_offset, lf.points)
        tets = _read(self.path, "cells.i32", np.int32, lf.cell_offset * 4, lf.cells * 4)
        t = tets.reshape(-1, 4).astype(np.int64)
        if len(t) and (t.min() < 0 or t.max() >= lf.points):
            raise InputError(f"{self.path}: leaf {i} has point indices outside its "
                             f"{lf.points} points (corrupt file)")
        return pts.reshape(-1, 3), sca, t

    def leaf_points(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Points (m, 3) float64 and scalar (m,) float64 of leaf ``i``."""
        lf = self.leaves[i]
        pts = _read(self.path, "points.f64", np.float64, lf.point_offset * 3, lf.points * 3)
        sca = _read(self.path, "scalar.f64", np.float64, lf.point_offset, lf.points)
        return pts.reshape(-1, 3), sca

    def leaf_faces(self, i: int) -> tuple[np.ndarray, np.ndarray, int]:
        """Faces (f, 3) int64 of leaf ``i`` (local point indices), their
        ``(plus, minus)`` local cells (f, 2) int64 and the number of
        degenerate cells left out (as :func:`mrviz.io.tetmesh.tet_faces`)."""
        lf = self.leaves[i]
        a = _read(self.path, "faces.i32", np.int32, lf.face_offset * 5, lf.faces * 5)
        a = a.reshape(-1, 5).astype(np.int64)
        f, c = a[:, :3], a[:, 3:]
        if len(a) and (f.min() < 0 or f.max() >= lf.points or c.min() < -1
                       or c.max() >= lf.cells):
            raise InputError(f"{self.path}: leaf {i} has faces outside its points or cells "
                             "(corrupt file)")
        return np.ascontiguousarray(f), np.ascontiguousarray(c), lf.degenerate


def _read(path: str, name: str, dtype, start: int, count: int) -> np.ndarray:
    fn = os.path.join(path, name)
    dt = np.dtype(dtype)
    try:
        with open(fn, "rb") as f:
            f.seek(start * dt.itemsize)
            a = np.fromfile(f, dtype=dt, count=count)
    except OSError as e:
        raise InputError(f"{fn}: cannot read ({e.strerror})") from None
    if len(a) != count:
        raise InputError(f"{fn}: shorter than its header says (truncated?)")
    return a


def is_tets(path) -> bool:
    """Whether ``path`` names a ``.tets`` directory (by its name)."""
    return isinstance(path, (str, os.PathLike)) and \
        os.fspath(path).rstrip(os.sep).lower().endswith(EXTENSION)


def open_tets(path: str) -> TetsFile:
    """Read the header of a ``.tets`` directory.

    Raises
    ------
    InputError
        Missing directory or files, not a ``.tets`` header, sizes that do not match.
    """
    path = os.fspath(path)
    head = os.path.join(path, "header.json")
    if not os.path.isdir(path):
        raise InputError(f"{path}: no such .tets directory")
    try:
        with open(head) as f:
            h = json.load(f)
    except FileNotFoundError:
        raise InputError(f"{path}: not a .tets mesh (no header.json)") from None
    except (OSError, ValueError) as e:
        raise InputError(f"{head}: not a readable .tets header ({e})") from None
    if not isinstance(h, dict) or h.get("format") != FORMAT:
        raise InputError(f"{head}: not a .tets header (format is not {FORMAT!r})")
    if h.get("version") != VERSION:
        raise InputError(f"{head}: .tets version {h.get('version')} (this mrviz reads "
                         f"{VERSION}; convert the mesh again)")
    try:
        leaves = [Leaf(int(x["cells"]), int(x["points"]), int(x["cell_offset"]),
                       int(x["point_offset"]), tuple(map(float, x["lo"])),
                       tuple(map(float, x["hi"])), int(x["faces"]), int(x["face_offset"]),
                       int(x["degenerate"])) for x in h["leaves"]]
        npts = sum(lf.points for lf in leaves)
        ncells = sum(lf.cells for lf in leaves)
        nfaces = sum(lf.faces for lf in leaves)
        for name, want in (("points.f64", npts * 24), ("scalar.f64", npts * 8),
                           ("cells.i32", ncells * 16), ("faces.i32", nfaces * 20)):
            got = os.path.getsize(os.path.join(path, name))
            if got != want:
                raise InputError(f"{os.path.join(path, name)}: {got} bytes, the header says "
                                 f"{want} (truncated or not of this mesh)")
        tf = TetsFile(path, str(h["scalar"]), leaves, np.asarray(h["bounds"], np.float64),
                      tuple(map(float, h["scalar_range"])), str(h.get("source", "")))
    except FileNotFoundError as e:
        raise InputError(f"{path}: missing {os.path.basename(e.filename)}") from None
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(f"{head}: malformed .tets header ({e})") from None
    if not leaves or ncells == 0:
        raise InputError(f"{path}: the mesh has no tetrahedra")
    return tf


@dataclass
class TetsWriter:
    """Stream leaves into a new ``.tets`` directory (written under a temporary
    name, renamed when :meth:`close` succeeds).

    Attributes
    ----------
    path : str
    scalar_name : str
    source : str
    """

    path: str
    scalar_name: str
    source: str = ""
    _leaves: list = field(default_factory=list)
    _tmp: str = ""
    _files: dict = field(default_factory=dict)
    _lo: np.ndarray = field(default_factory=lambda: np.full(3, np.inf))
    _hi: np.ndarray = field(default_factory=lambda: np.full(3, -np.inf))
    _srange: list = field(default_factory=lambda: [np.inf, -np.inf])
    _np: int = 0
    _nc: int = 0
    _nf: int = 0

    def __post_init__(self) -> None:
        from mrviz.io.atomic import check_writable_dir, temp_name

        check_writable_dir(self.path)
        self._tmp = temp_name(self.path)
        os.makedirs(self._tmp)
        self._files = {n: open(os.path.join(self._tmp, n), "wb")
                       for n in ("points.f64", "scalar.f64", "cells.i32", "faces.i32")}

    def add_leaf(self, points: np.ndarray, scalar: np.ndarray, tets: np.ndarray) -> None:
        """Append one leaf: its points (m, 3), scalar (m,) and tets (n, 4) as
        indices into its own points (ascending global order, see the module doc)."""
        t = np.asarray(tets)
        if len(t) == 0:
            return
        from mrviz.io.tetmesh import tet_faces

        p = np.ascontiguousarray(points, np.float64)
        s = np.ascontiguousarray(scalar, np.float64)
        used = p[np.unique(t)]
        lo, hi = used.min(0), used.max(0)
        self._files["points.f64"].write(p.tobytes())
        self._files["scalar.f64"].write(s.tobytes())
        self._files["cells.i32"].write(np.ascontiguousarray(t, np.int32).tobytes())
        faces, cells, degenerate = tet_faces(p, t)
        self._files["faces.i32"].write(
            np.ascontiguousarray(np.hstack([faces, cells]), np.int32).tobytes())
        self._leaves.append({"cells": len(t), "points": len(p), "cell_offset": self._nc,
                             "point_offset": self._np, "lo": lo.tolist(), "hi": hi.tolist(),
                             "faces": len(faces), "face_offset": self._nf,
                             "degenerate": int(degenerate)})
        self._np += len(p)
        self._nc += len(t)
        self._nf += len(faces)
        self._lo = np.minimum(self._lo, lo)
        self._hi = np.maximum(self._hi, hi)
        su = s[np.unique(t)]
        self._srange = [min(self._srange[0], float(su.min())),
                        max(self._srange[1], float(su.max()))]

    def close(self) -> int:
        """Write the header and publish the directory; returns the cell count."""
        from mrviz.io.atomic import publish

        for f in self._files.values():
            f.close()
        head = {"format": FORMAT, "version": VERSION, "scalar": self.scalar_name,
                "source": self.source, "cells": self._nc, "points": self._np,
                "bounds": [self._lo.tolist(), self._hi.tolist()],
                "scalar_range": self._srange, "leaves": self._leaves}
        with open(os.path.join(self._tmp, "header.json"), "w") as f:
            json.dump(head, f)
        publish(self._tmp, self.path, "tets")
        return self._nc

    def abort(self) -> None:
        from mrviz.io.atomic import remove

        for f in self._files.values():
            f.close()
        remove(self._tmp)


def kd_leaves(centroids: np.ndarray, leaf_cells: int = LEAF_CELLS) -> list[np.ndarray]:
    """Cells cut into leaves of at most ``leaf_cells`` by median splits of their
    centroids along the longest axis of each part's centroid box.

    Returns
    -------
    list of numpy.ndarray
        Cell indices of each leaf (in k-d order: neighbours in space are near).
    """
    out: list[np.ndarray] = []
    stack = [np.arange(len(centroids), dtype=np.int64)]
    while stack:
        idx = stack.pop()
        if len(idx) <= leaf_cells:
            out.append(idx)
            continue
        c = centroids[idx]
        ax = int(np.argmax(c.max(0) - c.min(0)))
        half = len(idx) // 2
        part = np.argpartition(c[:, ax], half)
        stack.append(idx[part[half:]])
        stack.append(idx[part[:half]])
    return out


def write_tets(mesh, path: str, leaf_cells: int = LEAF_CELLS) -> int:
    """Write an in-memory :class:`mrviz.io.tetmesh.TetMesh` as ``.tets``
    (k-d leaves of at most ``leaf_cells``); returns the cell count."""
    if int(leaf_cells) < 1:
        raise InputError(f"--leaf-cells: must be at least 1, got {leaf_cells}")
    tets = np.asarray(mesh.tets, np.int64)
    pts = np.asarray(mesh.points, np.float64)
    cent = pts[tets].mean(axis=1)
    w = TetsWriter(path, mesh.scalar_name, mesh.source)
    try:
        for idx in kd_leaves(cent, leaf_cells):
            t = tets[np.sort(idx)]
            gid, local = np.unique(t, return_inverse=True)  # ascending global ids
            w.add_leaf(pts[gid], mesh.scalar[gid], local.reshape(-1, 4))
        return w.close()
    except BaseException:
        w.abort()
        raise


@dataclass
class MemoryTets:
    """A mesh cut into k-d leaves in memory, read like a :class:`TetsFile`
    (``mrviz volume-render MESH.vtu`` renders with the cells method without a
    ``.tets`` on disk). A map task's split holds only its own leaves
    (:meth:`only`); each finds its leaves' faces itself.

    Attributes
    ----------
    path, scalar_name, leaves, bounds, scalar_range, source
        As :class:`TetsFile`.
    data : dict
        Leaf index -> (points (m, 3) float64, scalar (m,) float64, local tets
        (n, 4) int64) for the leaves held.
    """

    path: str
    scalar_name: str
    leaves: list[Leaf]
    bounds: np.ndarray
    scalar_range: tuple
    source: str = ""
    data: dict = field(default_factory=dict)

    cells = TetsFile.cells
    nbytes = TetsFile.nbytes
    boxes = TetsFile.boxes

    def only(self, ids: list[int]) -> MemoryTets:
        """The same header with the data of leaves ``ids`` only (for a split)."""
        return MemoryTets(self.path, self.scalar_name, self.leaves, self.bounds,
                          self.scalar_range, self.source, {i: self.data[i] for i in ids})

    def leaf(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.data[i]

    def leaf_points(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        pts, sca, _ = self.data[i]
        return pts, sca

    def leaf_faces(self, i: int) -> tuple[np.ndarray, np.ndarray, int]:
        from mrviz.io.tetmesh import tet_faces

        pts, _, t = self.data[i]
        return tet_faces(pts, t)


def leaves_in_memory(mesh, leaf_cells: int = LEAF_CELLS) -> MemoryTets:
    """An in-memory :class:`mrviz.io.tetmesh.TetMesh` cut into k-d leaves of
    at most ``leaf_cells`` (as :func:`write_tets`, without writing them)."""
    tets = np.asarray(mesh.tets, np.int64)
    pts = np.asarray(mesh.points, np.float64)
    cent = pts[tets].mean(axis=1)
    leaves, data = [], {}
    for idx in kd_leaves(cent, leaf_cells):
        t = tets[np.sort(idx)]
        gid, local = np.unique(t, return_inverse=True)  # ascending global ids
        p, sc = pts[gid], np.asarray(mesh.scalar, np.float64)[gid]
        data[len(leaves)] = (p, sc, local.reshape(-1, 4).astype(np.int64))
        leaves.append(Leaf(len(t), len(gid), 0, 0, tuple(p.min(0).tolist()),
                           tuple(p.max(0).tolist()), 2 * len(t)))
    used = np.unique(tets)
    srange = (float(np.min(mesh.scalar[used])), float(np.max(mesh.scalar[used])))
    return MemoryTets(mesh.source or "tetrahedral mesh", mesh.scalar_name, leaves,
                      np.asarray(mesh.bounds, np.float64), srange, mesh.source, data)


def convert_mesh(input: str, output: str, scalar: str | None = None,
                 leaf_cells: int = LEAF_CELLS, flag: str = "--point-scalar") -> int:
    """``mrviz convert MESH.vtu -o MESH.tets``: read a volume mesh (meshio) and
    write it cut into k-d leaves; returns the cell count."""
    from mrviz.io.tetmesh import read_tetmesh

    return write_tets(read_tetmesh(input, scalar, flag), output, leaf_cells)
