"""Options and helpers shared by every command."""

from __future__ import annotations

import argparse
import re
from typing import Any

from mrviz.errors import InputError

_UNITS = {"": 1, "B": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}


def parse_size(text: str) -> int:
    """Parse a size such as ``256M``, ``4G``, ``1.5GiB`` or ``1048576`` into bytes."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([KMGT]?)(?:I?B)?\s*", str(text).upper())
    if not m:
        raise argparse.ArgumentTypeError(f"not a size: {text!r} (use e.g. 256M, 4G)")
    value = float(m.group(1)) * _UNITS[m.group(2)]
    if value < 1:
        raise argparse.ArgumentTypeError(f"size must be positive: {text!r}")
    return int(value)


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1: {text!r}")
    return value


def add_engine_args(p: argparse.ArgumentParser) -> None:
    """Add the engine options every command shares."""
    g = p.add_argument_group("engine")
    g.add_argument("--engine", choices=["inline", "local", "spark", "dask"], default="local",
                   help="inline: one process; local: process pool (default); spark: PySpark; "
                        "dask: dask.distributed")
    g.add_argument("--workers", type=positive_int, default=None,
                   help="concurrent tasks (default: the cores)")
    g.add_argument("--reducers", type=positive_int, default=None,
                   help="reduce tasks (default: chosen from the data)")
    g.add_argument("--memory", type=parse_size, default=None,
                   help="memory budget of one task, e.g. 256M (default 512M)")
    g.add_argument("--spark-master", default=None,
                   help="Spark master URL (default local[WORKERS])")
    g.add_argument("--dask-scheduler", default=None, metavar="ADDRESS",
                   help="Dask scheduler tcp://HOST:PORT or scheduler file (default "
                        "$MRVIZ_DASK_SCHEDULER; without one: a LocalCluster of WORKERS "
                        "processes)")
    g.add_argument("--dask-shuffle", choices=["file", "memory"], default="file",
                   help="Dask: map outputs as files in $MRVIZ_TMPDIR, which every worker "
                        "must read (default), or held in the workers' memory")
    g.add_argument("--max-attempts", type=positive_int, default=4,
                   help="attempts per task before the job fails (default 4)")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    g.add_argument("--report", default=None,
                   help="where to write the JSON job report (default: next to the output)")
    g.add_argument("--verbose", action="store_true",
                   help="a failed job prints its task's full trace; Spark's own log shows")
    g.add_argument("--overwrite", action="store_true",
                   help="replace whatever is at the output paths (default: only a previous "
                        "mrviz output of the same kind; inputs are never replaced)")


def add_volume_args(p: argparse.ArgumentParser) -> None:
    """``--spacing`` and ``--axes``: how to read a volume file (every command
    that reads one)."""
    g = p.add_argument_group("volume files")
    g.add_argument("--spacing", type=float, nargs=3, default=None, metavar=("SX", "SY", "SZ"),
                   help="voxel size along world x, y, z (overrides the file's)")
    g.add_argument("--axes", default=None, metavar="ORDER",
                   help="raw + .json: how the sidecar lists shape, spacing and origin, zyx "
                        "(slowest axis first, the default) or xyz (fastest first), "
                        "overriding its \"order\"; .npy: the world axes of the array's axes "
                        "(default zyx: a[z, y, x]; xyz: a[x, y, z])")


def volume_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """The keywords of :func:`add_volume_args`' options, for the API calls."""
    return {"spacing": args.spacing, "axes": args.axes}


def prestart_engine(args: argparse.Namespace, modules: tuple[str, ...]) -> None:
    """On the local engine, start the worker pool's fork server now with the
    job's ``modules`` preloaded, so it loads while this process imports, opens
    its input and plans (call it before importing numpy or the job). The Dask
    engine's own LocalCluster forks its workers from the same server, with
    ``distributed`` preloaded too."""
    import os

    own_dask = args.engine == "dask" and not (args.dask_scheduler
                                              or os.environ.get("MRVIZ_DASK_SCHEDULER"))
    if args.engine == "local" or own_dask:
        from mrviz.engines.forkserver import prestart

        prestart((*modules, "distributed") if own_dask else modules)


def engine_kwargs(args: argparse.Namespace, report: str | None = None) -> dict[str, Any]:
    """The engine keywords of every :mod:`mrviz.api` call from parsed engine
    options (worker count and memory budget checked against the machine first),
    with ``report`` the path of the job report to write."""
    from mrviz.engines.settings import check_limits

    check_limits(args.engine, args.workers, args.memory, args.spark_master,
                 args.dask_scheduler)
    if args.verbose:
        import os

        os.environ["MRVIZ_VERBOSE"] = "1"
    return {
        "engine": args.engine,
        "workers": args.workers,
        "reducers": args.reducers,
        "memory": args.memory,
        "spark_master": args.spark_master,
        "dask_scheduler": args.dask_scheduler,
        "dask_shuffle": args.dask_shuffle,
        "max_attempts": args.max_attempts,
        "progress": None if not args.no_progress else False,
        "overwrite": args.overwrite,
        "report": report,
    }


def report_path(args: argparse.Namespace, output: str) -> str:
    """The one rule for where a command writes its job report: ``--report``, or
    beside ``output``, its whole name + ``.report.json`` (``out.png`` ->
    ``out.png.report.json``, ``surfaces`` -> ``surfaces.report.json``), so two
    outputs that differ only in their extension never share a report."""
    from mrviz.viewer.page import report_of

    return args.report or report_of(output)


def require_file(path: str) -> str:
    """Raise :class:`InputError` unless ``path`` is a readable file."""
    import os

    if not os.path.exists(path):
        raise InputError(f"{path}: no such file")
    if not os.path.isfile(path):
        raise InputError(f"{path}: not a file")
    if not os.access(path, os.R_OK):
        raise InputError(f"{path}: not readable")
    return path


def parse_image_size(text: str) -> tuple[int, int]:
    """``WxH`` (or a single ``N`` for a square) -> (w, h)."""
    m = re.fullmatch(r"\s*(\d+)\s*(?:[xX*]\s*(\d+))?\s*", text)
    if not m:
        raise argparse.ArgumentTypeError(f"not an image size: {text!r} (use e.g. 1024x768)")
    w = int(m.group(1))
    h = int(m.group(2)) if m.group(2) else w
    if w < 1 or h < 1:
        raise argparse.ArgumentTypeError(f"image size must be positive: {text!r}")
    return w, h


def up_axis(text: str) -> str:
    """``--up``: ``x``, ``y``, ``z``, optionally signed (``-z``, ``+y``)."""
    s = text.strip().lower()
    if s.lstrip("+-") not in ("x", "y", "z") or len(s) > 2:
        raise argparse.ArgumentTypeError(f"must be x, y or z, optionally signed (--up=-z), got "
                                         f"{text!r}")
    return s.lstrip("+")


CAMERA_OPTIONS = ("size", "supersample", "azimuth", "elevation", "zoom", "ortho", "fov", "up",
                  "background", "tile")


def add_camera_args(p: argparse.ArgumentParser, size: tuple[int, int] = (1024, 768),
                    background: str | None = None) -> argparse._ArgumentGroup:
    """The image and camera options of every command that renders; returns the
    group so a command can add its own options to it."""
    g = p.add_argument_group("image and camera")
    g.add_argument("--size", type=parse_image_size, default=size,
                   help=f"image size WxH in pixels (default {size[0]}x{size[1]})")
    g.add_argument("--supersample", type=positive_int, default=1, metavar="K",
                   help="render KxK samples per pixel and average them (default 1)")
    g.add_argument("--azimuth", type=float, default=None,
                   help="degrees around the up axis (default 35: a three-quarter view; 0 "
                        "looks at the front)")
    g.add_argument("--elevation", type=float, default=None,
                   help="degrees above the horizon (default 25)")
    g.add_argument("--zoom", type=float, default=1.0, help="magnification (default 1)")
    g.add_argument("--ortho", action="store_true", help="orthographic projection")
    g.add_argument("--fov", type=float, default=30.0,
                   help="vertical field of view in degrees, perspective (default 30)")
    g.add_argument("--up", type=up_axis, default=None, metavar="AXIS",
                   help="world axis that points up in the image: x, y or z, or signed as "
                        "--up=-z (default: what the file says, else guessed from the data: "
                        "printed, and in the report)")
    g.add_argument("--background", default=background,
                   help="background colour R,G,B, #rrggbb, white, black or transparent "
                        f"(default {background or 'transparent'})")
    g.add_argument("--tile", type=int, default=None,
                   help="tile size in pixels (default: chosen from the image size)")
    return g


def camera_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """The keywords of :func:`add_camera_args`' options, for the API calls."""
    return {k: getattr(args, k) for k in CAMERA_OPTIONS}


SURFACE_OPTIONS = ("effect", "opacity", "kbuffer", "colormap", "shading")


def add_surface_args(g: argparse._ArgumentGroup) -> None:
    """The surface-shading options (``render``, ``demo``-like, ``isosurface --render``)."""
    g.add_argument("--effect", choices=["opaque", "glass", "colormap-glass"], default=None,
                   help="opaque (the default; isosurface --render with several isovalues: "
                        "the innermost surface opaque, the others glass, lighter outwards), "
                        "glass (every surface --opacity), colormap-glass")
    g.add_argument("--opacity", type=float, default=0.3,
                   help="opacity of each surface layer for the glass effects (default 0.3)")
    g.add_argument("--kbuffer", type=int, default=None, metavar="K",
                   help="glass: blend only the K nearest layers (also cuts the shuffle)")
    g.add_argument("--colormap", default=None,
                   help="colour by the per-vertex scalar, or by depth, through this colormap "
                        "(viridis, magma, coolwarm, hot, gray)")
    g.add_argument("--shading", choices=["auto", "smooth", "flat"], default="auto",
                   help="auto (default): smooth, but sharp at creases of more than 30 degrees "
                        "(flat walls stay flat), or the file's own normals; smooth: averaged "
                        "at every vertex; flat: every triangle its own normal (a soup is "
                        "always flat)")


def surface_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """The keywords of :func:`add_surface_args`' options that were given or
    have a default (the API's defaults stand for the others)."""
    return {k: getattr(args, k) for k in SURFACE_OPTIONS if getattr(args, k) is not None}


def render_line(result: Any, output: str) -> str:
    """The one-line summary of a surface render."""
    c = result.counters
    return (f"wrote {output}: {int(c.get('triangles', 0)):,} triangles, "
            f"{int(c.get('fragments_generated', 0)):,} fragments generated, "
            f"{int(c.get('fragments_shuffled', 0)):,} shuffled, "
            f"{result.report.get('wall', 0):.2f} s")


def add_views_args(p: argparse.ArgumentParser, dzi_help: str | None = None) -> None:
    """The many-view options of every image command (:mod:`mrviz.jobs.views`):
    one job renders every view, its input read once."""
    g = p.add_argument_group("many views (output OUT.cdb, a Cinema database, or OUT.mp4)")
    g.add_argument("--orbit", type=int, default=None, metavar="N",
                   help="N views evenly spaced over 360 degrees around the up axis (from "
                        "--azimuth, default 0)")
    g.add_argument("--elevations", default=None, metavar="E1,E2,...",
                   help="the orbit at each of these elevations (default: --elevation)")
    g.add_argument("--views", default=None, metavar="FILE",
                   help="a CSV file of phi,theta[,zoom] rows (degrees), one view a row")
    g.add_argument("--fps", type=float, default=24.0,
                   help="frames a second of an .mp4 (default 24)")
    g.add_argument("--dzi", action="store_true",
                   help=dzi_help or "with OUT.cdb: each view as a Deep Zoom pyramid "
                                    "(--tile-format)")


def views_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """The keywords of :func:`add_views_args`' options, for the API calls."""
    return {"orbit": args.orbit, "elevations": args.elevations, "views": args.views,
            "fps": args.fps, "dzi": args.dzi}
