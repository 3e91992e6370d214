"""``mrviz demo``: render a real picture on the local engine and say where it is."""

from __future__ import annotations

import argparse
import os

import numpy as np

from mrviz.commands._common import (
    add_engine_args,
    engine_kwargs,
    parse_image_size,
    render_line,
    report_path,
)


def torus_knot(p: int = 2, q: int = 3, n: int = 720, m: int = 48, tube: float = 0.28
               ) -> tuple[np.ndarray, np.ndarray]:
    """A (p, q) torus-knot tube.

    Returns
    -------
    vertices : numpy.ndarray, shape (n * m, 3), float32
    faces : numpy.ndarray, shape (2 * n * m, 3), int64
    """
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)

    def curve(t):
        r = 2 + np.cos(q * t)
        return np.stack([r * np.cos(p * t), r * np.sin(p * t), -np.sin(q * t)], axis=-1)

    c = curve(t)
    tan = curve(t + 1e-4) - curve(t - 1e-4)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    nrm = np.cross(tan, np.array([0.0, 0.0, 1.0]))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    bin_ = np.cross(tan, nrm)
    a = np.linspace(0, 2 * np.pi, m, endpoint=False)
    v = (c[:, None, :] + tube * (np.cos(a)[None, :, None] * nrm[:, None, :]
                                 + np.sin(a)[None, :, None] * bin_[:, None, :]))
    i, j = np.meshgrid(np.arange(n), np.arange(m), indexing="ij")
    v00 = i * m + j
    v10 = ((i + 1) % n) * m + j
    v01 = i * m + (j + 1) % m
    v11 = ((i + 1) % n) * m + (j + 1) % m
    faces = np.concatenate([np.stack([v00, v10, v11], -1).reshape(-1, 3),
                            np.stack([v00, v11, v01], -1).reshape(-1, 3)])
    return v.reshape(-1, 3).astype(np.float32), faces.astype(np.int64)


def find_bunny() -> str | None:
    """``bunny.obj`` in ``$MRVIZ_DATA``, or None (the packaged bunny comes next)."""
    d = os.environ.get("MRVIZ_DATA")
    p = os.path.join(d, "bunny.obj") if d else ""
    return os.path.abspath(p) if p and os.path.isfile(p) else None


def demo_mesh(path: str | None):
    """The demo's mesh: ``path``, else ``$MRVIZ_DATA/bunny.obj``, else the
    bunny packaged with mrviz, else ``bunny.obj`` of ``shared/data`` beside a
    checkout, else a generated torus knot.

    Returns
    -------
    mesh : mrviz.io.meshes.Mesh
    what : str
        What it is, for the user.
    bunny : bool
        Whether it is the (z-up) bunny.
    path : str or None
        The file it was read from.
    """
    from mrviz.data import checkout_data_dir, packaged_bunny
    from mrviz.io.meshes import Mesh, read_mesh

    if path is not None:
        return read_mesh(path), path, False, path
    found = find_bunny()
    if found:
        return read_mesh(found), found, True, found
    packaged = packaged_bunny()
    if packaged is not None:
        return Mesh(*packaged), "the Stanford bunny (packaged with mrviz)", True, None
    shared = checkout_data_dir()
    if shared and os.path.isfile(os.path.join(shared, "bunny.obj")):
        p = os.path.join(shared, "bunny.obj")
        return read_mesh(p), p, True, p
    return Mesh(*torus_knot()), "a generated (2, 3) torus knot", False, None


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "demo", help="render a demo picture (the Stanford bunny)",
        description="Render the Stanford bunny (bunny.obj from $MRVIZ_DATA, else the copy "
                    "packaged with mrviz) as a MapReduce render job on the local engine, and "
                    "print where the PNG is.")
    p.add_argument("-o", "--output", default="mrviz-demo.png", help="PNG to write")
    p.add_argument("--mesh", default=None, help="render this mesh instead")
    p.add_argument("--size", default="960x720", help="image size WxH (default 960x720)")
    add_engine_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mrviz.api import render

    try:
        size = parse_image_size(args.size)
    except argparse.ArgumentTypeError as e:
        from mrviz.errors import InputError

        raise InputError(f"--size: {e}") from None
    mesh, what, bunny, path = demo_mesh(args.mesh)
    view = {"supersample": 2, "background": (250, 250, 247), "color": (222, 200, 160)}
    if bunny:  # the bunny is z-up
        view.update(up="z", azimuth=215.0, elevation=12.0, zoom=1.35)
    elif args.mesh is not None:
        view.update(up="y", azimuth=215.0, elevation=12.0, zoom=1.35)
    else:
        view.update(up="y", azimuth=0.0, elevation=35.0, zoom=1.2, color=(120, 170, 220))
    report = report_path(args, args.output)
    result = render(mesh, args.output, size=size, **view, **engine_kwargs(args, report))
    print(f"rendered {what}")
    print(render_line(result, args.output))
    print(f"report: {report}")
    print(f"picture: {os.path.abspath(args.output)}")
    return 0
