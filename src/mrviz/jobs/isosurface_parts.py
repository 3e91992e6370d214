"""Isosurface output in parts: one part per (isovalue, slab range) reducer, made
whole at publish.

A reduce task writes, for every isovalue it holds, the part of the surface of
its slab range (``iso_NNN.pSSSSSS.*``, ``SSSSSS`` the first slab):

* the triangle soup of the part (``.soup`` + sidecar), streamed;
* with PLY output, the part welded into an indexed binary PLY (``.ply``),
  streamed in bounded memory: triangles come in cell-layer order, so a vertex
  can only be used again by triangles of the next layer and only the vertices
  of the last two or three slices are kept for welding (:class:`WeldedPartWriter`);
  plus its *seam tables* (``.seam.npz``): the grid-edge ids and part indices of
  its vertices on its lowest and on its highest slice.

Publish (:func:`merge_level`) concatenates the soups in slab order (merging the
sidecars) and merges the PLY parts streaming: a vertex of part ``k`` on its
lowest slice whose grid-edge id is in part ``k - 1``'s highest-slice table is
the same vertex (edge ids are global and vertex coordinates are computed from
the same two voxels in every slab), so it is dropped and its faces point at
the earlier one. Vertices are numbered in order of first use over the whole
triangle sequence, so the welded PLY has the same bytes whatever the slab and
reducer counts. A level held by one part is simply renamed.
"""

from __future__ import annotations

import json
import os
import re
import shutil

import numpy as np

from mrviz.kernels.marching_cubes import CENTRE_ID_BIT, record_edges, weld_indices

PART_RE = re.compile(r"^iso_(\d{3,})\.p(\d{6,})\.(soup|ply)$")
_FACE_DT = np.dtype([("n", "u1"), ("i", "<i4", (3,))])


def part_stem(level: int, slab: int) -> str:
    """``iso_NNN.pSSSSSS`` (level index, first slab of the part)."""
    return f"iso_{level:03d}.p{slab:06d}"


def vertex_dtype(normals: bool) -> np.dtype:
    """PLY vertex record: ``x y z`` (and ``nx ny nz``) little-endian float32."""
    names = ["x", "y", "z"] + (["nx", "ny", "nz"] if normals else [])
    return np.dtype([(n, "<f4") for n in names])


def ply_header(n_vertices: int, n_faces: int, normals: bool) -> bytes:
    """The header :func:`mrviz.io.meshes.write_ply` writes (same bytes)."""
    header = ["ply", "format binary_little_endian 1.0", "comment written by mrviz",
              f"element vertex {n_vertices}"]
    header += [f"property float {n}" for n in vertex_dtype(normals).names]
    header += [f"element face {n_faces}", "property list uchar int vertex_indices",
               "end_header"]
    return ("\n".join(header) + "\n").encode("ascii")


def read_part_header(path: str) -> tuple[int, int, int]:
    """``(vertices, faces, data offset)`` of a PLY written by this module."""
    with open(path, "rb") as f:
        head = f.read(4096)
    end = head.index(b"end_header\n") + len(b"end_header\n")
    text = head[:end].decode("ascii")
    nv = int(re.search(r"element vertex (\d+)", text).group(1))
    nf = int(re.search(r"element face (\d+)", text).group(1))
    return nv, nf, end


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


def _copy_range(src, dst, nbytes: int, buf: int = 16 << 20) -> None:
    left = nbytes
    while left > 0:
        data = src.read(min(buf, left))
        if not data:
            raise OSError(f"{src.name}: shorter than its header says")
        dst.write(data)
        left -= len(data)


class _SliceTable:
    """Vertices (id, part index) on the lowest or highest slice seen so far."""

    def __init__(self, highest: bool):
        self.highest = highest
        self.z: int | None = None
        self.ids: list[np.ndarray] = []
        self.idx: list[np.ndarray] = []

    def add(self, ids: np.ndarray, idx: np.ndarray, z: np.ndarray) -> None:
        if len(ids) == 0:
            return
        cz = int(z.max() if self.highest else z.min())
        if self.z is None or (cz > self.z if self.highest else cz < self.z):
            self.z, self.ids, self.idx = cz, [], []
        if cz == self.z:
            m = z == cz
            self.ids.append(ids[m])
            self.idx.append(idx[m])

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        ids = np.concatenate(self.ids) if self.ids else np.empty(0, np.uint64)
        idx = np.concatenate(self.idx) if self.idx else np.empty(0, np.int64)
        order = np.argsort(ids, kind="stable")
        return ids[order], idx[order]


class WeldedPartWriter:
    """Weld a stream of triangle records (in cell-layer order) into a PLY part.

    Parameters
    ----------
    path : str
        The part's PLY; its seam tables go to ``path[:-4] + ".seam.npz"``.
    normals : bool
        Records carry normals (field ``n``) and the PLY gets them.
    ny, nx : int
        Array shape of the volume's slices (to decode vertex slices from ids).
    memory : int
        Task memory budget: triangles are welded in pieces of about
        ``memory / 64`` bytes of temporaries.
    scratch_dir : str, optional
        Where the vertex and face streams wait for the header (default: next
        to ``path``).
    """

    def __init__(self, path: str, normals: bool, ny: int, nx: int, memory: int = 256 << 20,
                 scratch_dir: str | None = None):
        self.path, self.normals, self.ny, self.nx = path, bool(normals), int(ny), int(nx)
        self.piece = max(4096, memory // 64 // 256)
        self.vdt = vertex_dtype(self.normals)
        tmp = os.path.join(scratch_dir, os.path.basename(path)) if scratch_dir else path
        self._vf = open(tmp + ".v.tmp", "wb")
        self._ff = open(tmp + ".f.tmp", "wb")
        self.nv = 0
        self.nf = 0
        self._carry_ids = np.empty(0, np.uint64)
        self._carry_idx = np.empty(0, np.int64)
        self.peak_carry = 0  # most vertices held for welding at once
        self.low = _SliceTable(highest=False)
        self.high = _SliceTable(highest=True)

    def add(self, rec: np.ndarray) -> None:
        """Append triangle records (:func:`~mrviz.kernels.marching_cubes.record_dtype`
        with ids), shape (n,)."""
        for s in range(0, len(rec), self.piece):
            self._add(rec[s:s + self.piece])

    def _add(self, rec: np.ndarray) -> None:
        n = len(rec)
        if n == 0:
            return
        edges = record_edges(rec)
        faces, first = weld_indices(edges)  # piece-local vertices in first-use order
        vid = edges.reshape(-1)[first]
        cids = self._carry_ids
        if len(cids):
            pos = np.minimum(np.searchsorted(cids, vid), len(cids) - 1)
            found = cids[pos] == vid
        else:
            pos = np.zeros(len(vid), np.int64)
            found = np.zeros(len(vid), bool)
        new = ~found
        k = int(new.sum())
        g = np.empty(len(vid), np.int64)
        g[found] = self._carry_idx[pos[found]]
        g[new] = self.nv + np.arange(k)
        self.nv += k
        if self.nv >= 2**31:
            raise ValueError(f"{self.path}: too many vertices for int32 PLY indices")
        corners = first[new]
        v = np.empty(k, self.vdt)
        pts = np.ascontiguousarray(rec["p"]).reshape(-1, 3)[corners]
        v["x"], v["y"], v["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
        if self.normals:
            nrm = np.ascontiguousarray(rec["n"]).reshape(-1, 3)[corners]
            v["nx"], v["ny"], v["nz"] = nrm[:, 0], nrm[:, 1], nrm[:, 2]
        v.tofile(self._vf)
        f = np.empty(n, _FACE_DT)
        f["n"] = 3
        f["i"] = g[faces]
        f.tofile(self._ff)
        self.nf += n
        nid, nidx = vid[new], g[new]
        z = vertex_slice(nid, self.ny, self.nx)
        self.low.add(nid, nidx, z)
        self.high.add(nid, nidx, z)
        # later triangles lie in this piece's last cell layer or above, so they
        # use no vertex below the last triangle's lowest vertex slice minus one
        zcut = int(vertex_slice(edges[-1], self.ny, self.nx).min()) - 1
        ids = np.concatenate([cids, nid])
        idx = np.concatenate([self._carry_idx, nidx])
        keep = vertex_slice(ids, self.ny, self.nx) >= zcut
        ids, idx = ids[keep], idx[keep]
        order = np.argsort(ids, kind="stable")
        self._carry_ids, self._carry_idx = ids[order], idx[order]
        self.peak_carry = max(self.peak_carry, len(ids))

    def close(self) -> None:
        """Write ``path`` (header, vertices, faces) and the seam tables."""
        from mrviz.io.atomic import atomic_path

        self._vf.close()
        self._ff.close()
        lo_ids, lo_idx = self.low.arrays()
        hi_ids, hi_idx = self.high.arrays()
        seam = self.path[:-4] + ".seam.npz"
        with atomic_path(seam) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, low_ids=lo_ids, low_idx=lo_idx, high_ids=hi_ids, high_idx=hi_idx)
        with atomic_path(self.path) as tmp, open(tmp, "wb") as out:
            out.write(ply_header(self.nv, self.nf, self.normals))
            for part in (self._vf.name, self._ff.name):
                with open(part, "rb") as src:
                    shutil.copyfileobj(src, out, 16 << 20)
        self.abort()

    def abort(self) -> None:
        for fh in (self._vf, self._ff):
            fh.close()
            if os.path.exists(fh.name):
                os.remove(fh.name)


# --------------------------------------------------------------------------- publish


def level_parts(tmp_dir: str) -> dict[int, list[tuple[int, str]]]:
    """``{level: [(first slab, stem), ...]}`` of the parts in ``tmp_dir``, slab order."""
    out: dict[int, set[tuple[int, str]]] = {}
    for name in os.listdir(tmp_dir):
        m = PART_RE.match(name)
        if m:
            lv, slab = int(m.group(1)), int(m.group(2))
            out.setdefault(lv, set()).add((slab, name[: name.rindex(".")]))
    return {k: sorted(v) for k, v in out.items()}


def merge_soups(paths: list[str], final: str) -> None:
    """Concatenate soup parts (in order) into ``final`` with one merged sidecar."""
    from mrviz.io.soup import sidecar_path

    metas = [json.load(open(sidecar_path(p))) for p in paths]
    meta = dict(metas[0])
    meta["count"] = sum(int(m["count"]) for m in metas)
    b = [m["bounds"] for m in metas if m["bounds"] is not None]
    meta["bounds"] = None if not b else [
        [min(x[0][i] for x in b) for i in range(3)], [max(x[1][i] for x in b) for i in range(3)]]
    if meta.get("scalar"):
        r = [m["scalar_range"] for m in metas if m["scalar_range"] is not None]
        meta["scalar_range"] = [min(x[0] for x in r), max(x[1] for x in r)] if r else None
    with open(paths[0], "ab") as out:
        for p in paths[1:]:
            with open(p, "rb") as src:
                shutil.copyfileobj(src, out, 16 << 20)
    with open(sidecar_path(final), "w") as f:
        json.dump(meta, f, indent=1)
    os.replace(paths[0], final)
    os.remove(sidecar_path(paths[0]))
    for p in paths[1:]:
        os.remove(p)
        os.remove(sidecar_path(p))


def merge_plys(paths: list[str], final: str, normals: bool, chunk: int = 1 << 20) -> None:
    """Merge welded PLY parts (in slab order) into ``final``, dropping the seam
    duplicates (see the module doc); memory: the seam tables and ``chunk`` records."""
    vdt = vertex_dtype(normals)
    heads = [read_part_header(p) for p in paths]
    # pass 1: seam matches and where every part's new vertices start
    maps = []  # per part: (offset, matched local indices sorted, their global indices)
    prev_ids = np.empty(0, np.uint64)
    prev_g = np.empty(0, np.int64)
    total = 0
    for p, (nv, _, _) in zip(paths, heads, strict=True):
        seam = np.load(p[:-4] + ".seam.npz")
        lo_ids, lo_idx = seam["low_ids"], seam["low_idx"]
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
        hi_ids, hi_idx = seam["high_ids"], seam["high_idx"]
        prev_ids, prev_g = hi_ids, _to_global(hi_idx, total, ml, gm)
        total += nv - len(ml)
    nf_total = sum(h[1] for h in heads)
    if total >= 2**31:
        raise ValueError(f"{final}: too many vertices for int32 PLY indices")
    from mrviz.io.atomic import atomic_path

    with atomic_path(final) as tmp, open(tmp, "wb") as out:
        out.write(ply_header(total, nf_total, normals))
        for p, (nv, _, off), (_, ml, _) in zip(paths, heads, maps, strict=True):
            with open(p, "rb") as src:
                src.seek(off)
                if len(ml) == 0:
                    _copy_range(src, out, nv * vdt.itemsize)
                    continue
                for s in range(0, nv, chunk):
                    v = np.fromfile(src, vdt, min(chunk, nv - s))
                    keep = np.ones(len(v), bool)
                    a, b = np.searchsorted(ml, [s, s + len(v)])
                    keep[ml[a:b] - s] = False
                    v[keep].tofile(out)
        for p, (nv, nf, off), (base, ml, gm) in zip(paths, heads, maps, strict=True):
            with open(p, "rb") as src:
                src.seek(off + nv * vdt.itemsize)
                if base == 0 and len(ml) == 0:  # the first part: indices are global already
                    _copy_range(src, out, nf * _FACE_DT.itemsize)
                    continue
                for s in range(0, nf, chunk):
                    f = np.fromfile(src, _FACE_DT, min(chunk, nf - s))
                    idx = f["i"].astype(np.int64)
                    f["i"] = _to_global(idx, base, ml, gm)
                    f.tofile(out)
    for p in paths:
        os.remove(p)
        os.remove(p[:-4] + ".seam.npz")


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


def merge_level(tmp_dir: str, level: int, parts: list[tuple[int, str]], soup_name: str,
                ply_name: str, soup: bool, ply: bool, normals: bool) -> None:
    """Make level ``level``'s parts whole: ``soup_name`` and ``ply_name`` in ``tmp_dir``."""
    from mrviz.io.soup import sidecar_path

    stems = [os.path.join(tmp_dir, s) for _, s in parts]
    if soup:
        paths = [s + ".soup" for s in stems]
        final = os.path.join(tmp_dir, soup_name)
        if len(paths) == 1:
            os.replace(sidecar_path(paths[0]), sidecar_path(final))
            os.replace(paths[0], final)
        else:
            merge_soups(paths, final)
    if ply:
        paths = [s + ".ply" for s in stems]
        final = os.path.join(tmp_dir, ply_name)
        if len(paths) == 1:
            os.replace(paths[0], final)
            os.remove(paths[0][:-4] + ".seam.npz")
        else:
            merge_plys(paths, final, normals)
