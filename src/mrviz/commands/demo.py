"""``mrviz demo``: render a real picture on the local engine and say where it is."""

from __future__ import annotations

import argparse
import os

import numpy as np

from mrviz.commands._common import add_engine_args, check_report, engine_kwargs, report_path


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
    here = os.path.dirname(os.path.abspath(__file__))
    candidates = [os.environ.get("MRVIZ_DATA", ""),
                  os.path.join(here, "..", "..", "..", "..", "shared", "data"),
                  "/work/shared/data"]
    for d in candidates:
        p = os.path.join(d, "bunny.obj") if d else ""
        if p and os.path.isfile(p):
            return os.path.abspath(p)
    return None


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "demo", help="render a demo picture (the Stanford bunny, or a torus knot)",
        description="Render the Stanford bunny (bunny.obj from $MRVIZ_DATA or ../shared/data) "
                    "or, without it, a generated torus knot, as a MapReduce render job on the "
                    "local engine, and print where the PNG is.")
    p.add_argument("-o", "--output", default="mrviz-demo.png", help="PNG to write")
    p.add_argument("--mesh", default=None, help="render this mesh instead")
    p.add_argument("--size", default="960x720", help="image size WxH (default 960x720)")
    add_engine_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mrviz.commands.render import parse_image_size, summary, write_job_report
    from mrviz.io.atomic import image_outputs
    from mrviz.io.meshes import Mesh, read_mesh
    from mrviz.jobs.render import render

    try:
        size = parse_image_size(args.size)
    except argparse.ArgumentTypeError as e:
        from mrviz.errors import InputError

        raise InputError(f"--size: {e}") from None
    path = args.mesh or find_bunny()
    view = {"supersample": 2, "background": (250, 250, 247), "color": (222, 200, 160)}
    if path is not None:
        mesh = read_mesh(path)
        what = path
        # bunny.obj is z-up; other meshes are shown y-up
        up = "z" if os.path.basename(path) == "bunny.obj" and args.mesh is None else "y"
        view.update(up=up, azimuth=215.0, elevation=12.0, zoom=1.35)
    else:
        v, f = torus_knot()
        mesh = Mesh(v, f)
        what = "a generated (2, 3) torus knot"
        view.update(up="y", azimuth=0.0, elevation=35.0, zoom=1.2, color=(120, 170, 220))
    kw = engine_kwargs(args)
    check_report(args, report_path(args, args.output), [path] if path else [],
                 image_outputs(args.output))
    result = render(mesh, args.output, size=size, **view, **kw)
    print(f"rendered {what}")
    print(summary(result, args.output))
    print(f"report: {write_job_report(result, args, args.output)}")
    print(f"picture: {os.path.abspath(args.output)}")
    return 0
