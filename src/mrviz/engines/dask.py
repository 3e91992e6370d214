"""The Dask engine: the same tasks as futures on a ``dask.distributed`` cluster.

Where the tasks run: on the cluster of ``settings.client``, of the scheduler at
``settings.dask_scheduler`` (an address or a scheduler file), or else on a
``LocalCluster`` of ``settings.workers`` processes with one thread each, started
once per process (its workers forked from the local engine's warm fork server)
and kept for the process's later jobs: a new one when the worker count, the
memory budget or the scratch directory changes, or when a worker is lost and
not replaced by its nanny. The warm server's Dask host
(:class:`mrviz.server.daemon.EngineHost`) is such a process: its cluster serves
one ``--engine dask`` command after another. On a cluster of its own the
engine takes the caller's working directory and environment into every task
(its workers may have been started for an earlier command, elsewhere), as the
local engine's pooled workers do.

A step is a phase of map futures (``client.map``, one per split), then a phase
of reduce futures, one per partition; the driver waits for each phase, as the
other engines do, and its progress bar advances by each finished task's bytes.
Two ways to carry the map outputs (``settings.dask_shuffle``):

``file`` (the default)
    Exactly the local engine's tasks (:func:`mrviz.engines.localfs.execute`):
    a map task writes its partitioned, sorted runs and their index under the
    job's work directory in ``tmp_dir`` (``$MRVIZ_TMPDIR``), which the driver
    and every worker must see (a shared file system on a cluster); its future
    holds only its small manifest (counters). Reduce tasks read their
    partition's runs from every map's file. Map outputs outlive a lost worker.
``memory``
    A map task's runs stay in its worker as numpy arrays held by Dask (which
    spills them to the worker's local directory beyond its memory target); one
    small task per (map, partition) with records picks that partition's runs,
    and the reduce task depends on those. No shared scratch directory is
    needed; a lost worker's map outputs are recomputed from their lineage.

Either way a reduce task writes its output files under temporary names and
renames them (Dask may run a task twice), and the job's output is published by
the driver once every task succeeded.

Faults: a task that raises is resubmitted by the driver under a new key with
its next attempt number (in its :class:`~mrviz.job.TaskContext`), until
``max_attempts``: the attempts are counted in the report and the job fails
with the local engine's one line. (Dask's own ``retries=`` would re-run the
task without telling it its attempt, nor the driver how many there were.)
Input errors are not retried. A worker lost mid-task is the scheduler's
business: it reruns the task elsewhere (``distributed.scheduler.allowed-
failures`` times, then the task fails with ``KilledWorker``, one attempt).
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import os
import shutil
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass, replace
from typing import Any

from mrviz.engines.driver import FileDriver
from mrviz.engines.localfs import TaskSpec, execute
from mrviz.engines.outputs import check_job_output
from mrviz.engines.report import new_stats
from mrviz.engines.settings import Settings
from mrviz.engines.tasks import run_map, run_map_only, run_reduce
from mrviz.errors import InputError, JobFailed, describe
from mrviz.job import Batch, BatchSplit, Job, PlanInfo, TaskContext

__all__ = ["DaskDriver", "OwnCluster", "close_all", "dask_client", "prestart_workers",
           "worker_memory_limit"]

#: A LocalCluster worker's memory limit is this plus twice the task budget:
#: the process itself (Python, numpy, numba's kernels, distributed) and room
#: for the data Dask holds beside the running task.
WORKER_BASE_MEMORY = 512 << 20
#: Seconds to wait for a scheduler to answer (``$MRVIZ_DASK_CONNECT_TIMEOUT``).
CONNECT_TIMEOUT = 10.0
#: Steps pickled to at most this many bytes travel inside every task.
EMBED_STEPS_BYTES = 64 << 10
#: Seconds a failed job waits for its cancelled tasks still running on a
#: cluster to return before it removes their work directory
#: (``$MRVIZ_DASK_DRAIN_WAIT``).
DRAIN_WAIT = 30.0
#: Seconds a job waits for the nanny of its own LocalCluster to replace a lost
#: worker before it replaces the cluster.
WORKER_WAIT = 10.0

_LOCK = threading.Lock()
_OWN: dict[str, Any] = {}  # the LocalCluster this process started: key, cluster, client
_CONNECTED: dict[str, Any] = {}  # address -> Client


# --------------------------------------------------------------------------- clients


def _require_distributed() -> None:
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise InputError("--engine dask needs dask and distributed: "
                         "pip install 'mrviz[dask]'") from None


def worker_memory_limit(memory: int) -> int:
    """Memory limit in bytes of one LocalCluster worker for a task budget of
    ``memory`` bytes (Dask caps it at the machine's memory)."""
    return 2 * int(memory) + WORKER_BASE_MEMORY


def dask_client(settings: Settings):
    """The ``distributed.Client`` a job runs on: ``settings.client``, a client
    of ``settings.dask_scheduler`` (one per address and process), or of this
    process's LocalCluster of ``settings.workers`` processes (started on first
    use, restarted when the worker count or budget changes)."""
    if settings.client is not None:
        return settings.client
    _require_distributed()
    if settings.dask_scheduler:
        return _connect(settings.dask_scheduler)
    return _local_cluster(settings)


def _connect(address: str):
    from distributed import Client

    with _LOCK:
        client = _CONNECTED.get(address)
        if client is not None and client.status == "running":
            return client
        timeout = float(os.environ.get("MRVIZ_DASK_CONNECT_TIMEOUT", CONNECT_TIMEOUT))
        where = {"address": address} if "://" in address or not os.path.isfile(address) \
            else {"scheduler_file": address}
        try:
            _quiet_logs()
            client = Client(**where, timeout=timeout, set_as_default=False)
        except (OSError, TimeoutError, ValueError) as e:
            raise InputError(f"--dask-scheduler {address}: cannot connect "
                             f"({describe(e)})") from None
        _CONNECTED[address] = client
        _close_at_exit()
        return client


class OwnCluster:
    """A ``LocalCluster`` of ``workers`` processes with one thread each and
    the memory limit of a task budget of ``memory`` bytes
    (:func:`worker_memory_limit`); Dask's worker directories (spills) go to a
    temporary directory under ``directory``, removed by :meth:`close`.

    Its workers (and the nanny's restarts of killed ones) fork from the local
    engine's warm fork server, with numpy, numba's kernels and distributed
    loaded once, and never import the caller's ``__main__``
    (:func:`_workers_without_caller_main`)."""

    def __init__(self, workers: int, memory: int, directory: str | None = None):
        import dask
        from distributed import Client, LocalCluster

        dask.config.set({"distributed.worker.multiprocessing-method": "forkserver"})
        _workers_without_caller_main()
        _quiet_logs()
        self.scratch = tempfile.mkdtemp(prefix="mrviz-dask-", dir=directory)
        # (the scheduler's HTTP server on a free port: 8787 may be another cluster's)
        try:
            with prestart_workers():
                self.cluster = LocalCluster(
                    n_workers=workers, threads_per_worker=1, processes=True,
                    memory_limit=worker_memory_limit(memory), local_directory=self.scratch,
                    host="127.0.0.1", dashboard_address=":0", silence_logs=_log_level())
        except BaseException:
            shutil.rmtree(self.scratch, ignore_errors=True)
            raise
        self.client = Client(self.cluster, set_as_default=False)

    @property
    def address(self) -> str:
        return self.cluster.scheduler_address

    def usable(self, workers: int) -> bool:
        """Its client is connected and ``workers`` workers answer (a lost
        worker's replacement, which its nanny starts at once, is waited for up
        to :data:`WORKER_WAIT` seconds). Asked of the workers themselves: the
        scheduler may list a worker killed a moment ago."""
        end = time.monotonic() + WORKER_WAIT
        while self.client.status == "running":
            try:
                if len(self.client.run(os.getpid, on_error="ignore")) >= workers:
                    return True
            except Exception:  # noqa: BLE001 - the scheduler is gone
                return False
            if time.monotonic() > end:
                return False
            time.sleep(0.05)
        return False

    def close(self) -> None:
        """Stop the workers (killed if busy) and the scheduler; remove the scratch."""
        with contextlib.suppress(Exception):
            self.client.close(timeout=5)
        with contextlib.suppress(Exception):
            self.cluster.close(timeout=10)
        shutil.rmtree(self.scratch, ignore_errors=True)


@contextlib.contextmanager
def prestart_workers():
    """Start the fork server that a LocalCluster's workers of this process
    fork from (the local engine's, with ``distributed`` preloaded) if it is
    not running, and hide the caller's ``__main__`` while inside (where the
    cluster starts its workers). Processes forked from it have the streams
    this process had when it started: the warm server's Dask host starts it
    before its first command, so that no worker holds a command's streams
    open after the command."""
    from mrviz.engines.forkserver import prestart
    from mrviz.engines.local import _caller_main_hidden

    with _caller_main_hidden(b""):
        prestart(("distributed",))
        yield


#: The name distributed's Nanny gives the worker processes it starts.
_NANNY_PROCESS = "Dask Worker process (from Nanny)"


def _workers_without_caller_main() -> None:
    """Worker processes that a Nanny starts (at first, and again after one
    died) do not import the caller's ``__main__``: multiprocessing would run
    an unguarded script again in each of them, or fail for ``python - <
    script``. A worker needs nothing of it (cloudpickle sends objects of
    ``__main__`` by value). Done by dropping the main module from
    multiprocessing's preparation data of those processes only."""
    from multiprocessing import spawn

    if getattr(spawn.get_preparation_data, "_mrviz", False):
        return
    original = spawn.get_preparation_data

    def get_preparation_data(name):
        data = original(name)
        if name == _NANNY_PROCESS:
            data.pop("init_main_from_path", None)
            data.pop("init_main_from_name", None)
        return data

    get_preparation_data._mrviz = True
    spawn.get_preparation_data = get_preparation_data


def _local_cluster(settings: Settings):
    key = (settings.workers, settings.memory, settings.tmp_dir or tempfile.gettempdir())
    with _LOCK:
        own = _OWN.get("cluster")
        if own is not None and _OWN["key"] == key and own.usable(settings.workers):
            return own.client
        _close_own()
        _OWN.update(key=key, cluster=OwnCluster(settings.workers, settings.memory,
                                                settings.tmp_dir))
        _close_at_exit()
        return _OWN["cluster"].client


def _log_level() -> int:
    return logging.WARNING if os.environ.get("MRVIZ_VERBOSE") else logging.CRITICAL


def _quiet_logs() -> None:
    """distributed's loggers in this process at :func:`_log_level` (its
    warnings about lost workers and retried connections are not the user's
    business unless ``--verbose``)."""
    logging.getLogger("distributed").setLevel(_log_level())


def _is_own(client) -> bool:
    """Whether ``client`` is of this process's own LocalCluster."""
    own = _OWN.get("cluster")
    return own is not None and client is own.client


def _close_own() -> None:
    """Stop this process's LocalCluster, if it started one."""
    own = _OWN.pop("cluster", None)
    _OWN.pop("key", None)
    if own is not None:
        own.close()


_AT_EXIT: list[bool] = []


def _close_at_exit() -> None:
    if not _AT_EXIT:
        atexit.register(close_all)
        _AT_EXIT.append(True)


def close_all() -> None:
    """Close every client this process connected and its own LocalCluster
    (at exit, or before a test stops the cluster those clients talk to)."""
    _close_own()
    for client in _CONNECTED.values():
        with contextlib.suppress(Exception):
            client.close(timeout=5)
    _CONNECTED.clear()


def _cluster_threads(client) -> int:
    workers = client.scheduler_info().get("workers", {})
    return max(1, sum(int(w.get("nthreads", 1)) for w in workers.values()))


# --------------------------------------------------------------------------- tasks


def _loads(blob: bytes):
    import cloudpickle

    return cloudpickle.loads(blob)


@dataclass(frozen=True)
class _StepsBlob:
    """A job's steps pickled, sent inside every task (when they are small)."""

    blob: bytes


def _steps(steps) -> list:
    """The steps a task was given: the steps future's value, or a blob."""
    return _loads(steps.blob) if isinstance(steps, _StepsBlob) else steps


@dataclass(frozen=True)
class _Caller:
    """The driver's working directory and environment when the job started,
    entered by each task on the engine's own LocalCluster (one thread per
    worker: one task at a time)."""

    cwd: str
    env: dict

    @classmethod
    def here(cls) -> _Caller:
        return cls(os.getcwd(), dict(os.environ))

    def enter(self) -> None:
        os.chdir(self.cwd)
        if os.environ != self.env:
            os.environ.clear()
            os.environ.update(self.env)


def _enter(caller: _Caller | None) -> None:
    if caller is not None:
        caller.enter()


def _file_task(spec: TaskSpec, steps, caller: _Caller | None = None) -> dict:
    """A task of the file shuffle: the local engine's task, its manifest back."""
    _enter(caller)
    try:
        return execute(spec, _steps(steps))
    except InputError as e:  # bad input is not retried
        return {"input_error": str(e)}


@dataclass(frozen=True)
class _BatchSegment:
    """One run of a partition held in memory as a :class:`Batch`."""

    batch: Batch

    @property
    def count(self) -> int:
        return len(self.batch)

    def read(self, value_dtype, start: int = 0, count: int | None = None) -> Batch:
        end = self.count if count is None else start + count
        return self.batch.take(slice(start, end))


@contextlib.contextmanager
def _task_scratch(spec: TaskSpec):
    """A task's scratch directory: under the job's work directory when this
    worker sees it (the driver removes it even after a killed worker), else
    in the worker's temporary directory."""
    import shutil

    root = spec.work_dir if os.path.isdir(spec.work_dir) else None
    path = tempfile.mkdtemp(prefix=f"{spec.kind}-{spec.step}-{spec.task}-", dir=root)
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


def _manifest(stats: dict, ctx: TaskContext, t0: float, c0: float, **extra: Any) -> dict:
    stats["wall"] = time.perf_counter() - t0
    stats["cpu"] = time.process_time() - c0
    return {"stats": stats, "counters": ctx.counters, **extra}


def _memory_map(spec: TaskSpec, steps, prev: tuple | None = None,
                caller: _Caller | None = None) -> tuple[dict, Any]:
    """A map task of the memory shuffle. ``prev`` is the previous step's task
    output this map reads (None for the first step: ``spec.split``). Returns
    (manifest, runs): ``{partition: [Batch, ...] in run order}``, or for a
    map-only step its list of batches."""
    _enter(caller)
    step = _steps(steps)[spec.step]
    t0, c0 = time.perf_counter(), time.process_time()
    stats = new_stats()
    split = spec.split
    if prev is not None:
        batches = prev[1]
        split = BatchSplit(spec.task, spec.nbytes, lambda: iter(batches))
    try:
        with _task_scratch(spec) as scratch:
            ctx = TaskContext(step.name, "map", spec.task, spec.attempt, spec.output_dir,
                              scratch, spec.memory, {})
            if step.map_only:
                out: Any = []
                run_map_only(step, split, ctx, out.append, stats)
            else:
                out = {}
                run_map(step, spec.partitioner, split, ctx,
                        lambda p, _run, b: out.setdefault(p, []).append(b), stats)
    except InputError as e:
        return {"input_error": str(e)}, None
    if prev is None:
        stats["disk_read"] += int(getattr(split, "nbytes", 0))
    if step.map_only:
        return _manifest(stats, ctx, t0, c0, nbytes=sum(b.nbytes for b in out)), out
    sizes = {p: sum(b.nbytes for b in runs) for p, runs in out.items()}
    return _manifest(stats, ctx, t0, c0, sizes=sizes), out


def _pick(map_output: tuple, part: int) -> list[Batch]:
    """Partition ``part``'s runs of one map task's output (memory shuffle)."""
    return map_output[1].get(part, [])


def _memory_reduce(spec: TaskSpec, steps, *parts: list[Batch],
                   caller: _Caller | None = None) -> tuple[dict, list[Batch]]:
    """A reduce task of the memory shuffle over its partition's runs from each
    map task (``parts``, in map-task order); returns (manifest, output batches)."""
    _enter(caller)
    step = _steps(steps)[spec.step]
    t0, c0 = time.perf_counter(), time.process_time()
    stats = new_stats()
    segments = [_BatchSegment(b) for runs in parts for b in runs]
    out: list[Batch] = []
    try:
        with _task_scratch(spec) as scratch:
            ctx = TaskContext(step.name, "reduce", spec.task, spec.attempt, spec.output_dir,
                              scratch, spec.memory, {})
            run_reduce(step, segments, ctx, out.append, stats)
    except InputError as e:
        return {"input_error": str(e)}, []
    return _manifest(stats, ctx, t0, c0, nbytes=sum(b.nbytes for b in out)), out


def _register_sizeof() -> None:
    """Tell Dask a :class:`Batch`'s size (its arrays' bytes; by default Dask
    would count the object's few dozen bytes, never spill held map outputs and
    pause a worker for memory it cannot see). Runs wherever this module is
    imported: in the driver, and in each worker with its first task."""
    try:
        from dask.sizeof import sizeof
    except ImportError:  # the engine says what is missing when it is used
        return

    @sizeof.register(Batch)
    def _batch_nbytes(batch: Batch) -> int:
        return int(batch.nbytes)


_register_sizeof()


def _first(output: tuple) -> dict:
    return output[0]


#: Worker task states in which a task may still run (a cancelled one that was
#: executing runs on until it returns; a ready one may start before the cancel arrives).
_WORKER_LIVE = frozenset({"executing", "long-running", "cancelled", "resumed", "ready",
                          "constrained", "waiting", "fetch", "flight"})
#: Scheduler task states from which a task may still be sent to a worker.
_SCHEDULER_LIVE = frozenset({"waiting", "queued", "no-worker", "processing"})


def _live_on_worker(tag: str, dask_worker=None) -> int:
    """How many of the job ``tag``'s tasks this worker runs or may still run
    (for ``client.run``)."""
    return sum(str(ts.key).startswith(tag) and ts.state in _WORKER_LIVE
               for ts in list(dask_worker.state.tasks.values()))


def _live_on_scheduler(tag: str, dask_scheduler=None) -> int:
    """How many of the job ``tag``'s tasks the scheduler may still send to a
    worker (for ``client.run_on_scheduler``)."""
    return sum(str(key).startswith(tag) and ts.state in _SCHEDULER_LIVE
               for key, ts in list(dask_scheduler.tasks.items()))


# --------------------------------------------------------------------------- driver


class DaskDriver(FileDriver):
    """Runs a job's tasks as futures on a Dask cluster (see the module)."""

    engine_name = "dask"

    def __init__(self, settings: Settings):
        super().__init__(settings)
        self.client = None
        self._tag = ""
        self._steps_key: int | None = None
        self._steps_future = None
        self._pending: list = []
        self._aborted = False
        self._failures = 0
        self._startup = 0.0
        self._caller: _Caller | None = None

    # the job -----------------------------------------------------------------
    def run(self, job: Job):
        """Run ``job``; the report's ``wall`` leaves out connecting to the
        cluster or starting the LocalCluster (``report["dask"]["startup"]``),
        as the Spark engine's leaves out its context."""
        self._tag = f"mrviz-{job.name}-{uuid.uuid4().hex[:8]}"
        check_job_output(job)  # before a cluster starts for nothing
        t = time.perf_counter()
        self.client = dask_client(self.settings)
        self._caller = _Caller.here() if _is_own(self.client) else None
        if self.settings.workers is None:
            self.settings = replace(self.settings, workers=_cluster_threads(self.client))
        self._startup = time.perf_counter() - t
        result = super().run(job)
        s = self.settings
        result.report["dask"] = {
            "scheduler": self.client.scheduler.address,
            "shuffle": s.dask_shuffle,
            "threads": s.workers,
            "startup": round(self._startup, 6),
            "failed_attempts": self._failures,
        }
        return result

    def _run_steps(self, job: Job, work: str, output_tmp: str):
        self._check_visible(work)
        if self.settings.dask_shuffle == "memory":
            return self._run_steps_in_memory(job, work, output_tmp)
        return super()._run_steps(job, work, output_tmp)

    def _check_visible(self, work: str) -> None:
        """The file shuffle needs the job's work directory on every worker."""
        if self.settings.dask_shuffle != "file":
            return
        # (a worker that does not answer is gone and runs no task)
        seen = self.client.run(os.path.isdir, work, on_error="ignore")
        blind = sorted(addr for addr, ok in seen.items() if not ok)
        if blind:
            raise InputError(
                f"{os.path.dirname(work)}: not visible on Dask worker {blind[0]}"
                f"{f' and {len(blind) - 1} more' if len(blind) > 1 else ''}; set "
                "MRVIZ_TMPDIR to a directory every worker shares, or use --dask-shuffle memory")

    def close(self) -> None:
        """After a failed or interrupted job: cancel its futures, and before
        the driver removes the work directory, stop the tasks that still write
        into it (this process's own LocalCluster is stopped; on any other
        cluster, where a cancelled task runs on, the driver waits for them)."""
        if self._aborted and self.client is not None:
            with contextlib.suppress(Exception):
                self.client.cancel(self._pending, force=True)
            if _is_own(self.client):
                with _LOCK:
                    _close_own()
            else:
                self._wait_for_running()
        self._pending = []
        self._steps_future, self._steps_key = None, None

    def _wait_for_running(self) -> None:
        # the cancel reaches the scheduler and the workers asynchronously: a
        # queued task can still start after one empty look, so two in a row,
        # of the scheduler's states and the workers' both, are needed
        end = time.monotonic() + float(os.environ.get("MRVIZ_DASK_DRAIN_WAIT", DRAIN_WAIT))
        clean = 0
        with contextlib.suppress(Exception):
            while time.monotonic() < end:
                queued = self.client.run_on_scheduler(_live_on_scheduler, self._tag)
                running = self.client.run(_live_on_worker, self._tag, on_error="ignore")
                clean = clean + 1 if not queued and not any(running.values()) else 0
                if clean >= 2:
                    return
                time.sleep(0.05)

    # tasks -------------------------------------------------------------------
    def _steps_on_cluster(self, steps):
        """What the tasks are given as the steps: their pickle inside every
        task when it is small (most jobs: a few KiB), else one future that
        every worker holds (unpickled once per worker; recomputable from its
        bytes). Not a future on one worker: the scheduler would then run every
        task there, for locality, until work stealing moved some."""
        if self._steps_key != id(steps):
            import cloudpickle

            blob = cloudpickle.dumps(steps)
            if len(blob) <= EMBED_STEPS_BYTES:
                self._steps_future = _StepsBlob(blob)
            else:
                self._steps_future = self.client.submit(
                    _loads, blob, key=f"{self._tag}-steps", pure=False)
                self.client.replicate([self._steps_future])
            self._steps_key = id(steps)
        return self._steps_future

    def _key(self, spec: TaskSpec) -> str:
        return f"{self._tag}-s{spec.step}-{spec.kind}-{spec.task}-a{spec.attempt}"

    def run_tasks(self, specs: list[TaskSpec], steps, phase) -> list[dict]:
        """The file shuffle's tasks of one phase; returns their manifests."""
        steps_f = self._steps_on_cluster(steps)

        def submit(batch: list[TaskSpec]) -> list[tuple]:
            futures = self.client.map(_file_task, batch, steps=steps_f, caller=self._caller,
                                      key=[self._key(s) for s in batch], pure=False)
            return [(f, None) for f in futures]

        manifests, _ = self._run_phase(specs, submit, phase)
        return manifests

    def _run_phase(self, specs: list[TaskSpec], submit, phase) -> tuple[list[dict], list]:
        """Run one phase's tasks to completion. ``submit(specs)`` returns, per
        spec, (the future of its manifest, the future of its held output or
        None). A failed task is resubmitted with its next attempt number until
        ``max_attempts``; returns the manifests and held futures in spec order."""
        from distributed import as_completed

        max_attempts = self.settings.max_attempts
        manifests: dict[int, dict] = {}
        held: dict[int, Any] = {}
        owner: dict[Any, tuple[TaskSpec, Any]] = {}

        def launch(batch: list[TaskSpec]) -> None:
            batch = [replace(s) for s in batch]
            phase.attempts += len(batch)
            for spec, (mf, hf) in zip(batch, submit(batch), strict=True):
                owner[mf] = (spec, hf)
                self._pending.append(mf)
                if hf is not None:
                    self._pending.append(hf)
                done.add(mf)

        done = as_completed(loop=self.client.loop)
        try:
            launch(specs)
            for fut in done:
                spec, hf = owner.pop(fut)
                try:
                    manifest = fut.result()
                except Exception as e:  # noqa: BLE001 - the task's own error, retried
                    why = _why(e)
                    self._failures += 1
                    if os.environ.get("MRVIZ_DEBUG"):
                        print(f"{spec.name} attempt {spec.attempt}: {why}")
                    if spec.attempt >= max_attempts:
                        raise JobFailed(f"{spec.name} failed after {spec.attempt} attempts: "
                                        f"{why}", task=spec.name, attempts=spec.attempt,
                                        detail=str(e)) from None
                    spec.attempt += 1
                    launch([spec])
                    continue
                if "input_error" in manifest:
                    raise InputError(manifest["input_error"])
                manifests[spec.task], held[spec.task] = manifest, hf
                self.progress.task_done(spec.nbytes)
        except BaseException:
            self._aborted = True
            raise
        self._pending = [f for f in self._pending if f.status == "pending"]
        return [manifests[s.task] for s in specs], [held[s.task] for s in specs]

    # the memory shuffle --------------------------------------------------------
    def _run_steps_in_memory(self, job: Job, work: str, output_tmp: str):
        """The steps of ``job`` with map outputs held by Dask (see the module)."""
        from mrviz.engines.report import StepReport

        s = self.settings
        steps = job.steps
        steps_f = self._steps_on_cluster(steps)
        reports: list[StepReport] = []
        inputs: list = []  # futures of the previous step's task outputs
        sizes: list[int] = []  # their bytes
        input_bytes = job.source.nbytes
        splits: list = []
        for i, step in enumerate(steps):
            plan = PlanInfo(input_bytes, s.workers, s.memory, s.reducers, s.split_bytes)
            if i == 0:
                splits = job.source.splits(plan)
                sizes = [int(getattr(sp, "nbytes", 0)) for sp in splits]
            partitioner = None if step.map_only else step.partitioner(plan)
            count = len(splits) if i == 0 else len(inputs)
            rep = StepReport(step.name, count,
                             0 if partitioner is None else partitioner.num_partitions)
            reports.append(rep)
            specs = [TaskSpec("map", i, k, work, output_tmp, s.memory, partitioner=partitioner,
                              split=splits[k] if i == 0 else None, nbytes=sizes[k])
                     for k in range(count)]
            by_task = dict(enumerate(inputs))

            def submit_maps(batch, by_task=by_task):
                out = []
                for spec in batch:
                    hf = self.client.submit(_memory_map, spec, steps_f, by_task.get(spec.task),
                                            caller=self._caller, key=self._key(spec),
                                            pure=False)
                    out.append((self.client.submit(_first, hf, key=self._key(spec) + "-m"),
                                hf))
                return out

            t = time.perf_counter()
            self.progress.start(f"{step.name} map", sum(sizes), len(specs))
            manifests, outputs = self._run_phase(specs, submit_maps, rep.map)
            self.progress.finish()
            rep.map.wall = time.perf_counter() - t
            self._absorb(manifests, rep.map)
            inputs = []  # the previous step's outputs: read by now
            if partitioner is None:
                inputs, sizes = outputs, [int(m["nbytes"]) for m in manifests]
            else:
                inputs, sizes = self._reduce_in_memory(i, step, partitioner, specs, manifests,
                                                       outputs, steps_f, work, output_tmp, rep)
            input_bytes = sum(sizes)
        outputs = []
        if job.collect:
            last = steps[-1]
            if last.out_dtype is None:
                raise ValueError(f"job {job.name!r}: collect needs the last step's out_dtype")
            for _, batches in self.client.gather(inputs):
                outputs.append(Batch.concat(batches, last.out_dtype))
        return outputs, reports

    def _reduce_in_memory(self, i, step, partitioner, map_specs, manifests, map_outputs,
                          steps_f, work, output_tmp, rep) -> tuple[list, list[int]]:
        s = self.settings
        nparts = partitioner.num_partitions
        # one pick per (map, partition) that has records, in map-task order
        picks: list[list] = [[] for _ in range(nparts)]
        nbytes = [0] * nparts
        for spec, m, hf in zip(map_specs, manifests, map_outputs, strict=True):
            for p, n in sorted(m["sizes"].items()):
                picks[p].append(self.client.submit(
                    _pick, hf, p, key=f"{self._key(spec)}-p{p}", pure=False))
                nbytes[p] += int(n)
        # only the picks are wanted now: Dask frees each map output once its
        # picks (views of its arrays) exist, and keeps its task to recompute
        # them should a worker holding them be lost
        map_outputs.clear()
        rspecs = [TaskSpec("reduce", i, p, work, output_tmp, s.memory, maps=len(map_specs),
                           nbytes=nbytes[p]) for p in range(nparts)]

        def submit_reduces(batch):
            out = []
            for spec in batch:
                hf = self.client.submit(_memory_reduce, spec, steps_f, *picks[spec.task],
                                        caller=self._caller, key=self._key(spec), pure=False)
                out.append((self.client.submit(_first, hf, key=self._key(spec) + "-m"), hf))
            return out

        t = time.perf_counter()
        self.progress.start(f"{step.name} reduce", sum(nbytes), len(rspecs))
        manifests, outputs = self._run_phase(rspecs, submit_reduces, rep.reduce)
        self.progress.finish()
        rep.reduce.wall = time.perf_counter() - t
        self._absorb(manifests, rep.reduce)
        return outputs, [int(m["nbytes"]) for m in manifests]


def _why(e: BaseException) -> str:
    """A failed task's error as one line (a lost scheduler said as such)."""
    from distributed.client import FutureCancelledError

    if isinstance(e, FutureCancelledError):
        return f"the Dask cluster cancelled the task ({describe(e)})"
    return describe(e)
