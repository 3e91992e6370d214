"""The Python API: every job's public call, above the jobs and the engines.

Each call builds its job with the job module's own functions (``mrviz.jobs``:
validation, planning, the steps; they never import an engine), runs it with
:func:`mrviz.run`, adds its section to the report and returns the
:class:`~mrviz.engines.report.JobResult`. Every call takes the same engine
keywords, keyword-only, in this order:

``engine``
    ``"inline"`` (one process), ``"local"`` (process pool, the default),
    ``"spark"`` or ``"dask"``.
``workers``, ``reducers``, ``memory``, ``split_bytes``, ``spark_master``, ...
    ... ``dask_scheduler``, ``dask_shuffle``, ``client`` (an existing
    ``distributed.Client``), ``max_attempts``, ``progress``, ``tmp_dir``: as
    for :func:`mrviz.run`.
``report``
    Write the JSON job report to this path (checked before the job runs, like
    every output).
``overwrite``
    Replace whatever is at the output paths (by default only a previous mrviz
    output of the same kind; inputs are never replaced).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterable
from contextlib import nullcontext
from typing import Any

from mrviz.engines import run
from mrviz.engines.report import JobResult, write_report
from mrviz.errors import InputError
from mrviz.io.atomic import check_outputs, image_outputs, input_files
from mrviz.job import Job

__all__ = ["JobResult", "baseline", "isosurface", "render", "render_isosurface", "reorder",
           "run", "simplify", "volume_render"]


#: The many-view options of the image calls (:mod:`mrviz.jobs.views`).
VIEW_OPTIONS = ("orbit", "elevations", "views", "fps", "dzi")


def _run(job: Job, engine: str, workers: int | None, reducers: int | None,
         memory: int | None, split_bytes: int | None, spark_master: str | None,
         dask_scheduler: str | None, dask_shuffle: str, client: Any, max_attempts: int,
         progress: bool | None, tmp_dir: str | None) -> JobResult:
    return run(job, engine, workers=workers, reducers=reducers, memory=memory,
               split_bytes=split_bytes, spark_master=spark_master,
               dask_scheduler=dask_scheduler, dask_shuffle=dask_shuffle, client=client,
               max_attempts=max_attempts, progress=progress, tmp_dir=tmp_dir)


def _check_report(report: str | None, inputs: Any, outputs: Iterable[Any],
                  overwrite: bool) -> None:
    """Before the job: ``report`` can be written and is none of the inputs or outputs."""
    if report:
        others = [o[0] if isinstance(o, tuple) else o for o in outputs]
        check_outputs([(str(report), "report")], inputs, overwrite, others=others)


def _finish(result: JobResult, report: str | None) -> JobResult:
    """After the job: write its report where asked (it names the output, so
    that a viewer can tell which output a report belongs to)."""
    if result.output is not None:
        result.report.setdefault("output", os.path.basename(os.path.normpath(result.output)))
    if report:
        write_report(result.report, str(report))
    return result


def _input_name(input: Any) -> str | None:
    return str(input) if isinstance(input, (str, os.PathLike)) else None


def _expect(input: Any, kinds: tuple[str, ...], command: str) -> str:
    """The kind of a path input (recognised by its content, its name agreeing;
    :func:`mrviz.io.sniff.expect`), ``""`` for other inputs."""
    if not isinstance(input, (str, os.PathLike)):
        return ""
    from mrviz.io.sniff import expect

    return expect(os.fspath(input), kinds, command).kind


def render(
    input: Any,
    output: str,
    size: tuple[int, int] = (1024, 768),
    supersample: int = 1,
    effect: str = "opaque",
    opacity: float = 0.3,
    colormap: str | None = None,
    azimuth: float | None = None,
    elevation: float | None = None,
    zoom: float = 1.0,
    ortho: bool = False,
    *,
    engine: str = "local",
    workers: int | None = None,
    reducers: int | None = None,
    memory: int | None = None,
    split_bytes: int | None = None,
    spark_master: str | None = None,
    dask_scheduler: str | None = None,
    dask_shuffle: str = "file",
    client: Any = None,
    max_attempts: int = 4,
    progress: bool | None = False,
    tmp_dir: str | None = None,
    report: str | None = None,
    overwrite: bool = False,
    **options: Any,
) -> JobResult:
    """Render a triangle mesh to a PNG or a DZI pyramid as a MapReduce job.

    Parameters
    ----------
    input : str, Mesh, numpy.ndarray, Source, or a list of them
        A triangle soup (``.soup`` or any name with a soup sidecar), a mesh file
        (``.ply``, ``.obj``, ``.stl``), a :class:`mrviz.io.meshes.Mesh`, a
        triangle array ``(n, 3, 3)``, or a Source whose splits have a
        ``triangles(ctx, chunk)`` method (give ``bounds=`` or ``camera=``).
        A list (or a directory among them) is a series of time steps: one
        image per input and view, in the order given, each framed as its own
        single render (``bounds=`` frames them all alike); needs a ``.cdb``
        or ``.mp4`` output.
    output : str
        ``OUT.png``, or ``OUT.dzi`` for a Deep Zoom pyramid (``OUT_files/``);
        ``OUT.cdb`` (a Cinema database) or ``OUT.mp4`` (a movie) for many
        views (``orbit``, ``elevations``, ``views``, ``fps``, ``dzi`` in
        ``options``: :mod:`mrviz.jobs.views`).
    size : (int, int)
        Image width and height in pixels.
    supersample : int
        Render ``k x k`` samples per pixel and average them.
    effect : {"opaque", "glass", "colormap-glass"}
    opacity : float
        Opacity of each surface layer (glass effects).
    colormap : str, optional
        Colour by the per-vertex scalar (or, without one, by depth) through
        this colormap (default ``viridis`` for ``colormap-glass``).
    azimuth, elevation : float, optional
        Degrees around the up axis and above the horizon (0, 0: looking at the
        front; default 35, 25: a three-quarter view, see
        :meth:`mrviz.camera.Camera.around`).
    zoom : float
        Magnification of the default framing (the projected bounds fill the image).
    ortho : bool
        Orthographic projection.
    engine, workers, reducers, memory, split_bytes, spark_master, dask_scheduler, \
    dask_shuffle, client, max_attempts, progress, tmp_dir, report, overwrite
        The engine keywords (:mod:`mrviz.api`).
    **options
        ``fov``, ``up`` (world up axis, ``"y"``, ``"z"``, ``"x"``, or signed
        ``"-z"``; default: guessed from the data, :func:`mrviz.camera.infer_up`),
        ``front`` (the world axis towards the viewer at azimuth 0),
        ``shading`` (``"auto"``, the default: smooth with sharp creases, or the
        file's normals; ``"smooth"``; ``"flat"``), ``camera``
        (a :class:`mrviz.camera.Camera`), ``bounds``,
        ``color`` (base RGB), ``ambient``, ``background`` (RGB, ``#rrggbb`` or
        None for transparent), ``kbuffer`` (glass: blend the k nearest layers,
        which also bounds the shuffle), ``tile`` (tile size in pixels),
        ``window_samples``, ``shuffle`` (``"auto"``, the
        default; ``"tiles"``: one sparse tile block per tile and map task;
        ``"triangles"``: sort-first, the reducers rasterise; ``"fragments"``:
        the paper's record per covered sample), ``tile_format`` (DZI tiles
        ``"png"``, the default, or ``"jpeg"``, drawn over the background,
        black unless given), ``cull`` (``"none"``; ``"back"`` skips triangles
        wound clockwise on screen, as closed opaque meshes allow; ``"front"``).

    Returns
    -------
    JobResult
        ``counters`` include ``fragments_generated``, ``fragments_shuffled``,
        ``triangles`` and ``triangles_skipped`` (non-finite coordinates);
        ``report["render"]`` the plan and the shuffle unit chosen.
    """
    from mrviz.jobs.render import build_render_job, render_summary

    views = {k: options.pop(k) for k in VIEW_OPTIONS if k in options}
    steps = None
    if isinstance(input, (list, tuple)):  # time steps
        from mrviz.jobs.views import time_steps

        steps = time_steps(input)
        if not steps:
            raise InputError("render: no inputs")
        if len(steps) == 1:
            input, steps = steps[0], None
        elif not str(output).lower().endswith((".cdb", ".mp4")):
            raise InputError(f"{output}: several inputs (time steps) need an output ending "
                             "in .cdb (a Cinema database) or .mp4 (a movie)")
    for inp in steps or [input]:
        _expect(inp, ("mesh", "soup"), "render")
    if steps is not None or str(output).lower().endswith((".cdb", ".mp4")) or any(
            views.get(k) is not None for k in ("orbit", "elevations", "views")):
        from mrviz.jobs.views import build_views_job, view_list, views_summary

        vl = view_list(views.get("orbit"), views.get("elevations"), views.get("views"),
                       azimuth, elevation, zoom)
        files = input_files(*(steps or [input]), views.get("views"))
        _check_report(report, files, [(str(output), "views")], overwrite)
        job, vplan, vps = build_views_job(
            steps if steps is not None else input, output, vl, size=size,
            supersample=supersample, effect=effect, opacity=opacity, colormap=colormap,
            ortho=ortho, zoom=zoom, dzi=bool(views.get("dzi")),
            fps=float(views.get("fps") or 24.0), workers=workers, reducers=reducers,
            memory=memory, split_bytes=split_bytes, overwrite=overwrite, inputs=files,
            **options)
        result = _run(job, engine, workers, reducers, memory, split_bytes, spark_master,
                      dask_scheduler, dask_shuffle, client, max_attempts, progress, tmp_dir)
        result.report["render"] = render_summary(job, vplan.plans[0]) | {"view": vps[0].view}
        result.report["views"] = views_summary(job, vplan, vps, result)
        if steps is not None:
            result.report.setdefault("inputs", [str(s) for s in steps])
        elif _input_name(input):
            result.report.setdefault("input", _input_name(input))
        return _finish(result, report)
    _check_report(report, input_files(input), image_outputs(output), overwrite)
    job, plan = build_render_job(
        input, output, size, supersample, effect, opacity, colormap, azimuth, elevation,
        zoom, ortho, workers=workers, reducers=reducers, memory=memory,
        split_bytes=split_bytes, overwrite=overwrite, **options)
    result = _run(job, engine, workers, reducers, memory, split_bytes, spark_master,
                  dask_scheduler, dask_shuffle, client, max_attempts, progress, tmp_dir)
    result.report["render"] = render_summary(job, plan)
    if _input_name(input):
        result.report.setdefault("input", _input_name(input))  # shown by the viewer
    return _finish(result, report)


def volume_render(
    input: Any,
    output: str,
    scalar: str | None = None,
    tf: Any = "auto",
    method: str | None = None,
    size: tuple[int, int] = (512, 512),
    supersample: int = 1,
    azimuth: float | None = None,
    elevation: float | None = None,
    zoom: float = 1.0,
    ortho: bool = False,
    *,
    engine: str = "local",
    workers: int | None = None,
    reducers: int | None = None,
    memory: int | None = None,
    split_bytes: int | None = None,
    spark_master: str | None = None,
    dask_scheduler: str | None = None,
    dask_shuffle: str = "file",
    client: Any = None,
    max_attempts: int = 4,
    progress: bool | None = False,
    tmp_dir: str | None = None,
    report: str | None = None,
    overwrite: bool = False,
    **options: Any,
) -> JobResult:
    """Volume-render a tetrahedral mesh or a structured volume to PNG or DZI.

    Parameters
    ----------
    input : str, TetMesh, Volume or numpy.ndarray
        A ``.vtu``/``.vtk``/``.msh`` volume mesh (hexahedra, wedges and
        pyramids are split into tetrahedra), a ``.tets`` mesh (``mrviz convert``),
        a :class:`mrviz.io.tetmesh.TetMesh`, a volume file (``.nii``,
        ``.nii.gz``, ``.npy``, raw + ``.json``), a
        :class:`mrviz.io.volume.Volume`, or a 3-D array ``a[z, y, x]``.
    output : str
        ``OUT.png`` or ``OUT.dzi``; ``OUT.cdb`` (a Cinema database) or
        ``OUT.mp4`` (a movie) for many views (``orbit``, ``elevations``,
        ``views``, ``fps``, ``dzi`` in ``options``, as for :func:`render`)
        or several transfer functions: one image per transfer function and
        view, each the single render of that pair, the input read once
        (:mod:`mrviz.jobs.volume_views`).
    scalar : str, optional
        Point scalar of a mesh (may be omitted when it has just one).
    tf : str, TransferFunction, or a list of them
        A preset (:data:`mrviz.kernels.tf_presets.PRESETS`; the default
        ``"auto"`` is chosen from the data's histogram) or a JSON file
        (format in :mod:`mrviz.kernels.transfer`). Several (a list, or
        ``"A,B,..."``) sweep the transfer function: a ``tf`` column in the
        database.
    method : {"faces", "cells", "bricks", "rays"}, optional
        ``faces``: cell faces as fragments, sorted per pixel in the reduce (the
        paper's method; voxels as faces for grids); ``cells`` (``.tets``): each
        map task integrates its k-d leaves into partial images composited in
        the reduce; ``bricks`` (grids, sort-last): each map task ray-casts its
        bricks into partial images; ``rays`` (grids, sort-first): each map task
        casts the rays of its image tiles through the whole volume. Default:
        ``faces`` for meshes, ``cells`` for ``.tets``; for grids ``rays``
        unless the volume is larger than
        :data:`mrviz.jobs.volume_render.RAYS_MAX_BUDGETS` task budgets, then
        ``bricks`` (the report says which and why).
    size, supersample, azimuth, elevation, zoom, ortho
        As for :func:`render`.
    engine, workers, reducers, memory, split_bytes, spark_master, dask_scheduler, \
    dask_shuffle, client, max_attempts, progress, tmp_dir, report, overwrite
        The engine keywords (:mod:`mrviz.api`).
    **options
        ``fov``, ``up``, ``camera``, ``background``, ``tile`` (as for
        :func:`render`); ``step`` (sampling step in world units,
        default half the smallest spacing); ``brick`` (brick side in voxels,
        default 32); ``exact`` (grids: integrate every ray segment exactly
        instead of the pre-integrated table; the oracle); ``faces_per_split``,
        ``layers_per_split`` (map task sizes); ``spacing``, ``origin`` (of a
        volume array or file), ``axes`` (of a volume file, as for
        :func:`isosurface`).

    Returns
    -------
    JobResult
        Counters include ``faces``, ``fragments_generated``,
        ``fragments_shuffled`` (faces) or ``bricks``, ``rays``, ``partials``
        (bricks); ``report["volume_render"]`` the method and why.
    """
    from mrviz.jobs.volume_render import build_volume_job, volume_summary

    kind = _expect(input, ("tetmesh", "tets", "volume"), "volume-render")
    if kind == "volume" and scalar is not None:
        raise InputError(f"--scalar: {input} is a volume, one value per voxel; --scalar picks "
                         "a point scalar of a volume mesh (.vtu, .vtk, .msh)")
    if kind in ("tetmesh", "tets") and any(options.get(k) is not None
                                           for k in ("spacing", "axes")):
        raise InputError(f"--spacing, --axes: {input} is a volume mesh, whose points carry "
                         "their own positions; these options are for volumes")
    views = {k: options.pop(k) for k in VIEW_OPTIONS if k in options}
    from mrviz.jobs.volume_views import tf_list

    tfs = tf_list(tf)
    vplan = images = None
    if len(tfs) > 1 or str(output).lower().endswith((".cdb", ".mp4")) or any(
            views.get(k) is not None for k in ("orbit", "elevations", "views")):
        from mrviz.jobs.views import view_list
        from mrviz.jobs.volume_views import build_volume_views_job

        if not str(output).lower().endswith((".cdb", ".mp4")) and len(tfs) > 1:
            raise InputError(f"{output}: several transfer functions make several images; "
                             "write -o OUT.cdb (a Cinema database) or OUT.mp4 (a movie)")
        vl = view_list(views.get("orbit"), views.get("elevations"), views.get("views"),
                       azimuth, elevation, zoom)
        files = input_files(input, *tfs, views.get("views"))
        _check_report(report, files, [(str(output), "views")], overwrite)
        job, vplan, images, _ = build_volume_views_job(
            input, output, vl, scalar=scalar, tf=tfs, method=method, size=size,
            supersample=supersample, zoom=zoom, ortho=ortho, dzi=bool(views.get("dzi")),
            fps=float(views.get("fps") or 24.0), overwrite=overwrite, inputs=files,
            workers=workers, reducers=reducers, memory=memory, tmp_dir=tmp_dir, **options)
        plan = images[0].plan
    else:
        inputs = input_files(input, tf)
        _check_report(report, inputs, image_outputs(output), overwrite)
        job, plan = build_volume_job(input, output, scalar, tf, method, size, supersample,
                                     azimuth, elevation, zoom, ortho, workers=workers,
                                     reducers=reducers, memory=memory, overwrite=overwrite,
                                     tmp_dir=tmp_dir, **options)
    try:
        result = _run(job, engine, workers, reducers, memory, split_bytes, spark_master,
                      dask_scheduler, dask_shuffle, client, max_attempts, progress, tmp_dir)
    finally:
        if getattr(job, "temporary", None):  # a mesh's leaves written for this job
            shutil.rmtree(job.temporary, ignore_errors=True)
    result.report["volume_render"] = volume_summary(job, plan, result.counters)
    if images is not None:
        from mrviz.jobs.views import views_summary

        if len(tfs) > 1:
            result.report["volume_render"]["tfs"] = job.tfs  # type: ignore[attr-defined]
        result.report["views"] = views_summary(job, vplan, images, result, groups=1)
    if _input_name(input):
        result.report.setdefault("input", _input_name(input))
    return _finish(result, report)


def isosurface(
    volume: Any,
    levels: Any = None,
    output: str | None = None,
    ply: bool = True,
    normals: bool = False,
    *,
    count: int | None = None,
    slabs: int | None = None,
    spacing: tuple[float, float, float] | None = None,
    origin: tuple[float, float, float] | None = None,
    axes: str | None = None,
    soup: bool = False,
    engine: str = "local",
    workers: int | None = None,
    reducers: int | None = None,
    memory: int | None = None,
    split_bytes: int | None = None,
    spark_master: str | None = None,
    dask_scheduler: str | None = None,
    dask_shuffle: str = "file",
    client: Any = None,
    max_attempts: int = 4,
    progress: bool | None = False,
    tmp_dir: str | None = None,
    report: str | None = None,
    overwrite: bool = False,
) -> JobResult:
    """Extract isosurfaces of a volume as a MapReduce job.

    Parameters
    ----------
    volume : str or Volume
        ``.nii``/``.nii.gz``, ``.npy``, or raw data with a ``.json`` sidecar
        (see :mod:`mrviz.io.volume`).
    levels : float or sequence of float
        The isovalues (``40`` is the isovalue 40). An isovalue outside the data
        range (or any, on a constant volume) gives a warning
        (:class:`mrviz.jobs.isosurface.IsosurfaceWarning`) and an empty surface.
    output : str
        Output directory: ``iso_NNN.ply`` per isovalue in the order given (and
        ``iso_NNN.soup`` + ``.json`` sidecar with ``soup``), ``isosurface.json``.
    ply : bool
        Write each surface as an indexed binary PLY, welded at grid edges
        (default; ``ply=False, soup=True`` writes the soups only).
    normals : bool
        Per-vertex normals from the volume gradient in the PLY (pointing to
        lower values).
    count : int, optional
        Instead of ``levels``: this many isovalues evenly spaced strictly
        inside the data range.
    slabs : int, optional
        Number of slabs (default: from the memory budget and the workers);
        never changes the result.
    spacing, origin : (float, float, float), optional
        Override the volume's (world ``x, y, z``).
    axes : str, optional
        How a raw sidecar lists shape and spacing (``"zyx"``, ``"xyz"``), or
        the world names of a ``.npy`` array's axes (see
        :func:`mrviz.io.volume.open_volume`).
    soup : bool
        Also write the triangle soups (default False).
    engine, workers, reducers, memory, split_bytes, spark_master, dask_scheduler, \
    dask_shuffle, client, max_attempts, progress, tmp_dir, report, overwrite
        The engine keywords (:mod:`mrviz.api`); this job is map-only, so
        ``reducers`` and ``split_bytes`` change nothing.

    Returns
    -------
    JobResult
        ``report["isosurface"]`` holds the summary written to ``isosurface.json``;
        ``counters["triangles"]`` the total.
    """
    from mrviz.jobs.isosurface import isosurface_summary, prepare_isosurface

    _expect(volume, ("volume",), "isosurface")
    outputs = [] if output is None else [str(output)]
    _check_report(report, input_files(volume), outputs, overwrite)
    job, vol, rng = prepare_isosurface(
        volume, levels, output, count=count, ply=ply, normals=normals, soup=soup,
        slabs=slabs, spacing=spacing, origin=origin, axes=axes, overwrite=overwrite)
    result = _run(job, engine, workers, reducers, memory, split_bytes, spark_master,
                  dask_scheduler, dask_shuffle, client, max_attempts, progress, tmp_dir)
    result.report["isosurface"] = isosurface_summary(str(output), vol, rng, stacklevel=4)
    return _finish(result, report)


def render_isosurface(
    volume: Any,
    levels: Any = None,
    image: str | None = None,
    normals: bool = True,
    *,
    count: int | None = None,
    slabs: int | None = None,
    spacing: tuple[float, float, float] | None = None,
    origin: tuple[float, float, float] | None = None,
    axes: str | None = None,
    glass_outer: bool | str = False,
    engine: str = "local",
    workers: int | None = None,
    reducers: int | None = None,
    memory: int | None = None,
    split_bytes: int | None = None,
    spark_master: str | None = None,
    dask_scheduler: str | None = None,
    dask_shuffle: str = "file",
    client: Any = None,
    max_attempts: int = 4,
    progress: bool | None = False,
    tmp_dir: str | None = None,
    report: str | None = None,
    overwrite: bool = False,
    **view: Any,
) -> JobResult:
    """Render isosurfaces straight from the volume, without writing them.

    One job: map = marching cubes + rasterise, combine and reduce = the render
    job's z-buffer or glass blending.

    Parameters
    ----------
    volume, levels, count, slabs, spacing, origin, axes
        As for :func:`isosurface`.
    image : str
        ``OUT.png`` or ``OUT.dzi``; ``OUT.cdb`` or ``OUT.mp4`` for one image
        per isovalue and view (``orbit``, ``elevations``, ``views``, ``fps``,
        ``dzi``: see :func:`render`), the volume read once; with
        ``glass_outer`` one image a view holding every surface.
    normals : bool
        Shade with the volume-gradient normals (default) instead of flat faces.
    glass_outer : bool or {"auto", "high", "low"}
        Every surface but the innermost is glass (opacity ``opacity``), the
        innermost opaque; implies ``effect="glass"`` unless
        ``"colormap-glass"`` is given. The innermost is the highest or lowest
        isovalue (``True`` = ``"auto"``, see
        :func:`mrviz.jobs.isosurface_render.innermost_level`).
    engine, workers, reducers, memory, split_bytes, spark_master, dask_scheduler, \
    dask_shuffle, client, max_attempts, progress, tmp_dir, report, overwrite
        The engine keywords (:mod:`mrviz.api`).
    **view
        Options of :func:`render` (``size``, ``effect``, ``opacity``,
        ``colormap``, ``azimuth``, ``elevation``, ``zoom``, ...). Several
        isovalues in one image, with no ``effect`` given, are nested shells
        (``glass_outer="auto"``): the innermost opaque and warm, the others
        lighter and more see-through outwards; ``colormap`` colours each
        surface by its isovalue instead.

    Returns
    -------
    JobResult
        ``report["isosurface"]``: the isovalues, the volume and the image.
    """
    from mrviz.jobs.isosurface_render import build_isosurface_render_job, rendered_levels
    from mrviz.jobs.render import render_summary

    _expect(volume, ("volume",), "isosurface")
    views = {k: view.pop(k) for k in VIEW_OPTIONS if k in view}
    if image is not None and (str(image).lower().endswith((".cdb", ".mp4")) or any(
            views.get(k) is not None for k in ("orbit", "elevations", "views"))):
        from mrviz.jobs.isosurface_render import build_isosurface_views_job
        from mrviz.jobs.views import view_list, views_summary

        vl = view_list(views.get("orbit"), views.get("elevations"), views.get("views"),
                       view.get("azimuth"), view.get("elevation"), view.get("zoom", 1.0))
        files = input_files(volume, views.get("views"))
        _check_report(report, files, [(str(image), "views")], overwrite)
        job, vplan, vps, summary = build_isosurface_views_job(
            volume, levels, image, vl, normals, count=count, slabs=slabs, spacing=spacing,
            origin=origin, axes=axes, glass_outer=glass_outer, dzi=bool(views.get("dzi")),
            fps=float(views.get("fps") or 24.0), overwrite=overwrite, workers=workers,
            reducers=reducers, memory=memory, split_bytes=split_bytes, **view)
        result = _run(job, engine, workers, reducers, memory, split_bytes, spark_master,
                      dask_scheduler, dask_shuffle, client, max_attempts, progress, tmp_dir)
        result.report["render"] = render_summary(job, vplan.plans[0]) | {"view": vps[0].view}
        result.report["views"] = views_summary(job, vplan, vps, result)
        result.report["isosurface"] = rendered_levels(summary, result.counters, job.volume,
                                                      stacklevel=3)
        return _finish(result, report)
    outputs = [] if image is None else image_outputs(image)
    _check_report(report, input_files(volume), outputs, overwrite)
    job, plan, summary = build_isosurface_render_job(
        volume, levels, image, normals, count=count, slabs=slabs, spacing=spacing,
        origin=origin, axes=axes, glass_outer=glass_outer, workers=workers, reducers=reducers,
        memory=memory, split_bytes=split_bytes, overwrite=overwrite, **view)
    result = _run(job, engine, workers, reducers, memory, split_bytes, spark_master,
                  dask_scheduler, dask_shuffle, client, max_attempts, progress, tmp_dir)
    result.report["render"] = render_summary(job, plan)
    result.report["isosurface"] = rendered_levels(summary, result.counters, job.volume,
                                                  stacklevel=3)
    return _finish(result, report)


def simplify(
    input: str,
    output: str,
    grid: int | Iterable[int] | None = None,
    cell: float | None = None,
    soup: str | bool | None = None,
    *,
    engine: str = "local",
    workers: int | None = None,
    reducers: int | None = None,
    memory: int | None = None,
    split_bytes: int | None = None,
    spark_master: str | None = None,
    dask_scheduler: str | None = None,
    dask_shuffle: str = "file",
    client: Any = None,
    max_attempts: int = 4,
    progress: bool | None = False,
    tmp_dir: str | None = None,
    report: str | None = None,
    overwrite: bool = False,
) -> JobResult:
    """Simplify a mesh by quadric vertex clustering on a regular grid (OoCSx).

    Parameters
    ----------
    input : str
        A triangle soup (:mod:`mrviz.io.soup`) or a ``.ply``, ``.obj`` or
        ``.stl`` mesh (converted to a temporary soup in ``tmp_dir`` first).
    output : str
        ``.ply``: indexed binary PLY; anything else: a triangle soup and sidecar.
    grid : int or sequence of 3 int, optional
        Cells per axis over the bounds (default 64 when ``cell`` is not given).
    cell : float, optional
        Cubic cell size instead of ``grid``, cells aligned to multiples of it.
    soup : str or bool, optional
        Also write the simplified mesh as a triangle soup here (``True``: next
        to ``output``, with the extension ``.soup``).
    engine, workers, reducers, memory, split_bytes, spark_master, dask_scheduler, \
    dask_shuffle, client, max_attempts, progress, tmp_dir, report, overwrite
        The engine keywords (:mod:`mrviz.api`).

    Returns
    -------
    JobResult
        ``counters`` include ``triangles_in``, ``triangles_nonfinite``,
        ``cells_occupied``, ``output_vertices``, ``output_triangles``;
        ``report["simplify"]`` holds the grid.

    Raises
    ------
    InputError
        Missing or malformed input, no triangles, bad grid or cell size.
    """
    from mrviz.jobs.simplify import build_simplify_job, simplify_outputs, simplify_summary

    _expect(input, ("mesh", "soup"), "simplify")
    if grid is None and cell is None:
        grid = 64
    if soup is True:
        soup = os.path.splitext(output)[0] + ".soup"
    outs = simplify_outputs(output, soup or None)
    check_outputs(outs, input_files(input), overwrite)
    _check_report(report, input_files(input), outs, overwrite)
    work = tempfile.mkdtemp(prefix="mrviz-simplify-", dir=tmp_dir)
    try:
        job, g, info = build_simplify_job(input, output, grid, cell, soup or None,
                                          split_bytes, work)
        job.output_kind, job.overwrite = outs[0][1], overwrite
        result = _run(job, engine, workers, reducers, memory, split_bytes, spark_master,
                      dask_scheduler, dask_shuffle, client, max_attempts, progress, tmp_dir)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    result.report["simplify"] = simplify_summary(input, g, info, result.counters)
    return _finish(result, report)


def reorder(
    input: str,
    output: str,
    order: str = "morton",
    scalar: bool | None = None,
    *,
    engine: str = "local",
    workers: int | None = None,
    reducers: int | None = None,
    memory: int | None = None,
    split_bytes: int | None = None,
    spark_master: str | None = None,
    dask_scheduler: str | None = None,
    dask_shuffle: str = "file",
    client: Any = None,
    max_attempts: int = 4,
    progress: bool | None = False,
    tmp_dir: str | None = None,
    report: str | None = None,
    overwrite: bool = False,
) -> JobResult:
    """Write a triangle soup (or a mesh file, converted first) to ``output``
    as a soup sorted along a space-filling curve of the triangle centroids.

    Parameters
    ----------
    input : str
        A soup, or a ``.ply`` / ``.obj`` / ``.stl`` mesh.
    output : str
        The sorted soup (sidecar ``output + ".json"``, with ``"order"``).
    order : {"morton"}
    scalar : bool, optional
        For a mesh input: keep (True) or drop (False) its per-vertex scalar.
    engine, workers, reducers, memory, split_bytes, spark_master, dask_scheduler, \
    dask_shuffle, client, max_attempts, progress, tmp_dir, report, overwrite
        The engine keywords (:mod:`mrviz.api`).

    Returns
    -------
    JobResult
        ``report["reorder"]``: the input and the order.
    """
    from mrviz.io.soup import sidecar_path
    from mrviz.jobs.reorder import build_reorder_job

    _expect(input, ("mesh", "soup"), "convert --order")
    outs = [(output, "soup"), (sidecar_path(output), "soup-sidecar")]
    check_outputs(outs, input_files(input), overwrite)
    _check_report(report, input_files(input), outs, overwrite)
    work = tempfile.mkdtemp(prefix="mrviz-reorder-", dir=tmp_dir)
    try:
        job = build_reorder_job(input, output, order, scalar, work)
        job.output_kind, job.overwrite = "soup", overwrite
        result = _run(job, engine, workers, reducers, memory, split_bytes, spark_master,
                      dask_scheduler, dask_shuffle, client, max_attempts, progress, tmp_dir)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    result.report["reorder"] = {"input": str(input), "order": order}
    return _finish(result, report)


def baseline(
    input: str | None = None,
    output: str = "baseline-out",
    size: int | None = None,
    seed: int = 0,
    verify_output: bool = True,
    *,
    engine: str = "local",
    workers: int | None = None,
    reducers: int | None = None,
    memory: int | None = None,
    split_bytes: int | None = None,
    spark_master: str | None = None,
    dask_scheduler: str | None = None,
    dask_shuffle: str = "file",
    client: Any = None,
    max_attempts: int = 4,
    progress: bool | None = False,
    tmp_dir: str | None = None,
    report: str | None = None,
    overwrite: bool = False,
) -> JobResult:
    """Run the paper's baseline job: sort records by key (generating ``size``
    bytes of input if no ``input`` is given).

    Parameters
    ----------
    input : str, optional
        A file of 64-byte records. If omitted, ``size`` bytes are generated in
        ``tmp_dir`` (default ``$MRVIZ_TMPDIR`` or the system's) and removed afterwards.
    output : str
        Directory of the sorted partition files.
    size : int, optional
        Bytes to generate when there is no ``input``.
    seed : int
        Seed of the generated input.
    verify_output : bool
        Check, independently of the job, that the output holds the input's
        records sorted (``report["verify"]``).
    engine, workers, reducers, memory, split_bytes, spark_master, dask_scheduler, \
    dask_shuffle, client, max_attempts, progress, tmp_dir, report, overwrite
        The engine keywords (:mod:`mrviz.api`).

    Returns
    -------
    JobResult
        ``report["figure4"]``: the paper's Figure 4 row (phase times, rates);
        ``report["verify"]``: the checks (None with ``verify_output=False``).
    """
    from mrviz.jobs.baseline import baseline_job, figure4_row, generated_input, verify

    if input is not None and not os.path.exists(str(input)):
        raise InputError(f"{input}: no such file")
    check_outputs([(output, "baseline")], input_files(input), overwrite)
    _check_report(report, input_files(input), [output], overwrite)
    with (generated_input(size, seed, tmp_dir) if input is None
          else nullcontext(str(input))) as path:
        job = baseline_job(path, output, split_bytes)
        job.overwrite = overwrite
        result = _run(job, engine, workers, reducers, memory, split_bytes, spark_master,
                      dask_scheduler, dask_shuffle, client, max_attempts, progress, tmp_dir)
        result.report["figure4"] = figure4_row(result, job.source.nbytes)
        result.report["verify"] = verify(path, output) if verify_output else None
    return _finish(result, report)
