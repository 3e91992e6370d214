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
                yield tris, nrm, sc
            else:
                yield tris, nrm, sc, self.alphas[u]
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
    from mrviz.kernels import raster
    from mrviz.kernels.colormap import lut

    vol = volume if isinstance(volume, Volume) else open_volume(
        volume, spacing=spacing, origin=origin, axes=axes)
    if image is None:
        raise InputError("render_isosurface: give the image to write")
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
    several = len(params.unique) > 1
    cmap = view.get("colormap") or ("viridis" if several else None)
    from mrviz.io.atomic import input_files

    job, plan = build_render_job(source, image, workers=workers, reducers=reducers,
                                 memory=memory, inputs=input_files(volume), **view)
    plan.fragment_alpha = alphas is not None
    job.view = dict(job.view, up_from=why, shading="smooth (the field's gradient)"  # type: ignore
                    if normals else "flat")
    if cmap is not None and len(params.unique):
        # colour each surface by its isovalue (the render job cannot know the
        # scalar range of a source it has not read)
        sh = plan.shading
        lo, hi = float(params.unique[0]), float(params.unique[-1])
        if hi <= lo:
            hi = lo + 1.0
        plan.shading = raster.Shading(sh.eye, sh.forward, ortho=sh.ortho, ambient=sh.ambient,
                                 base=sh.base, lut=lut(cmap), color_mode=raster.COLOR_SCALAR,
                                 vmin=lo, vmax=hi)
    summary = {"levels": [float(v) for v in params.levels], "volume": vol.name,
               "rendered": str(image)}
    return job, plan, summary
