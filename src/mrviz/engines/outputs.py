"""The output side every engine shares: check the output before the job
starts, publish it when every task succeeded, assemble the report.

One place for what :class:`mrviz.engines.driver.FileDriver` and
:class:`mrviz.engines.spark.SparkDriver` do around their tasks.
"""

from __future__ import annotations

import os
import tempfile
import time
from typing import Any

from mrviz.engines.report import JobResult, StepReport, build_report
from mrviz.engines.settings import Settings, is_remote
from mrviz.io.atomic import check_outputs, publish, remove, temp_name, write_marker
from mrviz.job import Job


def output_kind(job: Job) -> str:
    """What the job's output is (its ``output_kind``, or the job's name)."""
    return job.output_kind or job.name


def check_job_output(job: Job) -> None:
    """Raise :class:`~mrviz.errors.InputError` when the job's output would
    replace something that is not a previous output of its kind."""
    if job.output:
        check_outputs([(job.output, output_kind(job))], overwrite=job.overwrite)


def map_output_estimate(job: Job) -> int:
    """The job's own estimate of its map output in bytes (``job.estimate
    ["map_output_bytes"]``), else its input size when a step shuffles, else 0."""
    est = getattr(job, "estimate", None)
    if isinstance(est, dict) and est.get("map_output_bytes") is not None:
        return int(est["map_output_bytes"])
    if any(not getattr(st, "map_only", False) for st in job.steps):
        return int(getattr(job.source, "nbytes", 0) or 0)
    return 0


def check_free_space(job: Job, settings: Settings, need: int | None = None) -> None:
    """Refuse a job whose map output will not fit under the temporary
    directory, before it starts (:class:`~mrviz.errors.InputError`)."""
    import shutil

    from mrviz.errors import InputError

    remote = is_remote(settings.engine, settings.spark_master, settings.dask_scheduler,
                       settings.client)
    if remote and (settings.engine == "spark" or settings.dask_shuffle == "memory"):
        return  # shuffle files live on the cluster's workers
    need = map_output_estimate(job) if need is None else need
    tmp = settings.tmp_dir or tempfile.gettempdir()
    free = shutil.disk_usage(tmp).free
    if need > free:
        raise InputError(f"{tmp}: {_mib(free)} free, but the {job.name} job's map output "
                         f"needs about {_mib(need)}; set MRVIZ_TMPDIR to a larger disk")


def _mib(n: int) -> str:
    return f"{n / (1 << 20):,.1f} MiB"


def make_output_tmp(job: Job, scratch: str | None) -> str:
    """The directory reduce tasks write into: a hidden sibling of the output
    (so publishing is a rename), or a scratch directory for a job without one."""
    if job.output:
        path = temp_name(job.output)
        os.makedirs(path)
        return path
    return tempfile.mkdtemp(prefix="mrviz-out-", dir=scratch)


def publish_output(job: Job, output_tmp: str, result: JobResult,
                   counters: dict[str, float]) -> None:
    """Make the output appear whole: the job's own ``publish`` or a rename of
    ``output_tmp`` (marked as an output of the job's kind)."""
    if not job.output:
        return
    t = time.perf_counter()
    write_marker(output_tmp, output_kind(job))
    if job.publish is not None:
        job.publish(output_tmp, job.output, result)
        remove(output_tmp)
    else:
        publish(output_tmp, job.output)
    counters["publish_time"] = time.perf_counter() - t


def finish_report(result: JobResult, job: Job, engine: str, settings: Settings,
                  steps: list[StepReport], counters: dict[str, float], wall: float,
                  peak_rss: int | None, **extra: Any) -> JobResult:
    """Fill ``result.counters`` and ``result.report`` (extra keys appended)."""
    result.counters = dict(counters)
    result.report = build_report(job.name, engine, settings.to_dict(), steps, counters, wall,
                                 peak_rss)
    result.report.update(extra)
    return result
