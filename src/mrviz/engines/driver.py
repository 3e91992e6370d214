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
from mrviz.engines.outputs import (
    check_free_space,
    check_job_output,
    finish_report,
    make_output_tmp,
    publish_output,
)
from mrviz.engines.progress import Progress
from mrviz.engines.report import JobResult, StepReport
from mrviz.engines.settings import Settings
from mrviz.io.atomic import remove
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
        check_job_output(job)
        check_free_space(job, s)
        work = tempfile.mkdtemp(prefix=f"mrviz-{job.name}-", dir=s.tmp_dir or None)
        output_tmp = None
        reports: list[StepReport] = []
        ok = False
        try:
            output_tmp = make_output_tmp(job, work)
            with PeakRSS() as peak:
                outputs, reports = self._run_steps(job, work, output_tmp)
                result = JobResult(outputs, dict(self.counters), {}, job.output)
                publish_output(job, output_tmp, result, self.counters)
            ok = True
        finally:
            self.close()
            shutil.rmtree(work, ignore_errors=True)
            if not ok and output_tmp is not None:
                remove(output_tmp)
        return finish_report(result, job, self.engine_name, s, reports, self.counters,
                             time.perf_counter() - t0, peak.value or None)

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
            partitioner = None if step.map_only else step.partitioner(plan)
            rep = StepReport(step.name, len(splits),
                             0 if partitioner is None else partitioner.num_partitions)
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
            if partitioner is None:  # map-only: the map outputs are the step's outputs
                outputs = len(specs)
            else:
                self._reduce_phase(i, step, steps, partitioner, len(specs), work, output_tmp,
                                   rep)
                outputs = partitioner.num_partitions
            # chain: this step's outputs are the next step's splits
            dtype = step.out_dtype
            splits = []
            input_bytes = 0
            for p in range(outputs):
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

    def _reduce_phase(self, i: int, step, steps, partitioner, maps: int, work: str,
                      output_tmp: str, rep: StepReport) -> None:
        """Run step ``i``'s reduce tasks over the outputs of its ``maps`` map tasks."""
        s = self.settings
        sizes = partition_sizes(work, i, maps, partitioner.num_partitions,
                                step.value_dtype)
        rspecs = [
            TaskSpec("reduce", i, p, work, output_tmp, s.memory, maps=maps,
                     nbytes=int(sizes[p]))
            for p in range(partitioner.num_partitions)
        ]
        t = time.perf_counter()
        self.progress.start(f"{step.name} reduce", int(sizes.sum()), len(rspecs))
        results = self.run_tasks(rspecs, steps, rep.reduce)
        self.progress.finish()
        rep.reduce.wall = time.perf_counter() - t
        self._absorb(results, rep.reduce)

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
