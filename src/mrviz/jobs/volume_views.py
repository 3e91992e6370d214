"""Many views and transfer functions of one volume in one job
(``mrviz volume-render --orbit/--elevations/--views/--tf A,B``).

Every image is a (transfer function, view) pair, transfer-function-major,
planned as the single ``mrviz volume-render`` of that pair plans it
(:func:`mrviz.jobs.volume_render.plan_volume_view` on one
:class:`~mrviz.jobs.volume_render.VolumeSetup`: the input opened, the method
chosen and a grid's blocks scanned once; each transfer function resolved
once, :func:`~mrviz.jobs.volume_render.shade_volume`), so its image has the
same bytes. The job keeps the volume render step and carries the image in the
shuffle key as :mod:`mrviz.jobs.views` does (image ``i``'s keys start at
``offsets[i]``):

* **map** (:class:`~mrviz.jobs.volume_render.VolumeMap` of every image's
  plan): a task reads its split once and draws it into every image: the
  image-space task maps and scans the volume once and casts every image's
  rays from it; a sort-last task casts each layer of bricks into every image
  before reading the next; a mesh task rasterises each face chunk or k-d leaf
  for every image. Its output is one image's at a time (spilled by the
  engine as usual): memory does not grow with the number of images.
* **partition** (:class:`~mrviz.jobs.views.ViewsPartitioner`): each image's
  tile rows (PNG) or blocks (DZI), dealt round-robin.
* **reduce** (:class:`VolumeViewsReduce`): each image's tiles composited by
  its own :class:`~mrviz.jobs.volume_render.VolumeReduce` under ``views/I/``.
* **publish** (:class:`~mrviz.jobs.views.ViewsPublish`): the Cinema
  database (a ``tf`` column when several transfer functions) or the movie.
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from mrviz.errors import InputError
from mrviz.job import Batch, Job, ListSource, Step, TaskContext
from mrviz.jobs.views import (
    View,
    ViewsPartitionerFactory,
    ViewsPlan,
    ViewsPublish,
    check_views_output,
    view_dir,
    views_table,
)
from mrviz.jobs.volume_render import (
    PNG_MAX_PIXELS,
    VolumeMap,
    VolumeReduce,
    VolumeSetup,
    VolumeViewPlan,
    check_image_options,
    check_tf,
    drop_temporary,
    plan_volume_view,
    shade_volume,
    volume_setup,
)


def tf_list(tf: Any) -> list[Any]:
    """The transfer functions of a sweep: a list or tuple of them, or the
    text ``"A,B,..."`` (presets or JSON files; a name that is an existing
    file is one transfer function, commas and all)."""
    if isinstance(tf, (list, tuple)):
        items = list(tf)
    elif isinstance(tf, str) and "," in tf and not os.path.exists(tf):
        items = [t.strip() for t in tf.split(",")]
    else:
        return [tf]
    if not items or any(t == "" for t in items):
        raise InputError(f"--tf: need comma-separated presets or JSON files, e.g. bone,"
                         f"skin, got {tf!r}")
    seen: set[str] = set()
    for t in items:
        if isinstance(t, (str, os.PathLike)):
            if os.fspath(t) in seen:
                raise InputError(f"--tf: {os.fspath(t)!r} is given twice")
            seen.add(os.fspath(t))
    return items


def tf_names(tfs: Sequence[Any]) -> list[str]:
    """Each transfer function's value in the database's ``tf`` column: the
    text given (a preset, a file), else the function's name (numbered when
    two share one)."""
    names = [os.fspath(t) if isinstance(t, (str, os.PathLike))
             else str(getattr(t, "name", "") or "custom") for t in tfs]
    if len(set(names)) < len(names):
        names = [n if names.count(n) == 1 else f"{n} {i + 1}" for i, n in enumerate(names)]
    return names


class _ImageContext:
    """A reduce task's context writing under one image's directory."""

    def __init__(self, ctx: TaskContext, output_dir: str):
        self.ctx, self.output_dir = ctx, output_dir

    def __getattr__(self, name: str) -> Any:
        return getattr(self.ctx, name)


def _by_image(chunks: Iterator[Batch], vplan: ViewsPlan) -> Iterator[tuple[int, Batch]]:
    """A key-sorted stream of every image's records as ``(image, batch)``,
    the batch's keys the image's own."""
    for b in chunks:
        if len(b) == 0:
            continue
        views = vplan.view_of(b.keys)
        cuts = np.concatenate([[0], np.flatnonzero(np.diff(views)) + 1, [len(views)]])
        for s, e in zip(cuts[:-1], cuts[1:], strict=True):
            v = int(views[s])
            part = b.take(slice(int(s), int(e)))
            yield v, Batch(part.keys - vplan.offsets[v], part.values)


class VolumeViewsReduce:
    """``reduce(chunks, ctx)``: each image's tiles by its own
    :class:`~mrviz.jobs.volume_render.VolumeReduce`, under ``views/I/``."""

    def __init__(self, vplan: ViewsPlan, plans: list):
        self.vplan = vplan
        self.reduces = [VolumeReduce(p) for p in plans]

    def __call__(self, chunks: Iterator[Batch], ctx: TaskContext) -> Iterator[Batch]:
        for v, parts in itertools.groupby(_by_image(chunks, self.vplan), key=lambda t: t[0]):
            self.reduces[v]((b for _, b in parts),
                            _ImageContext(ctx, view_dir(ctx.output_dir, v)))  # type: ignore
        return iter(())


def build_volume_views_job(input: Any, output: str, views: Sequence[View], *,
                           scalar: str | None = None, tf: Any = "auto",
                           method: str | None = None, size: tuple[int, int] = (512, 512),
                           supersample: int = 1, zoom: float = 1.0, ortho: bool = False,
                           dzi: bool = False, fps: float = 24.0, overwrite: bool = False,
                           inputs: Any = None, brick: int = 32, step: float | None = None,
                           tile: int | None = None, **options: Any
                           ) -> tuple[Job, ViewsPlan, list[VolumeViewPlan], VolumeSetup]:
    """Validate and build the many-view volume render job (see
    :func:`mrviz.volume_render`): one image per transfer function of ``tf``
    (:func:`tf_list`) and view, transfer-function-major.

    Returns
    -------
    job : Job
    vplan : ViewsPlan
        Every image's render plan and key offset.
    images : list of VolumeViewPlan
        Every image's volume plan, view and estimate.
    setup : VolumeSetup
    """
    from mrviz.io.atomic import check_outputs, input_files

    if options.get("camera") is not None:
        raise InputError("camera: a given camera is one view; many views take --orbit, "
                         "--elevations or --views")
    tfs = tf_list(tf)
    w, h, ss = check_image_options(size, supersample, zoom, method, tile, brick, step)
    outputs = check_views_output(output, (w, h), fps, dzi, options)
    if not dzi and w * h > PNG_MAX_PIXELS:
        raise InputError(f"{output}: {w}x{h} is too large for one PNG a view; add --dzi")
    check_outputs(outputs, input_files(input, *tfs) if inputs is None else inputs, overwrite)
    for t in tfs:
        check_tf(t)
    setup = volume_setup(input, "dzi" if dzi else "png", w, h, ss, scalar, method,
                         ortho=ortho, brick=brick, step=step, tile=tile, **options)
    try:
        images, reports = [], []
        for t in tfs:
            vs = shade_volume(setup, t)
            reports.append(vs.report)
            images += [plan_volume_view(setup, vs, v.phi, v.theta, v.zoom) for v in views]
    except BaseException:
        drop_temporary(setup)
        raise
    plans = [im.plan for im in images]
    fragment_keys = setup.method in ("faces", "cells")
    est = sum(im.shuffle_bytes for im in images)
    nred = int(setup.reducers or max(setup.workers, math.ceil(est * 2.3 / setup.memory), 1))
    vplan = ViewsPlan.of([p.render for p in plans], nred, fragment_keys=fragment_keys)
    names = tf_names(tfs)
    table = views_table(views, ("tf", names) if len(tfs) > 1 else None)
    meta = {"size": [w, h], "kind": setup.kind,
            "title": os.path.basename(os.path.normpath(str(output))), "tf": names}
    st = Step("volume-render", VolumeMap(plans, vplan.offsets[:-1]), plans[0].value_dtype,
              ViewsPartitionerFactory(vplan), VolumeViewsReduce(vplan, plans))
    job = Job("volume-render", ListSource(setup.splits), [st], output=str(output),
              publish=ViewsPublish(vplan, table, str(output), fps, meta),
              output_kind=outputs[0][1], overwrite=overwrite)
    job.estimate = images[0].estimate  # type: ignore[attr-defined]
    job.view = images[0].view  # type: ignore[attr-defined]
    job.temporary = setup.temporary  # type: ignore[attr-defined]
    job.tf = reports[0]  # type: ignore[attr-defined]
    job.tfs = reports  # type: ignore[attr-defined]
    return job, vplan, images, setup
