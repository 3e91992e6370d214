"""mrviz: parallel visualization of out-of-core data as MapReduce jobs.

The public API is imported lazily so that ``import mrviz`` stays cheap (no
numba compilation, no pyspark import):

* :func:`mrviz.run` runs a :class:`mrviz.job.Job` on an engine.
* :func:`mrviz.baseline`, :func:`mrviz.render`, :func:`mrviz.isosurface`,
  :func:`mrviz.simplify`, :func:`mrviz.volume_render` build and run the jobs.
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
    "baseline": "mrviz.jobs.baseline:baseline",
    "render": "mrviz.jobs.render:render",
    "isosurface": "mrviz.jobs.isosurface:isosurface",
    "simplify": "mrviz.jobs.simplify:simplify",
    "volume_render": "mrviz.jobs.volume_render:volume_render",
    "show": "mrviz.viewer.notebook:show",
}

__all__ = sorted(_API)


def __getattr__(name: str) -> Any:
    target = _API.get(name)
    if target is None:
        raise AttributeError(f"module 'mrviz' has no attribute {name!r}")
    module, attr = target.split(":")
    return getattr(importlib.import_module(module), attr)
