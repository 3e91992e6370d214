"""Per-corner normals of an indexed triangle mesh, split at creases.

A corner (a face's use of a vertex) takes the mean of the normals of the
faces around its vertex that are within the feature angle of its own face,
each weighted by its angle at the vertex (so the result does not depend on
how a polygon was cut into triangles): faces meeting at a sharp edge keep their own normals (flat
walls stay flat, edges stay sharp), faces across a gentle bend share one
(curved parts look smooth). This is the per-corner form of what VTK's
``vtkPolyDataNormals`` does with splitting on (feature angle 30 degrees).
Faces are compared up to their orientation (the renderer lights both sides,
and scanned or STL meshes are often wound inconsistently), as VTK's
consistency pass would make them agree first.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def crease_corner_normals(face_normals, corner_face, corner_angle, starts, cos_angle, out):
    """Fill ``out`` with the normal of every corner.

    Parameters
    ----------
    face_normals : numpy.ndarray, shape (m, 3), float64
        Unit face normals (zero for degenerate faces).
    corner_face : numpy.ndarray, shape (c,), int64
        The face of each corner, corners grouped by vertex.
    corner_angle : numpy.ndarray, shape (c,), float64
        The face's angle at each corner (radians), in the same order.
    starts : numpy.ndarray, shape (v + 1,), int64
        Corners ``starts[k]:starts[k + 1]`` share vertex ``k``.
    cos_angle : float
        Faces whose unit normals' dot product (in absolute value) is below
        this are across a crease (-1 or less: none is; smooth shading).
    out : numpy.ndarray, shape (c,) + (3,), float32
        Unit normals, in the order of ``corner_face`` (zero where undefined).
    """
    for k in range(len(starts) - 1):
        a, b = starts[k], starts[k + 1]
        for i in range(a, b):
            fi = corner_face[i]
            nx, ny, nz = face_normals[fi, 0], face_normals[fi, 1], face_normals[fi, 2]
            sx, sy, sz = 0.0, 0.0, 0.0
            if nx != 0.0 or ny != 0.0 or nz != 0.0:
                for j in range(a, b):
                    fj = corner_face[j]
                    mx, my, mz = face_normals[fj, 0], face_normals[fj, 1], face_normals[fj, 2]
                    d = nx * mx + ny * my + nz * mz
                    if (mx != 0.0 or my != 0.0 or mz != 0.0) and abs(d) >= cos_angle:
                        w = corner_angle[j]
                        if d < 0.0:  # wound the other way: the same surface side
                            w = -w
                        sx += w * mx
                        sy += w * my
                        sz += w * mz
            ln = np.sqrt(sx * sx + sy * sy + sz * sz)
            if ln > 0.0:
                out[i, 0], out[i, 1], out[i, 2] = sx / ln, sy / ln, sz / ln
            else:
                out[i, 0], out[i, 1], out[i, 2] = 0.0, 0.0, 0.0
