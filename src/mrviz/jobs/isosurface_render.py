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
            if ctx is not None:
                ctx.count(f"isosurface_triangles_{u}", n)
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


#: The colours of nested surfaces, innermost first: a warm, saturated core and
#: lighter, cooler shells around it (the outer ones must not hide the inner).
SHELL_COLORS = ((222, 96, 62), (240, 178, 96), (226, 226, 200), (188, 210, 236),
                (214, 226, 244))


def shell_palette(unique: np.ndarray, inner: int, size: int = 256) -> np.ndarray:
    """A colour table ``(size, 3)`` uint8 over ``unique[0] .. unique[-1]`` (the
    render's scalar range) that gives each sorted distinct isovalue its
    :data:`SHELL_COLORS` entry by its rank from the ``inner`` one (an index
    into ``unique``); each row takes the colour of the nearest isovalue, so a
    surface's scalar looks up its own colour exactly."""
    u = np.asarray(unique, np.float64)
    ranks = np.abs(np.arange(len(u)) - inner)
    picks = np.array([SHELL_COLORS[min(int(r), len(SHELL_COLORS) - 1)] for r in ranks],
                     np.uint8)
    span = u[-1] - u[0] if len(u) > 1 and u[-1] > u[0] else 1.0
    at = (u - u[0]) / span * (size - 1)
    nearest = np.abs(np.arange(size)[:, None] - at[None, :]).argmin(axis=1)
    return picks[nearest]


def shell_alphas(n: int, inner: int, opacity: float) -> tuple[int, ...]:
    """Fragment alphas (0..255) of ``n`` nested surfaces: the ``inner`` one
    opaque, the others ``opacity`` next to it and less further out (the
    outermost 2/3 of it), so every level shows through the ones around it."""
    out = []
    far = max(1, max(inner, n - 1 - inner))
    for u in range(n):
        r = abs(u - inner)
        if r == 0:
            out.append(255)
            continue
        a = opacity * (1.0 - (r - 1) / max(1, far - 1) / 3.0) if far > 1 else opacity
        out.append(min(255, max(1, int(a * 255 + 0.5))))
    return tuple(out)


def volume_bounds(volume: Volume) -> np.ndarray:
    """World bounds ``(2, 3)`` of the grid points."""
    names = "xyz"
    n = [volume.shape[volume.axes.index(w)] for w in names]
    lo = np.asarray(volume.origin, np.float64)
    hi = lo + np.asarray(volume.spacing) * (np.asarray(n) - 1)
    return np.array([np.minimum(lo, hi), np.maximum(lo, hi)])


#: A volume up to this size is read once before an isosurface render to frame
#: the surfaces (:func:`crossing_bounds`), not the whole grid.
FRAME_BYTES = 256 << 20


def crossing_bounds(volume: Volume, unique: np.ndarray, max_bytes: int = FRAME_BYTES,
                    chunk_bytes: int = 32 << 20) -> np.ndarray | None:
    """World bounds ``(2, 3)`` that hold every isosurface of ``unique``: per
    isovalue, the box of the grid points at or above it meets, grown by one
    point, the box of those below (a crossed cell has a corner of each), and
    the union over isovalues. One chunked pass over the volume (at most
    ``max_bytes``, else None); None also when no isovalue crosses a cell."""
    if volume.nbytes > max_bytes or not len(unique):
        return None
    shape = volume.shape
    # [level][inside/outside][array axis] -> which indices along that axis hold a point
    seen = [[[np.zeros(n, bool) for n in shape] for _ in range(2)] for _ in unique]
    step = max(1, chunk_bytes // max(1, volume.slice_bytes))
    for z in range(0, shape[0], step):
        s = volume.read_slab(z, z + step)
        for k, v in enumerate(unique):
            m = s >= v  # NaN: outside (a conservative box)
            for side, r in ((0, m), (1, ~m)):
                row = r.any(axis=2)
                seen[k][side][0][z:z + len(s)] |= row.any(axis=1)
                seen[k][side][1] |= row.any(axis=0)
                seen[k][side][2] |= r.any(axis=(0, 1))
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for per in seen:
        if not all(a.any() for side in per for a in side):
            continue  # all inside or all outside: no surface
        for a in range(3):
            (i_in,), (i_out,) = np.nonzero(per[0][a]), np.nonzero(per[1][a])
            lo[a] = min(lo[a], max(i_in[0], i_out[0]) - 1)
            hi[a] = max(hi[a], min(i_in[-1], i_out[-1]) + 1)
    if not lo[0] <= hi[0]:
        return None
    lo, hi = np.maximum(lo, 0), np.minimum(hi, np.asarray(shape) - 1)
    org, sp = np.asarray(volume.origin, np.float64), np.asarray(volume.spacing, np.float64)
    box = np.empty((2, 3))
    for w, name in enumerate("xyz"):
        a = volume.axes.index(name)
        box[:, w] = org[w] + sp[w] * np.array([lo[a], hi[a]])
    return np.array([box.min(axis=0), box.max(axis=0)])


@dataclass
class _IsoSetup:
    vol: Volume
    params: IsoParams
    alphas: tuple[int, ...] | None
    source: IsoTriangleSource
    view: dict
    why: str
    normals: bool
    rng: tuple[float, float] | None = None  # the data range, when read
    inner: int | None = None  # index into params.unique of the innermost surface


def _iso_setup(volume: Any, levels: Any, normals: bool, count: int | None, slabs: int | None,
               spacing: Any, origin: Any, axes: str | None, glass_outer: bool | str,
               view: dict, shells: bool = False) -> _IsoSetup:
    """The volume, isovalues, triangle source and render options of an
    isosurface render (one image, or many views). ``shells``: several
    isovalues without an ``effect`` default to ``glass_outer`` (one image
    holding them all)."""
    vol = volume if isinstance(volume, Volume) else open_volume(
        volume, spacing=spacing, origin=origin, axes=axes)
    view = dict(view)
    shading = view.pop("shading", None) or "auto"
    if shading not in ("auto", "smooth", "flat"):
        raise InputError(f"--shading: choose auto, smooth or flat, got {shading!r}")
    normals = bool(normals) and shading != "flat"  # smooth: the field's gradient
    lv, rng = resolve_levels(levels, count, vol)
    params = make_params(lv, normals=normals, ply=False, soup=False, ids=False)
    several = len(params.unique) > 1
    if shells and several and not glass_outer and view.get("effect") is None:
        glass_outer = "auto"  # several surfaces: see-through outer shells by default
    alphas, inner = None, None
    if several:
        inner = innermost_level(vol, params.unique,
                                str(glass_outer) if glass_outer not in (True, False) else "auto")
    if glass_outer:
        if view.get("effect") in (None, "opaque"):
            view["effect"] = "glass"
        opacity = float(view.get("opacity") or 0.3)
        if not 0.0 < opacity <= 1.0:
            raise InputError(f"--opacity: must be in (0, 1], got {opacity}")
        alphas = shell_alphas(len(params.unique), inner or 0, opacity)
    source = IsoTriangleSource(SlabSource(vol, slabs=slabs, ghost=1 if normals else 0), params,
                               alphas)
    if view.get("bounds") is None and view.get("camera") is None:
        box = crossing_bounds(vol, params.unique)
        view["bounds"] = box if box is not None else volume_bounds(vol)
    why = "given"
    if view.get("up") is None:
        view["up"], why = (vol.up, "the file's orientation" if vol.front else
                           "the file's \"up\"") if vol.up else (
            "z", "the convention of scans (slices stacked along z)")
        view.setdefault("front", vol.front or None)
    return _IsoSetup(vol, params, alphas, source, view, why, normals, rng, inner)


def isovalue_shading(plan: Any, lo: float, hi: float, cmap: str | None,
                     table: np.ndarray | None = None) -> Any:
    """``plan``'s shading coloured by isovalue through ``cmap`` (or the colour
    ``table``, (n, 3) uint8) over ``lo..hi`` (the render job cannot know the
    scalar range of a source it has not read); ``plan.shading`` unchanged
    without either."""
    from mrviz.kernels import raster
    from mrviz.kernels.colormap import lut

    if cmap is None and table is None:
        return plan.shading
    if hi <= lo:
        hi = lo + 1.0
    sh = plan.shading
    return raster.Shading(sh.eye, sh.forward, ortho=sh.ortho, ambient=sh.ambient, base=sh.base,
                          lut=lut(cmap) if cmap is not None else table,
                          color_mode=raster.COLOR_SCALAR, vmin=lo, vmax=hi)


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
                     view, shells=True)
    params, view = iso.params, iso.view
    several = len(params.unique) > 1
    cmap = view.get("colormap")
    table = shell_palette(params.unique, iso.inner) if several and cmap is None else None
    from mrviz.io.atomic import input_files

    job, plan = build_render_job(iso.source, image, workers=workers, reducers=reducers,
                                 memory=memory, inputs=input_files(volume), **view)
    plan.fragment_alpha = iso.alphas is not None
    job.view = dict(job.view, up_from=iso.why,  # type: ignore
                    shading="smooth (the field's gradient)" if iso.normals else "flat")
    job.volume = iso.vol  # type: ignore[attr-defined]
    if len(params.unique):
        plan.shading = isovalue_shading(plan, float(params.unique[0]), float(params.unique[-1]),
                                        cmap, table)
    return job, plan, _summary(iso, image)


def _summary(iso: _IsoSetup, output: Any) -> dict[str, Any]:
    """The report's ``isosurface`` section before the job runs (completed by
    :func:`rendered_levels`)."""
    return {"levels": [float(v) for v in iso.params.levels], "volume": iso.vol.name,
            "rendered": str(output), "data_range": list(iso.rng) if iso.rng else None,
            "unique": [float(v) for v in iso.params.unique], "inner": iso.inner,
            "inner_opaque": iso.alphas is not None}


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
    that isovalue (``--levels L``) from that view, all framed on the box of
    every surface (:func:`crossing_bounds`: the frame stays put through a
    sweep); with ``glass_outer`` one image per view holding every surface
    (the single render of all levels).

    Returns
    -------
    job : Job
    vplan : mrviz.jobs.views.ViewsPlan
    view_plans : list of mrviz.jobs.render.ViewPlan
    summary : dict
        The ``isosurface`` section of the report.
    """
    from mrviz.io.atomic import input_files
    from mrviz.jobs.render import render_setup
    from mrviz.jobs.views import (
        ALL_LAYERS,
        assemble_views_job,
        check_views_output,
        plan_views,
        views_table,
    )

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
        cmap = view.get("colormap")  # else the single render's shell colours
        table = shell_palette(params.unique, iso.inner) if several and cmap is None else None
        for vp in plan_views([(setup, v) for v in views]):
            vp.plan.fragment_alpha = iso.alphas is not None
            if unique:
                vp.plan.shading = isovalue_shading(vp.plan, lo, hi, cmap, table)
            vps.append(vp)
            layers.append(u)
    table = views_table(views, None if together else ("isovalue", unique))
    job, vplan = assemble_views_job(iso.source, output, setup, vps, layers, table, outputs,
                                    fps=fps, overwrite=overwrite,
                                    meta={"isovalues": unique})
    job.view = {"up_from": iso.why,  # type: ignore[attr-defined]
                "shading": "smooth (the field's gradient)" if iso.normals else "flat"}
    job.volume = iso.vol  # type: ignore[attr-defined]
    return job, vplan, vps, dict(_summary(iso, output), images=len(vps))


def rendered_levels(summary: dict[str, Any], counters: dict[str, float], vol: Volume,
                    stacklevel: int = 3) -> dict[str, Any]:
    """The ``isosurface`` section of a render's report once the job ran: each
    isovalue's triangle count, with a warning for every empty one
    (:func:`mrviz.jobs.isosurface.warn_empty_levels`)."""
    from mrviz.jobs.isosurface import warn_empty_levels

    unique = summary["unique_sorted"] = summary.pop("unique")
    rows = [{"isovalue": v, "triangles": int(counters.get(
        f"isosurface_triangles_{unique.index(v)}", 0))} for v in summary["levels"]]
    rng = summary["data_range"]
    rng = warn_empty_levels(rows, vol, tuple(rng) if rng else None, stacklevel + 1)
    summary["data_range"] = list(rng) if rng else None
    summary["surfaces"] = rows
    return summary
