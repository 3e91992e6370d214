"""The isosurface map chained into the surface renderer (paper section 5.3): one
job whose map runs marching cubes on a slab and rasterises the triangles
straight away; combine and reduce are the render job's (z-buffer or glass
blending). Nothing is written but the image."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from mrviz.errors import InputError
from mrviz.io.volume import Volume, open_volume
from mrviz.job import Job, PlanInfo, TaskContext
from mrviz.jobs.isosurface import (
    IsoParams,
    SlabSource,
    SlabSplit,
    iso_chunks,
    make_params,
    resolve_levels,
)


@dataclass(frozen=True)
class IsoTriangleSplit:
    """A slab whose isosurface triangles feed another job's map directly
    (paper section 5.3: the isosurface map chained into the surface renderer).

    ``triangles(ctx, chunk)`` yields ``(tris, normals, scalars)`` like the render
    job's own splits; the per-vertex scalar is the isovalue, so a colormap gives
    every surface its own colour. With ``alphas`` (one byte per distinct
    isovalue) it yields ``(tris, normals, scalars, alpha)``: the surface's
    opacity for a render plan with ``fragment_alpha``.
    """

    slab: SlabSplit
    params: IsoParams
    alphas: tuple[int, ...] | None = None

    @property
    def index(self) -> int:
        return self.slab.index

    @property
    def nbytes(self) -> int:
        return self.slab.nbytes

    def triangles(self, ctx: TaskContext | None = None, chunk: int = 1 << 20):
        for _, *c in self.layered_triangles(ctx, chunk):
            yield tuple(c)

    def layered_triangles(self, ctx: TaskContext | None = None, chunk: int = 1 << 20):
        """``(u, tris, normals, scalars[, alpha])``: :meth:`triangles` with the
        index ``u`` of each chunk's isovalue (in ``params.unique``), for a
        many-view job's one image per isovalue (:mod:`mrviz.jobs.views`)."""
        memory = ctx.memory if ctx is not None else 512 << 20
        n_tri = 0
        for u, rec in iso_chunks(self.slab, self.params, memory, ctx):
            n = len(rec)
            n_tri += n
            tris = np.ascontiguousarray(rec["p"]).reshape(n, 3, 3)
            nrm = np.ascontiguousarray(rec["n"]).reshape(n, 3, 3) if self.params.normals \
                else None
            sc = np.full((n, 3), self.params.unique[u], np.float32)
            if self.alphas is None:
                yield u, tris, nrm, sc
            else:
                yield u, tris, nrm, sc, self.alphas[u]
        if ctx is not None:
            ctx.count("isosurface_triangles", n_tri)


@dataclass
class IsoTriangleSource:
    """Slabs of a volume as :class:`IsoTriangleSplit` (a render job's source)."""

    slabs: SlabSource
    params: IsoParams
    alphas: tuple[int, ...] | None = None

    @property
    def nbytes(self) -> int:
        return self.slabs.nbytes

    def splits(self, plan: PlanInfo) -> list[IsoTriangleSplit]:
        return [IsoTriangleSplit(s, self.params, self.alphas) for s in self.slabs.splits(plan)]


def innermost_level(volume: Volume, unique: np.ndarray, inner: str = "auto") -> int:
    """Index (into the sorted distinct isovalues) of the innermost surface.

    ``"high"``: the highest isovalue (fields that rise inwards: densities,
    MRI, ``R - r``); ``"low"``: the lowest; ``"auto"``: decided from the
    values outside, taken as the median of the first and last slices (two
    slice reads): if it is below the isovalues' median the highest isovalue
    is innermost, else the lowest.
    """
    if inner not in ("auto", "high", "low"):
        raise InputError(f"--glass-outer: choose auto, high or low, got {inner!r}")
    if len(unique) <= 1 or inner == "high":
        return len(unique) - 1
    if inner == "low":
        return 0
    nz = volume.shape[0]
    ends = [volume.read_slab(z, z + 1) for z in sorted({0, nz - 1})]
    vals = np.concatenate([np.asarray(e, np.float64).ravel() for e in ends])
    vals = vals[np.isfinite(vals)]
    outside = float(np.median(vals)) if len(vals) else -np.inf
    return len(unique) - 1 if outside <= float(np.median(unique)) else 0


def volume_bounds(volume: Volume) -> np.ndarray:
    """World bounds ``(2, 3)`` of the grid points."""
    names = "xyz"
    n = [volume.shape[volume.axes.index(w)] for w in names]
    lo = np.asarray(volume.origin, np.float64)
    hi = lo + np.asarray(volume.spacing) * (np.asarray(n) - 1)
    return np.array([np.minimum(lo, hi), np.maximum(lo, hi)])


@dataclass
class _IsoSetup:
    vol: Volume
    params: IsoParams
    alphas: tuple[int, ...] | None
    source: IsoTriangleSource
    view: dict
    why: str
    normals: bool


def _iso_setup(volume: Any, levels: Any, normals: bool, count: int | None, slabs: int | None,
               spacing: Any, origin: Any, axes: str | None, glass_outer: bool | str,
               view: dict) -> _IsoSetup:
    """The volume, isovalues, triangle source and render options of an
    isosurface render (one image, or many views)."""
    vol = volume if isinstance(volume, Volume) else open_volume(
        volume, spacing=spacing, origin=origin, axes=axes)
    view = dict(view)
    shading = view.pop("shading", None) or "auto"
    if shading not in ("auto", "smooth", "flat"):
        raise InputError(f"--shading: choose auto, smooth or flat, got {shading!r}")
    normals = bool(normals) and shading != "flat"  # smooth: the field's gradient
    lv, _ = resolve_levels(levels, count, vol)
    params = make_params(lv, normals=normals, ply=False, soup=False, ids=False)
    alphas = None
    if glass_outer:
        if view.get("effect") in (None, "opaque"):
            view["effect"] = "glass"
        opacity = float(view.get("opacity") or 0.3)
        if not 0.0 < opacity <= 1.0:
            raise InputError(f"--opacity: must be in (0, 1], got {opacity}")
        inner = innermost_level(vol, params.unique,
                                "auto" if glass_outer is True else str(glass_outer))
        glass = min(255, max(1, int(opacity * 255 + 0.5)))
        alphas = tuple(255 if u == inner else glass for u in range(len(params.unique)))
    source = IsoTriangleSource(SlabSource(vol, slabs=slabs, ghost=1 if normals else 0), params,
                               alphas)
    view.setdefault("bounds", volume_bounds(vol))
    why = "given"
    if view.get("up") is None:
        view["up"], why = (vol.up, "the file's orientation" if vol.front else
                           "the file's \"up\"") if vol.up else (
            "z", "the convention of scans (slices stacked along z)")
        view.setdefault("front", vol.front or None)
    return _IsoSetup(vol, params, alphas, source, view, why, normals)


def isovalue_shading(plan: Any, lo: float, hi: float, cmap: str | None) -> Any:
    """``plan``'s shading coloured by isovalue through ``cmap`` over ``lo..hi``
    (the render job cannot know the scalar range of a source it has not
    read); ``plan.shading`` unchanged without a colormap."""
    from mrviz.kernels import raster
    from mrviz.kernels.colormap import lut

    if cmap is None:
        return plan.shading
    if hi <= lo:
        hi = lo + 1.0
    sh = plan.shading
    return raster.Shading(sh.eye, sh.forward, ortho=sh.ortho, ambient=sh.ambient, base=sh.base,
                          lut=lut(cmap), color_mode=raster.COLOR_SCALAR, vmin=lo, vmax=hi)


def build_isosurface_render_job(
    volume: Any,
    levels: Any,
    image: str | None,
    normals: bool = True,
    *,
    count: int | None = None,
    slabs: int | None = None,
    spacing: tuple[float, float, float] | None = None,
    origin: tuple[float, float, float] | None = None,
    axes: str | None = None,
    glass_outer: bool | str = False,
    workers: int | None = None,
    reducers: int | None = None,
    memory: int | None = None,
    **view: Any,
) -> tuple[Job, Any, dict[str, Any]]:
    """The render job whose map runs marching cubes and rasterises its triangles.

    Returns
    -------
    job : Job
    plan : mrviz.jobs.render.RenderPlan
    summary : dict
        The ``isosurface`` section of the report (isovalues, volume, image).
    """
    from mrviz.jobs.render import build_render_job

    if image is None:
        raise InputError("render_isosurface: give the image to write")
    iso = _iso_setup(volume, levels, normals, count, slabs, spacing, origin, axes, glass_outer,
                     view)
    params, view = iso.params, iso.view
    several = len(params.unique) > 1
    cmap = view.get("colormap") or ("viridis" if several else None)
    from mrviz.io.atomic import input_files

    job, plan = build_render_job(iso.source, image, workers=workers, reducers=reducers,
                                 memory=memory, inputs=input_files(volume), **view)
    plan.fragment_alpha = iso.alphas is not None
    job.view = dict(job.view, up_from=iso.why,  # type: ignore
                    shading="smooth (the field's gradient)" if iso.normals else "flat")
    if len(params.unique):
        plan.shading = isovalue_shading(plan, float(params.unique[0]), float(params.unique[-1]),
                                        cmap)
    summary = {"levels": [float(v) for v in params.levels], "volume": iso.vol.name,
               "rendered": str(image)}
    return job, plan, summary


def build_isosurface_views_job(
    volume: Any,
    levels: Any,
    output: str,
    views: list,
    normals: bool = True,
    *,
    count: int | None = None,
    slabs: int | None = None,
    spacing: tuple[float, float, float] | None = None,
    origin: tuple[float, float, float] | None = None,
    axes: str | None = None,
    glass_outer: bool | str = False,
    dzi: bool = False,
    fps: float = 24.0,
    overwrite: bool = False,
    **view: Any,
) -> tuple[Job, Any, list, dict[str, Any]]:
    """Many views of the isosurfaces in one job, the volume read once: one
    image per isovalue and view (isovalue-major), each the single render of
    that isovalue (``--levels L``) from that view; with ``glass_outer`` one
    image per view holding every surface (the single render of all levels).

    Returns
    -------
    job : Job
    vplan : mrviz.jobs.views.ViewsPlan
    view_plans : list of mrviz.jobs.render.ViewPlan
    summary : dict
        The ``isosurface`` section of the report.
    """
    from mrviz.io.atomic import input_files
    from mrviz.jobs.render import plan_view, render_setup
    from mrviz.jobs.views import ALL_LAYERS, assemble_views_job, check_views_output, views_table

    size = tuple(view.pop("size", (1024, 768)))
    iso = _iso_setup(volume, levels, normals, count, slabs, spacing, origin, axes, glass_outer,
                     view)
    params, view = iso.params, iso.view
    outputs = check_views_output(output, size, fps, dzi, view)  # type: ignore[arg-type]
    zoom = float(view.pop("zoom", 1.0))
    for k in ("azimuth", "elevation"):
        view.pop(k, None)
    setup = render_setup(iso.source, "dzi" if dzi else "png", size, outputs=outputs,
                         output=output, inputs=input_files(volume), overwrite=overwrite,
                         zoom=zoom, **view)
    unique = [float(u) for u in params.unique]
    together = iso.alphas is not None or len(unique) <= 1
    vps, layers = [], []
    for u in [ALL_LAYERS] if together else range(len(unique)):
        # each image coloured as the single render of its isovalue(s)
        lo, hi = ((unique[0], unique[-1]) if u == ALL_LAYERS else (unique[u], unique[u])) \
            if unique else (0.0, 1.0)
        several = u == ALL_LAYERS and len(unique) > 1
        cmap = view.get("colormap") or ("viridis" if several else None)
        for v in views:
            vp = plan_view(setup, v.phi, v.theta, v.zoom)
            vp.plan.fragment_alpha = iso.alphas is not None
            if unique:
                vp.plan.shading = isovalue_shading(vp.plan, lo, hi, cmap)
            vps.append(vp)
            layers.append(u)
    table = views_table(views, None if together else ("isovalue", unique))
    job, vplan = assemble_views_job(iso.source, output, setup, vps, layers, table, outputs,
                                    fps=fps, overwrite=overwrite,
                                    meta={"isovalues": unique})
    job.view = {"up_from": iso.why,  # type: ignore[attr-defined]
                "shading": "smooth (the field's gradient)" if iso.normals else "flat"}
    summary = {"levels": [float(v) for v in params.levels], "volume": iso.vol.name,
               "rendered": str(output), "images": len(vps)}
    return job, vplan, vps, summary
