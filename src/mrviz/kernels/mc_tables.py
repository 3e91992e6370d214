"""Marching-cubes case tables, generated in code so that neighbouring cells agree.

Cell layout (the classic Lorensen & Cline numbering), in cell coordinates
``(x, y, z)`` with ``x`` the fastest array axis::

    corners  0 (0,0,0)  1 (1,0,0)  2 (1,1,0)  3 (0,1,0)
             4 (0,0,1)  5 (1,0,1)  6 (1,1,1)  7 (0,1,1)
    edges    0: 0-1  1: 1-2  2: 3-2  3: 0-3  4: 4-5  5: 5-6
             6: 7-6  7: 4-7  8: 0-4  9: 1-5  10: 2-6  11: 3-7

A corner is *above* when its value is ``>= isovalue``; bit ``i`` of the case
index is corner ``i``.

How the table is made (and why it has no cracks)
------------------------------------------------
Instead of copying the 15 classic configurations (whose ambiguous faces are
triangulated differently by the two cells sharing them, which opens cracks), the
surface of every case is built face by face:

1. On each of the six cube faces, the iso-contour is a set of segments joining
   the crossings on that face's edges. A face with one, two adjacent or three
   above corners has one segment, which is unique. A face whose two above corners
   are diagonal ("ambiguous face") has two segments and two possible pairings.
2. The pairing of an ambiguous face is decided by the **asymptotic decider**
   (Nielson & Hamann 1991): the above corners are connected across the face iff
   the bilinear interpolant's saddle value is above the isovalue, i.e. iff
   ``(p1 - c) (p2 - c) > (q1 - c) (q2 - c)`` for the above diagonal ``p`` and the
   below diagonal ``q`` (ties: not connected). The test reads only the four
   values of that face, evaluated symmetrically, so both cells sharing a face
   compute the same answer bit for bit and draw the same two segments.
   Bit ``f`` of a cell's *face-decision index* is that answer for face ``f``;
   it is only computed for the faces listed in :data:`AMBIGUOUS_FACES`.
3. The segments of the six faces, oriented so the above region lies to their
   left seen from outside the cube, chain into closed loops on the cube's
   surface (every crossed edge is the end of one segment and the start of
   another). Each loop is triangulated without any diagonal that joins two
   crossings of one face (such a diagonal lies in the face, where the neighbour
   might draw it too); among those, the triangulation of least area. The 116
   saddle configurations whose loop has no such triangulation get a vertex at
   the cell centre (mean of the loop's crossings) and a fan around it.

Since each cell's triangles are bounded on every face by exactly the segments
that face's four values dictate, two cells sharing a face share every boundary
edge of their triangles: a closed surface has no cracks. Interior ambiguity
(tunnels through a cell) is not resolved; it changes topology but cannot crack.

Triangles are wound so that their right-hand normal points from the above side
to the below side (towards decreasing values, scikit-image's "descent").
"""

from __future__ import annotations

import math
import os

import numpy as np

CORNERS = np.array(
    [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]],
    dtype=np.int64,
)
#: ``EDGE_CORNERS[e] = (a, b)``: corner ``a`` is the lower end of edge ``e``.
EDGE_CORNERS = np.array(
    [[0, 1], [1, 2], [3, 2], [0, 3], [4, 5], [5, 6],
     [7, 6], [4, 7], [0, 4], [1, 5], [2, 6], [3, 7]],
    dtype=np.int64,
)
#: Offset of each edge's lower end from the cell's corner 0, shape (12, 3) (x, y, z).
EDGE_LOWER = CORNERS[EDGE_CORNERS[:, 0]]
#: Axis of each edge (0 = x, 1 = y, 2 = z), shape (12,).
EDGE_AXIS = np.argmax(CORNERS[EDGE_CORNERS[:, 1]] - CORNERS[EDGE_CORNERS[:, 0]], axis=1)


def _faces() -> tuple[np.ndarray, np.ndarray]:
    """The six faces as corner quadruples, counter-clockwise seen from outside.

    Returns
    -------
    faces : numpy.ndarray, shape (6, 4), int64
        Face ``f`` lies on ``x=0, x=1, y=0, y=1, z=0, z=1`` for ``f = 0..5``.
    normals : numpy.ndarray, shape (6, 3), int64
        Outward normals.
    """
    faces = np.zeros((6, 4), np.int64)
    normals = np.zeros((6, 3), np.int64)
    for f in range(6):
        axis, side = divmod(f, 2)
        n = np.zeros(3)
        n[axis] = 1.0 if side else -1.0
        members = [c for c in range(8) if CORNERS[c, axis] == side]
        centre = CORNERS[members].mean(axis=0)
        u = np.zeros(3)
        u[(axis + 1) % 3] = 1.0
        v = np.cross(n, u)  # (u, v, n) right-handed: angles increase counter-clockwise
        ang = [np.arctan2((CORNERS[c] - centre) @ v, (CORNERS[c] - centre) @ u) for c in members]
        faces[f] = [members[i] for i in np.argsort(ang)]
        normals[f] = n
    return faces, normals


FACES, FACE_NORMALS = _faces()


def _edge_of(a: int, b: int) -> int:
    for e, (p, q) in enumerate(EDGE_CORNERS):
        if {int(p), int(q)} == {a, b}:
            return e
    raise ValueError(f"corners {a} and {b} share no edge")


#: ``FACE_EDGES[f, i]`` is the edge from ``FACES[f, i]`` to ``FACES[f, (i+1) % 4]``.
FACE_EDGES = np.array(
    [[_edge_of(int(fc[i]), int(fc[(i + 1) % 4])) for i in range(4)] for fc in FACES]
)


def face_is_ambiguous(case: int, f: int) -> bool:
    """Whether face ``f`` of case ``case`` has its two above corners diagonal."""
    s = [(case >> int(c)) & 1 for c in FACES[f]]
    return s[0] == s[2] and s[1] == s[3] and s[0] != s[1]


def face_segments(case: int, f: int, connected: bool) -> list[tuple[int, int]]:
    """Oriented contour segments ``(from_edge, to_edge)`` on face ``f``.

    Walking the face's boundary counter-clockwise (seen from outside), a crossing
    is an *exit* when it leaves an above corner and an *entry* otherwise. Each
    segment runs from an exit to an entry, which puts the above region on its
    left. On an ambiguous face, ``connected`` pairs each exit with the next entry
    (the below corners are cut off, the above region joins across the face);
    otherwise with the previous entry (the above corners are cut off).
    """
    s = [(case >> int(c)) & 1 for c in FACES[f]]
    crossings = []  # (edge, is_exit) in counter-clockwise order
    for i in range(4):
        if s[i] != s[(i + 1) % 4]:
            crossings.append((int(FACE_EDGES[f, i]), s[i] == 1))
    k = len(crossings)
    segs = []
    for j, (edge, is_exit) in enumerate(crossings):
        if not is_exit:
            continue
        if k == 2 or not connected:
            partner = crossings[(j - 1) % k]
        else:
            partner = crossings[(j + 1) % k]
        segs.append((edge, partner[0]))
    return segs


def case_loops(case: int, face_bits: int) -> list[list[int]]:
    """Closed loops of crossed edges bounding the surface of one cell.

    Parameters
    ----------
    case : int
        Above-corner bits, 0..255.
    face_bits : int
        Bit ``f`` set: on ambiguous face ``f`` the above corners are connected.

    Returns
    -------
    list of list of int
        Each loop lists edge indices in order (right-hand normal towards below).
    """
    nxt: dict[int, int] = {}
    for f in range(6):
        for a, b in face_segments(case, f, bool((face_bits >> f) & 1)):
            if a in nxt:
                raise AssertionError(f"case {case}: edge {a} starts two segments")
            nxt[a] = b
    loops = []
    seen: set[int] = set()
    for start in sorted(nxt):
        if start in seen:
            continue
        loop = [start]
        seen.add(start)
        e = nxt[start]
        while e != start:
            if e in seen:
                raise AssertionError(f"case {case}: segments do not close into loops")
            loop.append(e)
            seen.add(e)
            e = nxt[e]
        loops.append(loop)
    return loops


_MIDS = (CORNERS[EDGE_CORNERS[:, 0]] + CORNERS[EDGE_CORNERS[:, 1]]) / 2.0


def _edge_faces() -> list[set[int]]:
    return [{f for f in range(6) if e in FACE_EDGES[f]} for e in range(12)]


_EDGE_FACES = _edge_faces()


#: Pseudo-edge index of a cell's centre vertex: the mean of the crossings of the
#: loop it triangulates (``CENTRE_MASK``), with an id of its own per cell.
CENTRE = 12


def _triangulate(loop: list[int]) -> list[tuple[int, int, int]]:
    """Triangulate a loop, reversed so the normal points towards below.

    The face segments put the above region on the left, so the loop runs
    clockwise seen from the below side; reversing it makes the right-hand
    normal point to the below side (checked by :func:`check_orientation`).

    The triangulation is the minimum-area one (of the edge midpoints) among
    those whose diagonals never join two crossings of the same cube face: such a
    diagonal would lie in the face, where the neighbouring cell may draw the same
    one, and four triangles would then share an edge. The area criterion avoids
    the folded slivers a plain fan makes on non-planar loops.
    """
    loop = loop[::-1]
    n = len(loop)
    if n == 3:
        return [(loop[0], loop[1], loop[2])]
    p = [tuple(float(c) for c in _MIDS[e]) for e in loop]

    def ok(i: int, j: int) -> bool:
        return (j - i) % n in (1, n - 1) or not (_EDGE_FACES[loop[i]] & _EDGE_FACES[loop[j]])

    def area(i: int, k: int, j: int) -> float:
        if not (ok(i, k) and ok(k, j) and ok(i, j)):
            return math.inf
        (ax, ay, az), (bx, by, bz), (cx, cy, cz) = p[i], p[k], p[j]
        ux, uy, uz, vx, vy, vz = bx - ax, by - ay, bz - az, cx - ax, cy - ay, cz - az
        cx, cy, cz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
        return math.sqrt(cx * cx + cy * cy + cz * cz)

    cost = [[0.0] * n for _ in range(n)]
    split = [[0] * n for _ in range(n)]
    for gap in range(2, n):
        for i in range(n - gap):
            j = i + gap
            best, arg = math.inf, -1
            for k in range(i + 1, j):
                c = cost[i][k] + cost[k][j] + area(i, k, j)
                if c < best - 1e-12:
                    best, arg = c, k
            cost[i][j], split[i][j] = best, arg
    if not math.isfinite(cost[0][n - 1]):
        # Some saddle loops (8, 9 or 12 crossings, 116 of the 656 configurations)
        # cross one face twice and have no such triangulation: fan them around a
        # vertex at the cell's centre instead (``CENTRE``), which no neighbour shares.
        return [(CENTRE, loop[i], loop[(i + 1) % n]) for i in range(n)]
    out: list[tuple[int, int, int]] = []

    def emit(i: int, j: int) -> None:
        if j - i < 2:
            return
        k = split[i][j]
        out.append((loop[i], loop[k], loop[j]))
        emit(i, k)
        emit(k, j)

    emit(0, n - 1)
    return out


def _build() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    amb = np.zeros(256, np.uint8)
    for case in range(256):
        for f in range(6):
            if face_is_ambiguous(case, f):
                amb[case] |= 1 << f
    tris: dict[tuple[int, int], list[tuple[int, int, int]]] = {}
    for case in range(256):
        faces = [f for f in range(6) if (amb[case] >> f) & 1]
        for sub in range(1 << len(faces)):
            bits = sum(1 << f for i, f in enumerate(faces) if (sub >> i) & 1)
            tl: list[tuple[int, int, int]] = []
            for loop in case_loops(case, bits):
                tl.extend(_triangulate(loop))
            tris[(case, bits)] = tl
    max_t = max(len(t) for t in tris.values())
    table = np.full((256, 64, 3 * max_t), -1, np.int8)
    ntri = np.zeros((256, 64), np.uint8)
    edge_mask = np.zeros((256, 64), np.uint16)
    centre_mask = np.zeros((256, 64), np.uint16)
    for (case, bits), tl in tris.items():
        ntri[case, bits] = len(tl)
        for t, tri in enumerate(tl):
            table[case, bits, 3 * t : 3 * t + 3] = tri
            for e in tri:
                edge_mask[case, bits] |= 1 << e
            if tri[0] == CENTRE:
                centre_mask[case, bits] |= (1 << tri[1]) | (1 << tri[2])
    return table, ntri, edge_mask, centre_mask, amb


#: ``TRI_TABLE[case, face_bits, 3*t : 3*t+3]``: edges (or ``CENTRE``) of triangle ``t``;
#: -1 padded. ``NTRI[case, face_bits]``: triangles. ``EDGE_MASK[case, face_bits]``: bit
#: ``e`` set when edge ``e`` (bit 12: the centre) is used. ``CENTRE_MASK``: the edges
#: whose crossings the centre vertex averages. ``AMBIGUOUS_FACES[case]``: bit ``f`` set
#: when face ``f`` needs the decider. Only ``face_bits`` that are subsets of
#: ``AMBIGUOUS_FACES[case]`` are filled.
#: The tables as :func:`_build` makes them, stored beside this module: building
#: them takes about 0.3 s, paid by every process (the driver and each worker)
#: that imports the kernels. ``tests/test_marching_cubes.py`` checks the file
#: against :func:`_build`; :func:`write_tables` rewrites it after a change.
TABLES_FILE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "mc_tables.npz")
_NAMES = ("tri_table", "ntri", "edge_mask", "centre_mask", "ambiguous_faces")


def write_tables(path: str = TABLES_FILE) -> None:
    """Store :func:`_build`'s tables in ``path``."""
    np.savez_compressed(path, **dict(zip(_NAMES, _build(), strict=True)))


def _load() -> tuple[np.ndarray, ...]:
    try:
        with np.load(TABLES_FILE) as z:
            return tuple(z[n] for n in _NAMES)
    except (OSError, KeyError, ValueError):
        return _build()


TRI_TABLE, NTRI, EDGE_MASK, CENTRE_MASK, AMBIGUOUS_FACES = _load()
MAX_TRIANGLES = TRI_TABLE.shape[2] // 3


def check_orientation() -> None:
    """Verify that the surface of every configuration faces its below corners.

    With crossings at edge midpoints, the vector area of each loop's triangles
    must have a positive dot product with the sum, over the loop's edges, of
    the direction from the edge's above corner to its below corner (when that sum
    is not zero, as it is for some saddle loops; those are covered by the
    construction, which orients every loop the same way). Raises
    ``AssertionError``.
    """
    for case in range(1, 255):
        bits_all = int(AMBIGUOUS_FACES[case])
        sub = bits_all
        while True:
            for loop in case_loops(case, sub):
                d = np.zeros(3)
                for ed in loop:
                    a, b = EDGE_CORNERS[ed]
                    d += (CORNERS[b] - CORNERS[a]) * (1 if (case >> int(a)) & 1 else -1)
                vec = np.zeros(3)
                mids = np.vstack([_MIDS, _MIDS[loop].mean(axis=0)])
                for tri in _triangulate(loop):
                    q = mids[list(tri)]
                    vec += np.cross(q[1] - q[0], q[2] - q[0])
                if d @ d > 0 and vec @ d <= 0:
                    raise AssertionError(f"case {case} face bits {sub}: loop {loop} faces above")
            if sub == 0:
                break
            sub = (sub - 1) & bits_all
