"""mrviz: parallel visualization of out-of-core data as MapReduce jobs.

The public API is imported lazily so that ``import mrviz`` stays cheap (no
numba compilation, no pyspark import):

* :func:`mrviz.run` runs a :class:`mrviz.job.Job` on an engine.
* :func:`mrviz.baseline`, :func:`mrviz.render`, :func:`mrviz.isosurface`,
  :func:`mrviz.render_isosurface`, :func:`mrviz.simplify`,
  :func:`mrviz.volume_render`, :func:`mrviz.reorder` build and run the jobs
  (:mod:`mrviz.api`); each takes the same engine keywords and returns a
  :class:`mrviz.JobResult`.
* :func:`mrviz.show` displays a PNG or DZI output in a Jupyter notebook.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_API = {
    "run": "mrviz.engines:run",
    "JobResult": "mrviz.engines.report:JobResult",
    "Job": "mrviz.job:Job",
    "Step": "mrviz.job:Step",
    "Batch": "mrviz.job:Batch",
    "baseline": "mrviz.api:baseline",
    "render": "mrviz.api:render",
    "isosurface": "mrviz.api:isosurface",
    "render_isosurface": "mrviz.api:render_isosurface",
    "simplify": "mrviz.api:simplify",
    "volume_render": "mrviz.api:volume_render",
    "reorder": "mrviz.api:reorder",
    "show": "mrviz.viewer.notebook:show",
}

__all__ = sorted(_API)


def __getattr__(name: str) -> Any:
    target = _API.get(name)
    if target is None:
        raise AttributeError(f"module 'mrviz' has no attribute {name!r}")
    module, attr = target.split(":")
    return getattr(importlib.import_module(module), attr)
