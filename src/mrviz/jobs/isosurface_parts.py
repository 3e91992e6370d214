"""Isosurface output in parts: one part per (isovalue, slab), written by the map
task that computed it, made whole at publish.

A map task (a slab and a group of isovalues) writes, for every isovalue that
has triangles in its slab, the part ``iso_NNN.pSSSSSS.*`` (``NNN`` the
isovalue's index, ``SSSSSS`` the slab):

* with PLY output (the default) the part welded by grid-edge id
  (:func:`mrviz.kernels.marching_cubes.weld_stream`: triangles come in
  cell-layer order, so only two slices of vertex indices are kept), as two
  binary blocks: ``.v`` (room for the PLY header, then the vertex records) and
  ``.f`` (the face records, indices local to the part); and ``.seam.npz``,
  written last: the counts, and the grid-edge ids and part indices of its
  vertices on the slab's first and on its last slice;
* with soup output the triangle soup of the part (``.soup`` + sidecar).

Publish (:func:`join_level`) makes each isovalue whole. The first part's
``.v`` file becomes the PLY: the other parts' vertex blocks are appended
(without the seam duplicates), then the face blocks (the first copied by the
kernel, the others with their indices made global), and the header is written
into the room left for it. A vertex of part ``k`` on its first slice whose
grid-edge id is in part ``k - 1``'s last-slice table is the same vertex (edge
ids are global and vertex coordinates are computed from the same two voxels in
every slab), so it is dropped and its faces point at the earlier one.
Vertices are numbered in order of first use over the whole triangle sequence,
so the PLY has the same bytes whatever the slab count. Soups are concatenated.
"""

from __future__ import annotations

import json
import os
import re

import numpy as np

from mrviz.io.meshes import (
    PLY_FACE_DTYPE,
    PLY_HEADER_BYTES,
    copy_range,
    ply_header,
    ply_vertex_dtype,
)
from mrviz.kernels.marching_cubes import (
    CENTRE_ID_BIT,
    weld_stream,
    weld_table_entries,
)

PART_RE = re.compile(r"^iso_(\d{3,})\.p(\d{6,})\.(seam\.npz|soup)$")


def part_stem(level: int, slab: int) -> str:
    """``iso_NNN.pSSSSSS`` (level index, slab index)."""
    return f"iso_{level:03d}.p{slab:06d}"


def vertex_slice(ids: np.ndarray, ny: int, nx: int) -> np.ndarray:
    """The slice (array axis 0) of each vertex id: the lower end of a grid edge,
    or the cell layer of a cell-centre vertex.

    Parameters
    ----------
    ids : numpy.ndarray, shape (n,), uint64

    Returns
    -------
    numpy.ndarray, shape (n,), int64
    """
    ids = np.asarray(ids, np.uint64)
    centre = (ids & CENTRE_ID_BIT) != 0
    lin = np.where(centre, ids & ~CENTRE_ID_BIT, ids // np.uint64(3))
    return (lin // np.uint64(ny * nx)).astype(np.int64)


def weld_table_bytes(ny: int, nx: int) -> int:
    """Memory one welded part holds while it is written (its weld table)."""
    return 8 * weld_table_entries(ny, nx)


class PartWriter:
    """One isovalue's part of one slab: welded PLY blocks and/or soup, streamed.

    Parameters
    ----------
    stem : str
        Path without extension (:func:`part_stem` in the output directory).
    ply, soup : bool
        What to write.
    normals : bool
        Records carry normals (field ``n``) and the PLY gets them.
    ny, nx : int
        Array shape of the volume's slices (to decode vertex slices from ids).
    z_lo, z_hi : int
        The slab's first and last slice: vertices on them go into the seam tables.
    """

    def __init__(self, stem: str, *, ply: bool, soup: bool, normals: bool, ny: int, nx: int,
                 z_lo: int, z_hi: int):
        from mrviz.io.soup import SoupWriter

        self.stem, self.normals = stem, bool(normals)
        self.ny, self.nx, self.z_lo, self.z_hi = int(ny), int(nx), int(z_lo), int(z_hi)
        self.nv = self.nf = 0
        self.soup = SoupWriter(stem + ".soup") if soup else None
        self.ply = bool(ply)
        self._seams: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        if self.ply:
            suffix = f".tmp-{os.getpid()}"
            self._vf = open(stem + ".v" + suffix, "wb")
            self._ff = open(stem + ".f" + suffix, "wb")
            self._vf.write(b"\0" * PLY_HEADER_BYTES)  # room for the header
            entries = weld_table_entries(ny, nx)
            self._tags = np.full(entries, -1, np.int32)
            self._index = np.empty(entries, np.int32)

    def add(self, rec: np.ndarray) -> None:
        """Append triangle records (:func:`~mrviz.kernels.marching_cubes.record_dtype`;
        with ids for PLY output), shape (n,), continuing in cell-layer order."""
        n = len(rec)
        if n == 0:
            return
        if self.soup is not None:
            self.soup.write(rec["p"].reshape(n, 3, 3))
        if not self.ply:
            self.nf += n
            return
        verts, faces, ids, self.nv = weld_stream(rec, self.normals, self._tags, self._index,
                                                 self.nv, self.ny, self.nx)
        if self.nv >= 2**31:
            raise ValueError(f"{self.stem}: too many vertices for int32 PLY indices")
        verts.tofile(self._vf)
        faces.tofile(self._ff)
        first = self.nv - len(ids)
        z = vertex_slice(ids, self.ny, self.nx)
        seam = (z == self.z_lo) | (z == self.z_hi)
        if seam.any():
            k = np.flatnonzero(seam)
            self._seams.append((ids[k], first + k, z[k]))
        self.nf += n

    def close(self) -> None:
        """Rename the blocks into place, then write the seam tables (the part's
        completion mark)."""
        from mrviz.io.atomic import atomic_path

        if self.soup is not None:
            self.soup.close()
        if not self.ply:
            return
        self._vf.close()
        self._ff.close()
        os.replace(self._vf.name, self.stem + ".v")
        os.replace(self._ff.name, self.stem + ".f")
        seams = self._seams or [(np.empty(0, np.uint64), np.empty(0, np.int64),
                                 np.empty(0, np.int64))]
        ids, idx, z = (np.concatenate(a) for a in zip(*seams, strict=True))
        tables = {}
        for name, zz in (("low", self.z_lo), ("high", self.z_hi)):
            m = z == zz
            order = np.argsort(ids[m], kind="stable")
            tables[f"{name}_ids"], tables[f"{name}_idx"] = ids[m][order], idx[m][order]
        with atomic_path(self.stem + ".seam.npz") as tmp, open(tmp, "wb") as fh:
            np.savez(fh, counts=np.array([self.nv, self.nf], np.int64), **tables)

    def abort(self) -> None:
        if self.soup is not None:
            self.soup.abort()
        if self.ply:
            for fh in (self._vf, self._ff):
                fh.close()
                if os.path.exists(fh.name):
                    os.remove(fh.name)


# --------------------------------------------------------------------------- publish


def level_parts(tmp_dir: str) -> dict[int, list[tuple[int, str]]]:
    """``{level: [(slab, stem), ...]}`` of the whole parts in ``tmp_dir``, slab order."""
    out: dict[int, set[tuple[int, str]]] = {}
    for name in os.listdir(tmp_dir):
        m = PART_RE.match(name)
        if m:
            lv, slab = int(m.group(1)), int(m.group(2))
            out.setdefault(lv, set()).add((slab, os.path.join(tmp_dir, part_stem(lv, slab))))
    return {k: sorted(v) for k, v in out.items()}


def merge_soups(paths: list[str], final: str) -> int:
    """Concatenate soup parts (in order) into ``final`` with one merged sidecar;
    returns the triangle count."""
    from mrviz.io.soup import sidecar_path

    metas = [json.load(open(sidecar_path(p))) for p in paths]
    meta = dict(metas[0])
    meta["count"] = sum(int(m["count"]) for m in metas)
    b = [m["bounds"] for m in metas if m["bounds"] is not None]
    meta["bounds"] = None if not b else [
        [min(x[0][i] for x in b) for i in range(3)], [max(x[1][i] for x in b) for i in range(3)]]
    with open(paths[0], "ab") as out:
        for p in paths[1:]:
            copy_range(p, out, 0, os.path.getsize(p))
    with open(sidecar_path(final), "w") as f:
        json.dump(meta, f, indent=1)
    os.replace(paths[0], final)
    if sidecar_path(paths[0]) != sidecar_path(final):
        os.remove(sidecar_path(paths[0]))
    for p in paths[1:]:
        os.remove(p)
        os.remove(sidecar_path(p))
    return int(meta["count"])


def join_plys(stems: list[str], final: str, normals: bool, chunk: int = 1 << 20) -> int:
    """Join welded PLY parts (in slab order) into ``final``, dropping the seam
    duplicates (see the module doc); memory: the seam tables and ``chunk``
    records. Returns the face count."""
    vdt = ply_vertex_dtype(normals)
    seams = [np.load(s + ".seam.npz") for s in stems]
    counts = [tuple(int(c) for c in t["counts"]) for t in seams]
    # pass 1: seam matches and where every part's new vertices start
    maps = []  # per part: (offset, matched local indices sorted, their global indices)
    prev_ids = np.empty(0, np.uint64)
    prev_g = np.empty(0, np.int64)
    total = 0
    for t, (nv, _) in zip(seams, counts, strict=True):
        lo_ids, lo_idx = t["low_ids"], t["low_idx"]
        if len(prev_ids) and len(lo_ids):
            pos = np.minimum(np.searchsorted(prev_ids, lo_ids), len(prev_ids) - 1)
            hit = prev_ids[pos] == lo_ids
        else:
            pos = np.zeros(len(lo_ids), np.int64)
            hit = np.zeros(len(lo_ids), bool)
        ml, gm = lo_idx[hit], prev_g[pos[hit]]
        order = np.argsort(ml)
        ml, gm = ml[order], gm[order]
        maps.append((total, ml, gm))
        prev_ids, prev_g = t["high_ids"], _to_global(t["high_idx"], total, ml, gm)
        total += nv - len(ml)
    nf_total = sum(c[1] for c in counts)
    header = ply_header(total, nf_total, normals)  # checks the vertex count
    base = stems[0] + ".v"
    with open(base, "r+b") as out:
        out.seek(0, os.SEEK_END)
        for s, (nv, _), (_, ml, _) in zip(stems[1:], counts[1:], maps[1:], strict=True):
            if len(ml) == 0:
                copy_range(s + ".v", out, PLY_HEADER_BYTES, nv * vdt.itemsize)
                continue
            with open(s + ".v", "rb") as src:
                src.seek(PLY_HEADER_BYTES)
                for a in range(0, nv, chunk):
                    v = np.fromfile(src, vdt, min(chunk, nv - a))
                    keep = np.ones(len(v), bool)
                    i, j = np.searchsorted(ml, [a, a + len(v)])
                    keep[ml[i:j] - a] = False
                    v[keep].tofile(out)
        for s, (nv, nf), (base_idx, ml, gm) in zip(stems, counts, maps, strict=True):
            if base_idx == 0 and len(ml) == 0:  # indices are global already
                copy_range(s + ".f", out, 0, nf * PLY_FACE_DTYPE.itemsize)
                continue
            remap = _to_global(np.arange(nv, dtype=np.int64), base_idx, ml, gm).astype("<i4")
            with open(s + ".f", "rb") as src:
                for a in range(0, nf, chunk):
                    f = np.fromfile(src, PLY_FACE_DTYPE, min(chunk, nf - a))
                    f["i"] = remap[f["i"]]
                    f.tofile(out)
        out.seek(0)
        out.write(header)
    os.replace(base, final)
    for i, s in enumerate(stems):
        for ext in ((".f", ".seam.npz") if i == 0 else (".v", ".f", ".seam.npz")):
            os.remove(s + ext)
    return nf_total


def _to_global(idx: np.ndarray, base: int, ml: np.ndarray, gm: np.ndarray) -> np.ndarray:
    """Global vertex index of part-local indices: a matched seam vertex maps to
    the earlier part's vertex, any other to ``base`` + its rank among the unmatched."""
    if len(ml) == 0:
        return idx + base
    pos = np.searchsorted(ml, idx)
    out = idx + base - pos
    pc = np.minimum(pos, len(ml) - 1)
    hit = ml[pc] == idx
    out[hit] = gm[pc[hit]]
    return out


def join_level(parts: list[tuple[int, str]], soup_path: str | None,
               ply_path: str | None, normals: bool) -> int:
    """Make one level's parts whole at ``soup_path`` and/or ``ply_path``;
    returns its triangle count."""
    stems = [s for _, s in parts]
    count = 0
    if soup_path:
        count = merge_soups([s + ".soup" for s in stems], soup_path)
    if ply_path:
        count = join_plys(stems, ply_path, normals)
    return count
