"""Tetrahedral meshes with a point scalar (VTK ``.vtu``/``.vtk``, Gmsh ``.msh``, via meshio).

Hexahedra, wedges and pyramids are split into tetrahedra *conformingly*: every
quadrilateral face is cut along the diagonal through its smallest global point
index (so the two cells sharing it cut it the same way). A pyramid becomes the
two tetrahedra on its cut base. A hexahedron becomes 5 or 6 tetrahedra and a
wedge 3, on its own corners, chosen from the triangulations of the cube (or
prism) whose faces are cut as its are (:func:`_split_tables`); for the few
cuts no such triangulation has (6 of the 64 for a hexahedron, 2 of the 8 for
a wedge), the cell gets a new point at its centroid (scalar: the mean of its
corners) joined to the triangles of its cut faces (12 and 8 tetrahedra), as
VTK's ordered triangulator does. Higher-order cells use their corner points.

:meth:`TetMesh.faces` lists every face once with the two cells it separates,
as :func:`mrviz.kernels.tet_faces.raster_faces` takes them.
"""

from __future__ import annotations

import contextlib
import functools
import io
import os
import re
from dataclasses import dataclass

import numpy as np

from mrviz.errors import InputError

EXTENSIONS = (".vtu", ".vtk", ".msh")

_CORNERS = {"tetra": 4, "hexahedron": 8, "wedge": 6, "pyramid": 5}
# quadrilateral and triangular faces of the split cells (VTK / meshio corner order)
_HEX_QUADS = [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)]
_WEDGE_QUADS = [(0, 1, 4, 3), (1, 2, 5, 4), (2, 0, 3, 5)]
_WEDGE_TRIS = [(0, 1, 2), (3, 4, 5)]


@dataclass
class TetMesh:
    """A tetrahedral mesh.

    Attributes
    ----------
    points : numpy.ndarray, shape (N, 3), float64
    scalar : numpy.ndarray, shape (N,), float64
        The point scalar that is rendered.
    tets : numpy.ndarray, shape (T, 4), int64
        Point indices.
    scalar_name : str
    source : str
        File it came from (for messages).
    """

    points: np.ndarray
    scalar: np.ndarray
    tets: np.ndarray
    scalar_name: str = ""
    source: str = ""

    @property
    def bounds(self) -> np.ndarray:
        """Min and max corner of the points used by tetrahedra, shape (2, 3)."""
        used = self.points[np.unique(self.tets)] if len(self.tets) else self.points
        return np.array([used.min(0), used.max(0)], np.float64)

    def faces(self) -> tuple[np.ndarray, np.ndarray, int]:
        """Every face once, with its ``(plus, minus)`` cells.

        Returns
        -------
        faces : numpy.ndarray, shape (F, 3), int64
            Point indices, ascending in each row; the face normal is
            ``(p1 - p0) x (p2 - p0)``.
        cells : numpy.ndarray, shape (F, 2), int64
            Tetrahedron on the normal's side, and on the other side (``-1``: none).
        degenerate : int
            Tetrahedra of zero volume (their faces are left out).
        """
        return tet_faces(self.points, self.tets)


def tet_faces(points: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """See :meth:`TetMesh.faces`."""
    t = np.asarray(tets, np.int64)
    nt = len(t)
    if nt == 0:
        return np.empty((0, 3), np.int64), np.empty((0, 2), np.int64), 0
    loc = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])
    tri = np.sort(t[:, loc], axis=2).reshape(-1, 3)  # (4T, 3)
    opp = t.reshape(-1)
    cell = np.repeat(np.arange(nt, dtype=np.int64), 4)
    p = np.asarray(points, np.float64)
    a = p[tri[:, 0]]
    n = np.cross(p[tri[:, 1]] - a, p[tri[:, 2]] - a)
    side = np.einsum("ij,ij->i", n, p[opp] - a)
    flat = (side == 0.0).reshape(nt, 4).any(axis=1)
    keep = ~np.repeat(flat, 4)
    tri, side, cell = tri[keep], side[keep], cell[keep]
    npts = len(p)
    if npts < (1 << 21):
        key = (tri[:, 0] << 42) | (tri[:, 1] << 21) | tri[:, 2]
        order = np.argsort(key, kind="stable")
        ks = key[order]
        first = np.r_[True, ks[1:] != ks[:-1]]
    else:
        order = np.lexsort((tri[:, 2], tri[:, 1], tri[:, 0]))
        ts = tri[order]
        first = np.r_[True, (ts[1:] != ts[:-1]).any(axis=1)]
    group = np.cumsum(first) - 1
    nf = int(group[-1]) + 1 if len(group) else 0
    faces = tri[order[first]]
    cells = np.full((nf, 2), -1, np.int64)
    s = side[order]
    c = cell[order]
    pos = s > 0
    cells[group[pos], 0] = c[pos]
    cells[group[~pos], 1] = c[~pos]
    return faces, cells, int(flat.sum())


# --------------------------------------------------------------------------- splitting


def _cut_quads(cells: np.ndarray, quads: list[tuple[int, int, int, int]]) -> np.ndarray:
    """Triangles of the quads of every cell, cut through the smallest point
    index; shape (n, 2 * len(quads), 3)."""
    out = []
    for q in quads:
        v = cells[:, list(q)]  # (n, 4) cyclic
        m = np.argmin(v, axis=1) % 2  # 0: diagonal v0-v2, 1: diagonal v1-v3
        t1 = np.where(m[:, None] == 0, v[:, [0, 1, 2]], v[:, [1, 2, 3]])
        t2 = np.where(m[:, None] == 0, v[:, [0, 2, 3]], v[:, [1, 3, 0]])
        out += [t1, t2]
    return np.stack(out, axis=1)


_UNIT_HEX = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1),
             (0, 1, 1)]
_UNIT_WEDGE = [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (0, 1, 1)]


@functools.cache
def _split_tables(kind: str) -> dict[int, np.ndarray]:
    """Triangulations without new points of the unit cube (``hexahedron``) or
    prism (``wedge``), by how they cut the quadrilateral faces: bit ``i`` is
    0 when quad ``i`` of ``_HEX_QUADS`` / ``_WEDGE_QUADS`` is cut along
    ``v0-v2``, 1 along ``v1-v3``; the fewest tetrahedra for each cut (local
    corner indices, (k, 4)).

    Found by an exact cover of points spread inside the cell by the
    non-degenerate tetrahedra of its corners (0.1 s, once).
    """
    import itertools

    corners = np.array(_UNIT_HEX if kind == "hexahedron" else _UNIT_WEDGE, np.float64)
    quads = _HEX_QUADS if kind == "hexahedron" else _WEDGE_QUADS
    cell_faces = quads + ([] if kind == "hexahedron" else _WEDGE_TRIS)
    pts = np.random.default_rng(0).dirichlet(np.full(len(corners), 0.7), 3000) @ corners
    tets, inside = [], []
    for c in itertools.combinations(range(len(corners)), 4):
        m = corners[list(c[1:])] - corners[c[0]]
        if abs(np.linalg.det(m)) < 1e-9:
            continue
        lam = np.linalg.solve(m.T, (pts - corners[c[0]]).T).T
        tets.append(c)
        inside.append((lam > 1e-9).all(1) & (lam.sum(1) < 1 - 1e-9))
    masks = np.array(inside)
    found: dict[int, np.ndarray] = {}

    def cover(chosen: list[int], covered: np.ndarray) -> None:
        if covered.all():
            ts = [tets[i] for i in chosen]
            # face to face: every triangle inside the cell is shared by two
            tris: dict[tuple, int] = {}
            for t in ts:
                for f in itertools.combinations(sorted(t), 3):
                    tris[f] = tris.get(f, 0) + 1
            if any(n != 2 and not any(set(f) <= set(c) for c in cell_faces)
                   for f, n in tris.items()):
                return
            bits = 0
            for qi, q in enumerate(quads):
                diag02 = any(q[0] in t and q[2] in t and sum(v in q for v in t) == 3
                             for t in ts)
                bits |= (0 if diag02 else 1) << qi
            if bits not in found or len(found[bits]) > len(ts):
                found[bits] = np.array(ts, np.int64)
            return
        p = int(np.argmin(covered))
        for i in np.flatnonzero(masks[:, p]):
            if not (masks[i] & covered).any():
                chosen.append(int(i))
                cover(chosen, covered | masks[i])
                chosen.pop()

    cover([], np.zeros(len(pts), bool))
    return found


def _cut_bits(cells: np.ndarray, quads: list[tuple[int, int, int, int]]) -> np.ndarray:
    """The cut of each cell's quads as :func:`_split_tables` numbers them, (n,) int64."""
    bits = np.zeros(len(cells), np.int64)
    for i, q in enumerate(quads):
        bits |= (np.argmin(cells[:, list(q)], axis=1) % 2).astype(np.int64) << i
    return bits


def split_cells(points: np.ndarray, scalar: np.ndarray, blocks: dict[str, np.ndarray]
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tetrahedra of tetra / hexahedron / wedge / pyramid blocks (see the module doc).

    Returns
    -------
    points (N', 3), scalar (N',), tets (T, 4): with centroid points appended.
    """
    pts = [np.asarray(points, np.float64)]
    sca = [np.asarray(scalar, np.float64)]
    tets = []
    npts = len(pts[0])
    for kind, cells in blocks.items():
        cells = np.asarray(cells, np.int64)
        if len(cells) == 0:
            continue
        if kind == "tetra":
            tets.append(cells)
        elif kind == "pyramid":
            tris = _cut_quads(cells, [(0, 1, 2, 3)])
            apex = np.repeat(cells[:, 4:5], 2, axis=1)[..., None]
            tets.append(np.concatenate([tris, apex], axis=2).reshape(-1, 4))
        else:
            table = _split_tables(kind)
            bits = _cut_bits(cells, _HEX_QUADS if kind == "hexahedron" else _WEDGE_QUADS)
            has = np.isin(bits, np.array(list(table), np.int64))
            for b in np.unique(bits[has]):
                tets.append(cells[bits == b][:, table[int(b)]].reshape(-1, 4))
            cells = cells[~has]  # the rest: a centroid point and the cut faces' triangles
            if len(cells) == 0:
                continue
            if kind == "hexahedron":
                tris = _cut_quads(cells, _HEX_QUADS)
            else:
                tris = np.concatenate([_cut_quads(cells, _WEDGE_QUADS),
                                       cells[:, np.array(_WEDGE_TRIS)]], axis=1)
            cpts = pts[0][cells].mean(axis=1)
            csca = sca[0][cells].mean(axis=1)
            cid = npts + np.arange(len(cells), dtype=np.int64)
            npts += len(cells)
            pts.append(cpts)
            sca.append(csca)
            apex = np.repeat(cid[:, None], tris.shape[1], axis=1)[..., None]
            tets.append(np.concatenate([tris, apex], axis=2).reshape(-1, 4))
    t = np.concatenate(tets) if tets else np.empty((0, 4), np.int64)
    return np.concatenate(pts), np.concatenate(sca), t


def grid_to_tets(values: np.ndarray, spacing=(1.0, 1.0, 1.0), origin=(0.0, 0.0, 0.0)
                 ) -> TetMesh:
    """The voxels of a grid as tetrahedra (6 per voxel around its main
    diagonal, the same in every voxel, hence conforming).

    Parameters
    ----------
    values : numpy.ndarray, shape (nz, ny, nx)
        Samples at the voxel corners; sample ``[k, j, i]`` is at
        ``origin + spacing * (i, j, k)``.
    """
    v = np.asarray(values, np.float64)
    nz, ny, nx = v.shape
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    pts = np.c_[i.ravel(), j.ravel(), k.ravel()] * np.asarray(spacing, np.float64) \
        + np.asarray(origin, np.float64)

    def pid(di, dj, dk):
        kk, jj, ii = np.meshgrid(np.arange(nz - 1) + dk, np.arange(ny - 1) + dj,
                                 np.arange(nx - 1) + di, indexing="ij")
        return ((kk * ny + jj) * nx + ii).ravel()

    c = {(a, b, d): pid(a, b, d) for a in (0, 1) for b in (0, 1) for d in (0, 1)}
    p0, p7 = c[(0, 0, 0)], c[(1, 1, 1)]
    tets = []
    # the six monotone paths from corner 000 to 111
    for axes in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
        cur = [0, 0, 0]
        path = [p0]
        for ax in axes[:2]:
            cur[ax] = 1
            path.append(c[tuple(cur)])
        path.append(p7)
        tets.append(np.stack(path, axis=1))
    return TetMesh(pts, v.ravel().copy(), np.concatenate(tets).astype(np.int64), "values")


# --------------------------------------------------------------------------- reading


def _point_scalar(mesh, name: str | None, path: str, flag: str = "--scalar"
                  ) -> tuple[np.ndarray, str]:
    data = dict(mesh.point_data)
    if not data:
        raise InputError(f"{path}: the mesh has no point data to render")
    if name is None:
        if len(data) > 1:
            raise InputError(f"{path}: choose a point scalar with {flag} (available: "
                             f"{', '.join(sorted(data))})")
        name = next(iter(data))
    if name not in data:
        raise InputError(f"{path}: no point scalar named {name!r} (available: "
                         f"{', '.join(sorted(data))})")
    a = np.asarray(data[name], np.float64)
    if a.ndim == 2 and a.shape[1] == 1:
        a = a[:, 0]
    elif a.ndim == 2:
        a = np.linalg.norm(a, axis=1)  # vectors: their magnitude
    elif a.ndim != 1:
        raise InputError(f"{path}: point data {name!r} has shape {list(a.shape)}; need one "
                         "value (or one vector) per point")
    return a, name


#: Count declarations of the formats meshio reads for us: VTK legacy section
#: headers, VTU attributes, Gmsh section sizes (the line after ``$Nodes`` ...).
_COUNTS = re.compile(
    rb"(?:^|\n)(?:POINTS|CELLS|CELL_TYPES|OFFSETS|CONNECTIVITY|POINT_DATA|CELL_DATA"
    rb"|POLYGONS|LINES|VERTICES|TRIANGLE_STRIPS)[ \t]+(\d+)"
    rb"|Number(?:OfPoints|OfCells|OfComponents|OfTuples)=\"(\d+)\""
    rb"|\$(?:Nodes|Elements|NOD|ELM)[ \t]*\r?\n[ \t]*(\d+)(?:[ \t]+(\d+))?(?:[ \t]+(\d+))?")


def _check_declared_counts(path: str) -> None:
    """Refuse, before meshio allocates anything, a file that declares more
    points, cells or values than it can hold: each takes at least one byte
    (zlib-compressed VTU data at least 1/1032 of a byte)."""
    import mmap

    size = os.path.getsize(path)
    if size == 0:
        raise InputError(f"{path}: empty file")
    with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
        compressed = m.find(b"compressor=") >= 0
        limit = size * (1032 if compressed else 1)
        for match in _COUNTS.finditer(m):
            for g in match.groups():
                if g is not None and int(g) > limit:
                    raise InputError(f"{path}: declares {int(g):,} items in "
                                     f"{match.group(0).split()[0].decode('latin-1')!r} but the "
                                     f"file has {size:,} bytes (corrupt file?)")


def read_tetmesh(path: str, scalar: str | None = None, flag: str = "--scalar") -> TetMesh:
    """Read a volume mesh and its point scalar ``scalar``.

    Parameters
    ----------
    path : str
        ``.vtu``, ``.vtk`` or ``.msh`` (anything meshio reads).
    scalar : str, optional
        Point data name; may be omitted when there is only one. A vector field
        is rendered as its magnitude.
    flag : str
        The option that names the scalar, for messages (``mrviz convert``'s
        is ``--point-scalar``).

    Raises
    ------
    InputError
        Missing or unreadable file, unknown scalar name (the message lists the
        available ones), no volume cells, NaN or infinite scalars or points.
    """
    import meshio

    path = os.fspath(path)
    if not os.path.exists(path):
        raise InputError(f"{path}: no such file")
    _check_declared_counts(path)
    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            mesh = meshio.read(path)
    except (Exception, SystemExit) as e:  # meshio raises many types, or exits, on bad files
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        if isinstance(e, SystemExit):
            msg = "not a valid file of its type"
        raise InputError(f"{path}: cannot read as a volume mesh ({msg})") from None
    blocks: dict[str, list] = {}
    others = set()
    for cb in mesh.cells:
        base = cb.type.rstrip("0123456789")
        if base in _CORNERS:
            blocks.setdefault(base, []).append(np.asarray(cb.data)[:, :_CORNERS[base]])
        else:
            others.add(cb.type)
    if not blocks:
        found = ", ".join(sorted(others)) or "no cells"
        raise InputError(f"{path}: no tetrahedra (nor hexahedra, wedges or pyramids) in the "
                         f"mesh (found: {found})")
    values, name = _point_scalar(mesh, scalar, path, flag)
    pts = np.asarray(mesh.points, np.float64)
    if pts.shape[1] == 2:
        raise InputError(f"{path}: the mesh is 2-D; volume rendering needs 3-D points")
    if not np.isfinite(pts).all():
        raise InputError(f"{path}: the mesh has non-finite point coordinates")
    bad = ~np.isfinite(values)
    if bad.any():
        raise InputError(f"{path}: point scalar {name!r} has {int(bad.sum())} NaN or infinite "
                         "values")
    merged = {k: np.concatenate(v) for k, v in blocks.items()}
    p, s, t = split_cells(pts, values, merged)
    return TetMesh(p, s, t, name, path)
