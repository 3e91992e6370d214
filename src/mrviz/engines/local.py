"""The local engine: a pool of worker processes with map outputs in local files.

Each worker runs one task at a time and reports progress and its result over a
pipe. The driver watches every worker's pipe and process sentinel, so a task
that raises is retried, and a worker killed mid-task (SIGKILL, out of memory)
is detected, replaced, and its task re-run. Map outputs that were completed are
files and are never recomputed when a reduce task fails.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import signal
import sys
import traceback
import types
from collections import deque
from multiprocessing.connection import wait

from mrviz.engines.driver import FileDriver
from mrviz.engines.forkserver import context, prestart
from mrviz.engines.localfs import TaskSpec, execute
from mrviz.errors import InputError, JobFailed, describe

__all__ = ["LocalDriver", "prestart", "shutdown_pool"]


def _worker_main(conn, steps_blob: bytes | None) -> None:
    # a worker ignores Ctrl-C and dies quietly on SIGTERM: the driver decides
    # what happens, stops the workers and removes their files
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        _serve(conn, None if steps_blob is None else pickle.loads(steps_blob))
    except (BrokenPipeError, EOFError, ConnectionResetError):
        os._exit(1)  # the driver is gone: nobody to report to, no traceback


def _serve(conn, steps) -> None:
    while True:
        spec = conn.recv()
        if spec is None:
            return
        if isinstance(spec, _JobStart):
            steps = pickle.loads(spec.steps_blob)
            spec.enter()
            continue
        if isinstance(spec, _Precompile):
            spec.run()
            continue

        def progress(n: int, _task=spec.task) -> None:
            conn.send(("progress", _task, n))

        try:
            result = execute(spec, steps, progress)
        except (BrokenPipeError, ConnectionResetError):
            raise
        except InputError as e:
            conn.send(("input_error", str(e), ""))
        except BaseException as e:  # noqa: BLE001 - reported to the driver
            conn.send(("error", describe(e), traceback.format_exc()))
        else:
            conn.send(("done", result))


class _JobStart:
    """What a pooled worker needs before a job's first task: its steps, and the
    caller's working directory and environment at the time of the call."""

    def __init__(self, steps_blob: bytes):
        self.steps_blob = steps_blob
        self.cwd = os.getcwd()
        self.env = dict(os.environ)

    def enter(self) -> None:
        os.chdir(self.cwd)
        if os.environ != self.env:
            os.environ.clear()
            os.environ.update(self.env)


class _Precompile:
    """Compile a share of the job's recorded kernels (a cold cache) in a worker
    the first tasks leave idle; its next message waits until it is done."""

    def __init__(self, kernels: str, part: int, parts: int):
        self.kernels, self.part, self.parts = kernels, part, parts

    def run(self) -> None:
        from mrviz.engines.kernel_cache import precompile

        precompile(self.kernels, self.part, self.parts)


@contextlib.contextmanager
def _caller_main_hidden(steps_blob: bytes | None):
    """Start workers without the caller's ``__main__``: multiprocessing would
    re-import it in every worker, which runs an unguarded script again (and
    fails for ``python - < script``). Only when the steps refer to objects of
    ``__main__`` (a job defined in the script itself) is it needed, and kept."""
    if steps_blob is not None and b"__main__" in steps_blob:
        yield
        return
    main = sys.modules.get("__main__")
    sys.modules["__main__"] = types.ModuleType("__main__")
    try:
        yield
    finally:
        if main is not None:
            sys.modules["__main__"] = main


class _Worker:
    def __init__(self, ctx, steps_blob: bytes | None = None):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, steps_blob), daemon=True)
        with _caller_main_hidden(steps_blob):
            self.proc.start()
        child.close()
        self.spec: TaskSpec | None = None
        self.reported = 0
        self.job: object = None  # the job whose steps the worker holds

    def stop(self) -> None:
        try:
            self.conn.send(None)
        except (BrokenPipeError, OSError):
            pass

    def kill(self) -> None:
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(timeout=5)


#: Idle workers kept between jobs of this process (a notebook, a script calling
#: several jobs), with their imports and loaded kernels. A worker that a job
#: leaves busy (it failed or was interrupted) is killed instead.
_IDLE: list[_Worker] = []
_IDLE_CTX: list = [None]


def _idle_worker() -> _Worker | None:
    """A live idle worker from the pool (dead ones are reaped), or None."""
    while _IDLE:
        w = _IDLE.pop()
        if w.proc.is_alive():
            return w
        w.kill()
    return None


def shutdown_pool() -> None:
    """Stop the idle workers this process keeps between jobs."""
    while _IDLE:
        w = _IDLE.pop()
        w.stop()
        w.proc.join(timeout=5)
        w.kill()


class LocalDriver(FileDriver):
    """Runs tasks on a pool of ``settings.workers`` processes."""

    engine_name = "local"

    def __init__(self, settings):
        super().__init__(settings)
        self._ctx = context()
        self._workers: list[_Worker] = []
        self._steps_id = None
        self._job: _JobStart | None = None
        self._private = False  # workers started with the caller's __main__: not pooled
        self._kernels = ""

    def run(self, job):
        self._kernels = job.kernels
        return super().run(job)

    def _precompile(self, busy: int) -> None:
        """On a cold cache, start the workers the first tasks leave idle and
        have them compile the job's recorded kernels meanwhile."""
        from mrviz.engines.kernel_cache import cache_is_cold, recorded

        idle = self.settings.workers - busy
        if idle < 1 or not self._kernels or len(recorded(self._kernels)) < 2 \
                or not cache_is_cold(self._kernels):
            return
        for part in range(idle):
            w = _idle_worker() or _Worker(self._ctx)
            w.conn.send(self._job)
            w.job = self._job
            w.conn.send(_Precompile(self._kernels, part, idle))
            self._workers.append(w)

    def _pool(self, steps, tasks: int) -> list[_Worker]:
        """This job's workers, never more than the tasks at hand: idle ones kept
        from earlier jobs of this process first, then new ones."""
        first = self._steps_id != id(steps)
        if first:
            blob = pickle.dumps(steps)
            self._job = _JobStart(blob)
            self._steps_id = id(steps)
            self._private = b"__main__" in blob
        if _IDLE_CTX[0] is not self._ctx:  # another start method: not those workers
            shutdown_pool()
            _IDLE_CTX[0] = self._ctx
        want = min(self.settings.workers, tasks)
        while len(self._workers) < want:
            w = None if self._private else _idle_worker()
            if w is None:
                w = _Worker(self._ctx, self._job.steps_blob if self._private else None)
                w.job = self._job if self._private else None
            self._workers.append(w)
        for i, w in enumerate(self._workers):
            if w.job is self._job:
                continue
            try:
                w.conn.send(self._job)
            except OSError:  # an idle worker that died since its last job
                w.kill()
                w = self._workers[i] = _Worker(self._ctx)
                w.conn.send(self._job)
            w.job = self._job
        if first and not self._private:
            self._precompile(len(self._workers))
        return self._workers

    def close(self) -> None:
        """End the job's use of the workers: idle ones go back to the pool (or
        are asked to exit, if started for this job's ``__main__``), busy ones
        (a job that failed or was interrupted) are killed at once."""
        keep = []
        for w in self._workers:
            if w.spec is None and w.proc.is_alive() and not self._private:
                keep.append(w)
            elif w.spec is None:
                w.stop()
            else:
                w.proc.kill()
        for w in self._workers:
            if w not in keep:
                w.proc.join(timeout=5)
                w.kill()
        _IDLE.extend(keep)
        while len(_IDLE) > self.settings.workers:  # the pool is this job's size at most
            w = _IDLE.pop(0)
            w.stop()
            w.proc.join(timeout=5)
            w.kill()
        self._workers = []
        self._steps_id = None
        self._job = None

    def run_tasks(self, specs: list[TaskSpec], steps, phase) -> list[dict]:
        max_attempts = self.settings.max_attempts
        results: dict[int, dict] = {}
        queue = deque(specs)
        workers = self._pool(steps, len(specs))
        errors: dict[int, str] = {}
        try:
            while len(results) < len(specs):
                for w in workers:
                    if w.spec is None and queue:
                        spec = queue.popleft()
                        phase.attempts += 1
                        w.spec, w.reported = spec, 0
                        w.conn.send(spec)
                busy = [w for w in workers if w.spec is not None]
                ready = wait([w.conn for w in busy] + [w.proc.sentinel for w in busy])
                for w in busy:
                    if w.conn in ready or w.proc.sentinel in ready:
                        self._drain(w, results, queue, errors, max_attempts)
                    if w.spec is not None and w.proc.sentinel in ready:
                        # the worker died without a result (killed, out of memory)
                        w.proc.join()
                        code = w.proc.exitcode
                        why = (f"worker process killed by signal {-code}" if code and code < 0
                               else f"worker process exited with status {code}")
                        self.progress.advance(-w.reported)
                        self._failed(w.spec, why, queue, errors, max_attempts)
                        w.spec = None
                        w.kill()
                        new = _Worker(self._ctx,
                                      self._job.steps_blob if self._private else None)
                        new.conn.send(self._job)
                        new.job = self._job
                        workers[workers.index(w)] = new
        except BaseException:
            self.close()
            raise
        return [results[s.task] for s in specs]

    def _drain(self, w: _Worker, results, queue, errors, max_attempts) -> None:
        while w.spec is not None and w.conn.poll():
            try:
                msg = w.conn.recv()
            except (EOFError, OSError):  # the worker is gone; its sentinel tells why
                return
            kind = msg[0]
            if kind == "progress":
                w.reported += msg[2]
                self.progress.advance(msg[2])
            elif kind == "done":
                results[w.spec.task] = msg[1]
                self.progress.task_done(w.spec.nbytes - w.reported)
                w.spec = None
            elif kind == "input_error":
                raise InputError(msg[1])
            else:
                self.progress.advance(-w.reported)
                self._failed(w.spec, msg[1], queue, errors, max_attempts, msg[2])
                w.spec = None

    def _failed(self, spec: TaskSpec, why: str, queue, errors, max_attempts, tb: str = "") -> None:
        errors[spec.task] = why
        if os.environ.get("MRVIZ_DEBUG") and tb:
            print(tb)
        if spec.attempt >= max_attempts:
            raise JobFailed(f"{spec.name} failed after {spec.attempt} attempts: {why}",
                            task=spec.name, attempts=spec.attempt, detail=tb)
        spec.attempt += 1
        queue.append(spec)
