"""Engines: run a :class:`mrviz.job.Job` by name.

* ``inline`` (:mod:`mrviz.engines.driver`): one process, deterministic,
  exceptions raised where they happen.
* ``local`` (:mod:`mrviz.engines.local`): a process pool with map outputs in
  local files, retries, bounded memory. The default.
* ``spark`` (:mod:`mrviz.engines.spark`): PySpark RDDs.
* ``dask`` (:mod:`mrviz.engines.dask`): futures on a ``dask.distributed``
  cluster (a running one, or a ``LocalCluster`` of ``workers`` processes).
"""

from __future__ import annotations

from typing import Any

from mrviz.engines.report import JobResult
from mrviz.engines.settings import Settings, resolve
from mrviz.job import Job


def run(job: Job, engine: str = "local", *, workers: int | None = None,
        reducers: int | None = None, memory: int | None = None,
        split_bytes: int | None = None, spark_master: str | None = None,
        dask_scheduler: str | None = None, dask_shuffle: str = "file", client: Any = None,
        max_attempts: int = 4, progress: bool | None = False,
        tmp_dir: str | None = None) -> JobResult:
    """Run ``job`` on an engine and return its outputs and report.

    Parameters
    ----------
    job : mrviz.job.Job
    engine : {"inline", "local", "spark", "dask"}
    workers : int, optional
        Concurrent tasks (default: the cores; on a Dask cluster given by
        address or client, its threads).
    reducers : int, optional
        Reduce tasks per step (default: chosen by each step from its data).
    memory : int, optional
        Memory budget of one task in bytes (default 512 MiB).
    split_bytes : int, optional
        Target split size for record files (default ``min(64 MiB, memory/4)``).
    spark_master : str, optional
        Spark master URL (default ``local[workers, max_attempts]``).
    dask_scheduler : str, optional
        Dask scheduler address (``tcp://HOST:PORT``) or scheduler file
        (default ``$MRVIZ_DASK_SCHEDULER``; without one, and without
        ``client``, a ``LocalCluster`` of ``workers`` processes).
    dask_shuffle : {"file", "memory"}
        Dask: map outputs as files under ``tmp_dir`` (which every worker must
        read) or as arrays held by Dask.
    client : distributed.Client, optional
        Dask: run on this client's cluster.
    max_attempts : int
        Attempts per task before the job fails (``mrviz.errors.JobFailed``).
    progress : bool or None
        Progress bar on stderr; None: when stderr is a terminal.
    tmp_dir : str, optional
        Directory for map outputs and spills.

    Returns
    -------
    JobResult
    """
    s = resolve(engine, workers, reducers, memory, split_bytes, spark_master, dask_scheduler,
                dask_shuffle, client, max_attempts, progress, tmp_dir)
    return run_with(job, s)


def run_with(job: Job, settings: Settings) -> JobResult:
    """Run ``job`` with resolved :class:`Settings`. SIGTERM stops it as
    Ctrl-C does (:class:`mrviz.errors.Terminated`): workers stopped, temporary
    files and partial outputs removed."""
    from mrviz.errors import terminate_as_interrupt

    with terminate_as_interrupt():
        return _run_with(job, settings)


def _run_with(job: Job, settings: Settings) -> JobResult:
    if settings.engine == "inline":
        from mrviz.engines.driver import InlineDriver

        return InlineDriver(settings).run(job)
    if settings.engine == "local":
        from mrviz.engines.local import LocalDriver

        return LocalDriver(settings).run(job)
    if settings.engine == "dask":
        from mrviz.engines.dask import DaskDriver

        return DaskDriver(settings).run(job)
    from mrviz.engines.spark import SparkDriver

    return SparkDriver(settings).run(job)


__all__ = ["JobResult", "Settings", "resolve", "run", "run_with"]
