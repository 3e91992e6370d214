"""The Spark engine: the same steps on PySpark's RDD API.

Per step: ``mapPartitionsWithIndex`` over the splits (one split per RDD
partition) runs the shared map task (:func:`mrviz.engines.tasks.run_map`) and
yields one record per (map task, partition, run) holding the run's key and value
bytes; ``partitionBy`` with the identity function sends record ``p`` to reducer
``p``; ``mapPartitionsWithIndex`` orders a partition's runs by (map task, run)
and runs the shared reduce task. A step's reduce output records are the next
step's map input, so a chain of steps is one Spark job. Outputs therefore match
the file-based engines byte for byte.

Task retries are Spark's (``local[N,F]`` or ``spark.task.maxFailures``).
Counters travel in an accumulator; progress comes from the status tracker.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import replace

import numpy as np

from mrviz.engines.outputs import (
    check_free_space,
    check_job_output,
    finish_report,
    make_output_tmp,
    publish_output,
)
from mrviz.engines.progress import Progress
from mrviz.engines.report import JobResult, StepReport, new_stats
from mrviz.engines.settings import Settings
from mrviz.engines.tasks import (
    FileSegment,
    MemorySegment,
    run_map,
    run_map_only,
    run_reduce,
    write_batch,
)
from mrviz.errors import InputError, JobFailed
from mrviz.io.atomic import remove
from mrviz.job import Batch, BatchSplit, Job, PlanInfo, TaskContext

_LOCK = threading.Lock()

#: Seconds a cluster job waits without any executor before it fails.
EXECUTOR_WAIT = 30.0
_STOP_AT_EXIT: list = []


def _stop_active_context() -> None:
    from pyspark import SparkContext

    sc = SparkContext._active_spark_context
    if sc is not None:
        with contextlib.suppress(Exception):
            sc.stop()


def spark_context(settings: Settings):
    """The process's SparkContext for ``settings.spark_master`` (created once)."""
    import warnings

    # pyspark's note about the pandas version, whenever it imports its test utils
    warnings.filterwarnings("ignore", message="PySpark does not yet fully support pandas",
                            category=FutureWarning)
    try:
        from pyspark import SparkConf, SparkContext
    except ImportError:
        raise InputError(
            "--engine spark needs pyspark: pip install 'mrviz[spark]'"
        ) from None
    master = (settings.spark_master or os.environ.get("MRVIZ_SPARK_MASTER")
              or f"local[{settings.workers},{settings.max_attempts}]")
    local_dir = settings.tmp_dir or tempfile.gettempdir()
    with _LOCK:
        sc = SparkContext._active_spark_context
        if sc is not None and sc.master == master and \
                sc.getConf().get("spark.local.dir") == local_dir:
            return sc
        if sc is not None:
            sc.stop()
        check_master_reachable(master)
        os.environ.setdefault("PYSPARK_PYTHON", sys.executable)
        os.environ.setdefault("PYSPARK_DRIVER_PYTHON", sys.executable)
        conf = (
            SparkConf()
            .setMaster(master)
            .setAppName("mrviz")
            .set("spark.ui.enabled", "false")
            .set("spark.ui.showConsoleProgress", "false")
            .set("spark.python.worker.reuse", "true")
            .set("spark.task.maxFailures", str(settings.max_attempts))
            .set("spark.driver.host", os.environ.get("SPARK_DRIVER_HOST", "127.0.0.1"))
            .set("spark.driver.bindAddress", os.environ.get("SPARK_DRIVER_BIND", "127.0.0.1"))
            .set("spark.executorEnv.PYSPARK_PYTHON", sys.executable)
            .set("spark.driver.memory", os.environ.get("MRVIZ_SPARK_DRIVER_MEMORY", "2g"))
            .set("spark.executor.memory", os.environ.get("MRVIZ_SPARK_EXECUTOR_MEMORY", "2g"))
            # shuffle files and spills follow $MRVIZ_TMPDIR (a cluster's workers
            # use their own SPARK_LOCAL_DIRS)
            .set("spark.local.dir", local_dir)
            .set("spark.driver.extraJavaOptions", _log_options())
            # a master that went away: fail in seconds, not after minutes of retries
            .set("spark.deploy.maxExecutorRetries", "2")
        )
        numba_cache = os.environ.get("NUMBA_CACHE_DIR")
        if numba_cache:
            conf.set("spark.executorEnv.NUMBA_CACHE_DIR", numba_cache)
        try:
            with _jvm_stderr_quiet():
                sc = SparkContext(conf=conf)
        except Exception as e:  # noqa: BLE001 - no JVM, bad conf: one line
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise InputError(f"Spark did not start on {master}: {first} (is Java 17 "
                             "installed? --verbose shows Spark's own log)") from None
        sc.setLogLevel("WARN" if os.environ.get("MRVIZ_VERBOSE") else "OFF")
        if not _STOP_AT_EXIT:
            import atexit

            # stopped cleanly, Spark removes its directories under spark.local.dir
            atexit.register(_stop_active_context)
            _STOP_AT_EXIT.append(True)
        return sc


def start_gateway() -> None:
    """Start the driver JVM (Spark's py4j gateway) now, with this process's
    own standard streams and the launch-time settings :func:`spark_context`
    would give it, so that every later SparkContext of this process runs in
    it (the warm server's Spark host does this before it takes commands: the
    JVM then never holds a command's terminal or pipes)."""
    from pyspark import SparkConf, SparkContext

    conf = (SparkConf(loadDefaults=False)
            .set("spark.driver.memory", os.environ.get("MRVIZ_SPARK_DRIVER_MEMORY", "2g"))
            .set("spark.driver.extraJavaOptions", _log_options()))
    with _LOCK, _jvm_stderr_quiet():
        SparkContext._ensure_initialized(conf=conf)


@contextlib.contextmanager
def _jvm_stderr_quiet():
    """The driver JVM starts with its standard error on /dev/null (it prints
    start-up notes before any log configuration applies; with its log off it
    has nothing else to say), unless ``MRVIZ_VERBOSE`` is set."""
    if os.environ.get("MRVIZ_VERBOSE"):
        yield
        return
    sys.stderr.flush()
    saved = os.dup(2)
    null = os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, 2)
    try:
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(null)


def _log_options() -> str:
    """JVM options: Spark's log through mrviz's log4j2 configuration (silent
    unless ``MRVIZ_VERBOSE`` is set, as ``--verbose`` does)."""
    conf = os.path.join(os.path.dirname(os.path.abspath(__file__)), "log4j2.properties")
    level = "warn" if os.environ.get("MRVIZ_VERBOSE") else "off"
    return f"-Dlog4j2.configurationFile=file:{conf} -Dmrviz.log.level={level}"


def check_master_reachable(master: str, timeout: float = 3.0) -> None:
    """Raise :class:`InputError` naming the master when a ``spark://HOST:PORT``
    master does not accept connections (else Spark retries for a minute)."""
    import socket

    if not master.startswith("spark://"):
        return
    for hostport in master[len("spark://"):].split(","):
        host, _, port = hostport.rpartition(":")
        try:
            with socket.create_connection((host, int(port)), timeout=timeout):
                return
        except (OSError, ValueError) as e:
            why = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
    raise InputError(f"--spark-master {master}: cannot connect ({why})")


# --------------------------------------------------------------------------- accumulator


def _merge_stats(a: dict, b: dict) -> dict:
    for key, val in b.items():
        if key not in a:
            a[key] = val
        elif key.endswith("/start"):
            a[key] = min(a[key], val)
        elif key.endswith("/end"):
            a[key] = max(a[key], val)
        else:
            a[key] += val
    return a


def _accumulator_param():
    from pyspark.accumulators import AccumulatorParam

    class DictParam(AccumulatorParam):
        def zero(self, value):
            return {}

        def addInPlace(self, a, b):
            return _merge_stats(a, b)

    return DictParam()


def _task_record(prefix: str, stats: dict, counters: dict, start: float) -> dict:
    out = {f"{prefix}/{k}": v for k, v in stats.items()}
    out[f"{prefix}/tasks"] = 1
    out[f"{prefix}/start"] = start
    out[f"{prefix}/end"] = time.time()
    for k, v in counters.items():
        out[f"counter/{k}"] = v
    return out


# --------------------------------------------------------------------------- task functions


def _scratch(root: str | None) -> str:
    # under the job's own scratch directory when this executor shares the
    # driver's disk (the driver removes it even after a killed executor),
    # else in this machine's temporary directory
    return tempfile.mkdtemp(prefix="mrviz-task-", dir=root if root and os.path.isdir(root)
                            else None)


def _enter(cwd: str) -> None:
    """A task runs in the driver's working directory where this machine has it
    (relative paths in splits and outputs mean what they meant to the caller;
    a reused Python worker may have been started elsewhere)."""
    if os.getcwd() != cwd and os.path.isdir(cwd):
        os.chdir(cwd)


class _MapTask:
    """``mapPartitionsWithIndex`` function of a step's map side."""

    def __init__(self, steps, i, partitioner, settings: Settings, output_dir, acc, first):
        self.steps, self.i, self.partitioner = steps, i, partitioner
        self.memory, self.output_dir, self.acc, self.first = (
            settings.memory, output_dir, acc, first)
        self.tmp_root = settings.tmp_dir
        self.cwd = os.getcwd()

    def __call__(self, index: int, records):
        from pyspark import TaskContext as SparkTaskContext

        _enter(self.cwd)
        step = self.steps[self.i]
        start, t0, c0 = time.time(), time.perf_counter(), time.process_time()
        if self.first:
            records = iter(records)
            split = next(records)
            # drain the input: a PySpark worker whose input stream is left
            # unread is not reused, and every task would pay for a new Python
            # process (imports, numba cache loads, fresh memory)
            for _ in records:
                pass
            map_index = split.index
        else:
            prev = self.steps[self.i - 1]
            rows = sorted((rec for _part, rec in records), key=lambda r: r[0])
            nbytes = sum(len(r[2]) + len(r[3]) for r in rows)
            split = BatchSplit(index, nbytes, _RecordLoader(rows, prev.out_dtype))
            map_index = index
        stats = new_stats()
        scratch = _scratch(self.tmp_root)
        tc = SparkTaskContext.get()
        attempt = tc.attemptNumber() + 1 if tc is not None else 1
        ctx = TaskContext(step.name, "map", map_index, attempt, self.output_dir, scratch,
                          self.memory, {})
        out: list = []

        def sink(p: int, run: int, batch: Batch) -> None:
            out.append((p, (map_index, run, len(batch), batch.keys.tobytes(),
                            np.ascontiguousarray(batch.values).tobytes())))

        try:
            if step.map_only:  # the map's batches are the step's output, keyed by map task
                def emit(batch: Batch) -> None:
                    out.append((index, (len(out), len(batch), batch.keys.tobytes(),
                                        np.ascontiguousarray(batch.values).tobytes())))

                run_map_only(step, split, ctx, emit, stats)
            else:
                run_map(step, self.partitioner, split, ctx, sink, stats)
        finally:
            shutil.rmtree(scratch, ignore_errors=True)
        if self.first:
            stats["disk_read"] += int(getattr(split, "nbytes", 0))
        stats["wall"] = time.perf_counter() - t0
        stats["cpu"] = time.process_time() - c0
        self.acc.add(_task_record(f"{self.i}/map", stats, ctx.counters, start))
        return iter(out)


class _RecordLoader:
    def __init__(self, rows, dtype):
        self.rows, self.dtype = rows, dtype

    def __call__(self):
        for _seq, n, kb, vb in self.rows:
            yield MemorySegment(kb, vb, n).read(self.dtype)


class _ReduceTask:
    """``mapPartitionsWithIndex`` function of a step's reduce side."""

    def __init__(self, steps, i, settings: Settings, output_dir, acc):
        self.steps, self.i, self.memory, self.output_dir, self.acc = (
            steps, i, settings.memory, output_dir, acc)
        self.tmp_root = settings.tmp_dir
        self.cwd = os.getcwd()

    def __call__(self, part: int, records):
        from pyspark import TaskContext as SparkTaskContext

        _enter(self.cwd)
        step = self.steps[self.i]
        start, t0, c0 = time.time(), time.perf_counter(), time.process_time()
        stats = new_stats()
        scratch = _scratch(self.tmp_root)
        try:
            segments = self._gather(records, step.value_dtype, scratch, stats)
            tc = SparkTaskContext.get()
            attempt = tc.attemptNumber() + 1 if tc is not None else 1
            ctx = TaskContext(step.name, "reduce", part, attempt, self.output_dir, scratch,
                              self.memory, {})
            out: list = []

            def emit(batch: Batch) -> None:
                out.append((len(out), len(batch), batch.keys.tobytes(),
                            np.ascontiguousarray(batch.values).tobytes()))

            run_reduce(step, segments, ctx, emit, stats)
        finally:
            shutil.rmtree(scratch, ignore_errors=True)
        stats["wall"] = time.perf_counter() - t0
        stats["cpu"] = time.process_time() - c0
        self.acc.add(_task_record(f"{self.i}/reduce", stats, ctx.counters, start))
        return iter([(part, rec) for rec in out])

    def _gather(self, records, dtype, scratch: str, stats: dict) -> list:
        """The partition's runs in (map task, run) order; spilled to a scratch
        file beyond half the task budget."""
        t = time.perf_counter()
        held: list = []
        size = 0
        f = None
        path = os.path.join(scratch, "fetched.bin")
        for _p, (m, run, n, kb, vb) in records:
            if f is None and size + len(kb) + len(vb) > self.memory // 2:
                f = open(path, "wb")
                kept = []
                for key, seg in held:
                    ko, vo = write_batch(f, seg.read(dtype))
                    stats["disk_written"] += seg.count * (8 + dtype.itemsize)
                    kept.append((key, FileSegment(path, ko, vo, seg.count)))
                held = kept
            if f is not None:
                ko, vo = f.tell(), f.tell() + len(kb)
                f.write(kb)
                f.write(vb)
                stats["disk_written"] += len(kb) + len(vb)
                held.append(((m, run), FileSegment(path, ko, vo, n)))
            else:
                held.append(((m, run), MemorySegment(kb, vb, n)))
            size += len(kb) + len(vb)
        if f is not None:
            f.close()
            stats["spilled_bytes"] += size
        held.sort(key=lambda x: x[0])
        stats["fetch_time"] += time.perf_counter() - t
        return [seg for _, seg in held]


def _identity(p: int) -> int:
    return p


# --------------------------------------------------------------------------- driver


class SparkDriver:
    """Runs a job on PySpark (``local[N]`` or a cluster master URL)."""

    engine_name = "spark"

    def __init__(self, settings: Settings):
        self.settings = settings

    def run(self, job: Job) -> JobResult:
        s = self.settings
        check_job_output(job)
        check_free_space(job, s)
        t_ctx = time.perf_counter()
        sc = spark_context(s)
        t0 = time.perf_counter()
        output_tmp = make_output_tmp(job, s.tmp_dir)
        # tasks' scratch directories go under the job's own, removed at the end
        # (a SIGKILLed executor cannot remove its own)
        work = tempfile.mkdtemp(prefix=f"mrviz-{job.name}-", dir=s.tmp_dir)
        ts = replace(s, tmp_dir=work)
        acc = sc.accumulator({}, _accumulator_param())
        group = f"mrviz-{job.name}-{uuid.uuid4().hex[:8]}"
        sc.setJobGroup(group, f"mrviz {job.name}")
        progress = Progress(s.progress)
        stop = threading.Event()
        self._lost: str | None = None
        self._attempts: dict[tuple[int, int], int] = {}
        watcher = threading.Thread(target=self._watch, args=(sc, group, progress, stop),
                                   daemon=True)
        ok = False
        reports: list[StepReport] = []
        try:
            watcher.start()
            plan = PlanInfo(job.source.nbytes, s.workers, s.memory, s.reducers, s.split_bytes)
            splits = job.source.splits(plan)
            rdd = sc.parallelize(splits, max(1, len(splits)))
            input_bytes = job.source.nbytes
            maps = len(splits)
            for i, step in enumerate(job.steps):
                plan = PlanInfo(input_bytes, s.workers, s.memory, s.reducers, s.split_bytes)
                partitioner = None if step.map_only else step.partitioner(plan)
                P = 0 if partitioner is None else partitioner.num_partitions
                reports.append(StepReport(step.name, maps, P))
                rdd = rdd.mapPartitionsWithIndex(
                    _MapTask(job.steps, i, partitioner, ts, output_tmp, acc, first=i == 0))
                if partitioner is not None:  # a map-only step's map output is its output
                    shuffled = rdd.partitionBy(P, _identity)
                    rdd = shuffled.mapPartitionsWithIndex(
                        _ReduceTask(job.steps, i, ts, output_tmp, acc))
                    maps = P
                if i + 1 < len(job.steps):
                    # the next step plans from this step's output size, as on the
                    # file engines, so both choose the same partitioner
                    from pyspark import StorageLevel

                    rdd = rdd.persist(StorageLevel.MEMORY_AND_DISK)
                    try:
                        input_bytes = int(rdd.map(_record_bytes).sum())
                    except Exception as e:
                        raise self._failure(e) from None
            try:
                if job.collect:
                    rows = rdd.collect()
                else:
                    rdd.foreachPartition(_drain)
                    rows = []
            except Exception as e:  # Py4JJavaError and friends
                raise self._failure(e) from None
            self._poll(sc, group)
            counters, outputs = self._finish(job, acc.value, reports, rows)
            result = JobResult(outputs, counters, {}, job.output)
            publish_output(job, output_tmp, result, counters)
            ok = True
        finally:
            stop.set()
            watcher.join()
            if not ok:  # failed or interrupted: stop what still runs of it
                with contextlib.suppress(Exception):
                    sc.cancelJobGroup(group)
            progress.finish() if progress.enabled else None
            sc.setLocalProperty("spark.jobGroup.id", None)
            shutil.rmtree(work, ignore_errors=True)
            if not ok or not job.output:
                remove(output_tmp)
        return finish_report(result, job, "spark", s, reports, counters,
                             time.perf_counter() - t0, None, spark_master=sc.master,
                             spark_startup=round(t0 - t_ctx, 6), spark_retries=self._retries())

    def _failure(self, e: Exception) -> JobFailed:
        return JobFailed(self._lost or _task_error(e), detail=str(e))

    def _finish(self, job: Job, acc: dict, reports: list[StepReport], rows):
        counters: dict[str, float] = {}
        for key, val in acc.items():
            if key.startswith("counter/"):
                counters[key[8:]] = val
        for i, rep in enumerate(reports):
            for phase_name in ("map", "reduce"):
                phase = getattr(rep, phase_name)
                prefix = f"{i}/{phase_name}/"
                for key, val in acc.items():
                    if key.startswith(prefix):
                        name = key[len(prefix):]
                        if name in phase.counters:
                            phase.counters[name] += val
                phase.tasks = int(acc.get(prefix + "tasks", 0))
                phase.attempts = phase.tasks
                if phase.tasks:
                    phase.task_wall = [phase.counters["wall"] / phase.tasks] * phase.tasks
                if prefix + "start" in acc:
                    phase.wall = acc[prefix + "end"] - acc[prefix + "start"]
        outputs = []
        if job.collect:
            dtype = job.steps[-1].out_dtype
            by_part: dict[int, list] = {}
            for part, (seq, n, kb, vb) in rows:
                by_part.setdefault(part, []).append((seq, MemorySegment(kb, vb, n).read(dtype)))
            for p in range(reports[-1].reducers or reports[-1].maps):
                parts = [b for _, b in sorted(by_part.get(p, []), key=lambda x: x[0])]
                outputs.append(Batch.concat(parts, dtype))
        return counters, outputs

    def _watch(self, sc, group: str, progress: Progress, stop: threading.Event) -> None:
        """Progress, attempts, and the executors of a cluster: when none is left
        for :data:`EXECUTOR_WAIT` seconds the job is cancelled (Spark itself
        would wait for new workers forever)."""
        progress.start("spark", 1000, 0)
        remote = not sc.master.startswith("local")
        wait = float(os.environ.get("MRVIZ_SPARK_EXECUTOR_WAIT", EXECUTOR_WAIT))
        seen, had = time.monotonic(), False  # executors starting: four times as long
        while not stop.wait(0.25):
            try:
                total, done = self._poll(sc, group)
                if total:
                    progress.tasks = total
                    progress.set_fraction(done / total, done)
                if remote:
                    if sc._jsc.sc().getExecutorMemoryStatus().size() > 1:  # + the driver
                        seen, had = time.monotonic(), True
                    elif time.monotonic() - seen > (wait if had else 4 * wait) \
                            and self._lost is None:
                        self._lost = (f"no Spark executor for {wait:.0f} s: the workers of "
                                      f"{sc.master} are gone")
                        sc.cancelJobGroup(group)
            except Exception:  # noqa: BLE001 - watching must never fail a job
                pass

    def _poll(self, sc, group: str) -> tuple[int, int]:
        """(tasks, completed tasks) of the job group; records failed task
        attempts per stage attempt in ``self._attempts``."""
        tracker = sc.statusTracker()
        total = done = 0
        for job_id in tracker.getJobIdsForGroup(group):
            info = tracker.getJobInfo(job_id)
            if info is None:
                continue
            for sid in info.stageIds:
                st = tracker.getStageInfo(sid)
                if st is not None:
                    total += st.numTasks
                    done += st.numCompletedTasks
                    key = (sid, st.currentAttemptId)
                    self._attempts[key] = max(self._attempts.get(key, 0), st.numFailedTasks)
        return total, done

    def _retries(self) -> dict:
        """Failed task attempts (killed executors included) and re-run stage
        attempts (lost shuffle output), as far as the status tracker saw them."""
        return {"failed_task_attempts": sum(self._attempts.values()),
                "stage_reattempts": sum(1 for (_sid, a) in self._attempts if a > 0)}


def _record_bytes(row) -> int:
    return len(row[1][2]) + len(row[1][3])


def _drain(it) -> None:
    for _ in it:
        pass


def _task_error(e: Exception) -> str:
    """The task's own error message out of a Py4J/Spark exception."""
    text = str(e)
    for line in text.splitlines():
        line = line.strip()
        if line.startswith(("mrviz.errors.", "ValueError", "RuntimeError", "TypeError",
                            "OSError", "KeyError", "Exception", "ZeroDivisionError")):
            return line
    lines = [ln for ln in text.splitlines() if ln.strip()]
    for ln in lines:
        if "Error:" in ln and "py4j" not in ln.lower():
            return ln.strip()
    return lines[0] if lines else repr(e)


__all__ = ["SparkDriver", "spark_context", "start_gateway"]
