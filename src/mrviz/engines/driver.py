"""The driver of the file-based engines (inline and local).

It plans each step (splits, partitioner), runs its map tasks, then its reduce
tasks, chains a step's reduce outputs into the next step's splits, and
publishes the job's output when every task succeeded. How tasks run is the
subclass's business: :class:`InlineDriver` runs them here, one after another;
:class:`mrviz.engines.local.LocalDriver` sends them to a process pool.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from typing import Any

from mrviz.engines.localfs import (
    FileBatchLoader,
    TaskSpec,
    execute,
    partition_sizes,
    read_index,
    reduce_output_paths,
)
from mrviz.engines.memory import PeakRSS
from mrviz.engines.progress import Progress
from mrviz.engines.report import JobResult, StepReport, build_report
from mrviz.engines.settings import Settings
from mrviz.io.atomic import remove, temp_name
from mrviz.job import BatchSplit, Job, PlanInfo


class FileDriver:
    """Runs a job with map outputs in local files; subclasses run the tasks."""

    engine_name = "file"

    def __init__(self, settings: Settings):
        self.settings = settings
        self.progress = Progress(settings.progress)
        self.counters: dict[str, float] = {}

    # subclasses ------------------------------------------------------------
    def run_tasks(self, specs: list[TaskSpec], steps, phase) -> list[dict]:
        raise NotImplementedError

    def close(self) -> None:
        pass

    # driver ----------------------------------------------------------------
    def run(self, job: Job) -> JobResult:
        s = self.settings
        t0 = time.perf_counter()
        base = s.tmp_dir or None
        work = tempfile.mkdtemp(prefix=f"mrviz-{job.name}-", dir=base)
        output_tmp = temp_name(job.output) if job.output else os.path.join(work, "output")
        os.makedirs(output_tmp)
        reports: list[StepReport] = []
        ok = False
        try:
            with PeakRSS() as peak:
                outputs, report_steps = self._run_steps(job, work, output_tmp)
                reports = report_steps
                result = JobResult(outputs, dict(self.counters), {}, job.output)
                if job.output:
                    t = time.perf_counter()
                    if job.publish is not None:
                        job.publish(output_tmp, job.output, result)
                        remove(output_tmp)
                    else:
                        from mrviz.io.atomic import publish

                        publish(output_tmp, job.output)
                    self.counters["publish_time"] = time.perf_counter() - t
            ok = True
        finally:
            self.close()
            shutil.rmtree(work, ignore_errors=True)
            if not ok:
                remove(output_tmp)
        result.counters = dict(self.counters)
        result.report = build_report(job.name, self.engine_name, s.to_dict(), reports,
                                     self.counters, time.perf_counter() - t0,
                                     peak.value or None)
        return result

    def _run_steps(self, job: Job, work: str, output_tmp: str):
        s = self.settings
        steps = job.steps
        reports: list[StepReport] = []
        splits: list[Any] = []
        input_bytes = job.source.nbytes
        for i, step in enumerate(steps):
            os.makedirs(os.path.join(work, f"step{i:02d}"))
            plan = PlanInfo(input_bytes, s.workers, s.memory, s.reducers, s.split_bytes)
            if i == 0:
                splits = job.source.splits(plan)
            partitioner = step.partitioner(plan)
            rep = StepReport(step.name, len(splits), partitioner.num_partitions)
            reports.append(rep)
            # map phase
            specs = [
                TaskSpec("map", i, k, work, output_tmp, s.memory, partitioner=partitioner,
                         split=sp, nbytes=int(getattr(sp, "nbytes", 0)))
                for k, sp in enumerate(splits)
            ]
            t = time.perf_counter()
            self.progress.start(f"{step.name} map", sum(x.nbytes for x in specs), len(specs))
            results = self.run_tasks(specs, steps, rep.map)
            self.progress.finish()
            rep.map.wall = time.perf_counter() - t
            self._absorb(results, rep.map)
            # reduce phase
            sizes = partition_sizes(work, i, len(specs), partitioner.num_partitions,
                                    step.value_dtype)
            rspecs = [
                TaskSpec("reduce", i, p, work, output_tmp, s.memory, maps=len(specs),
                         nbytes=int(sizes[p]))
                for p in range(partitioner.num_partitions)
            ]
            t = time.perf_counter()
            self.progress.start(f"{step.name} reduce", int(sizes.sum()), len(rspecs))
            results = self.run_tasks(rspecs, steps, rep.reduce)
            self.progress.finish()
            rep.reduce.wall = time.perf_counter() - t
            self._absorb(results, rep.reduce)
            # chain: this step's reduce outputs are the next step's splits
            dtype = step.out_dtype
            splits = []
            input_bytes = 0
            for p in range(partitioner.num_partitions):
                data, index = reduce_output_paths(work, i, p)
                nbytes = os.path.getsize(data)
                input_bytes += nbytes
                if dtype is not None:
                    splits.append(BatchSplit(p, nbytes, FileBatchLoader(data, index, dtype)))
        outputs = []
        if job.collect:
            last = steps[-1]
            if last.out_dtype is None:
                raise ValueError(f"job {job.name!r}: collect needs the last step's out_dtype")
            from mrviz.job import Batch

            for sp in splits:
                outputs.append(Batch.concat(list(sp.batches()), last.out_dtype))
        return outputs, reports

    def _absorb(self, results: list[dict], phase) -> None:
        for r in results:
            phase.add_task(r["stats"])
            for k, v in r["counters"].items():
                self.counters[k] = self.counters.get(k, 0) + v


class InlineDriver(FileDriver):
    """One process, tasks in order, exceptions raised where they happen."""

    engine_name = "inline"

    def run_tasks(self, specs, steps, phase) -> list[dict]:
        out = []
        for spec in specs:
            phase.attempts += 1
            before = self.progress.done
            r = execute(spec, steps, self.progress.advance)
            self.progress.task_done(spec.nbytes - (self.progress.done - before))
            out.append(r)
        return out


__all__ = ["FileDriver", "InlineDriver", "read_index"]
