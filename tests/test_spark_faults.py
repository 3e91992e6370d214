"""SIGKILL on a real standalone cluster (``mrviz spark-cluster``, two workers):
an executor JVM mid-map and mid-reduce, a Worker daemon with its executor,
then both workers. The job must give the inline engine's bytes with the
retries counted in its report, and, with no worker left, fail (exit 1) in a
bounded time with nothing published."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time

import mrviz
from mrviz.engines.spark_cluster import Cluster

import jobs_for_tests as J

HERE = os.path.dirname(os.path.abspath(__file__))
SRC = os.path.join(os.path.dirname(HERE), "src")

DRIVER = textwrap.dedent("""
    # one driver (one Spark application) runs the job once per scenario
    import json, sys, time
    import mrviz, jobs_for_tests as J
    from mrviz.errors import JobFailed
    master, root = sys.argv[1:3]
    for scenario in sys.argv[3:]:
        name, phase = scenario.split(":")
        t0 = time.monotonic()
        try:
            r = mrviz.run(J.pause_job(phase, f"{root}/flags-{name}",
                                      output=f"{root}/out-{name}.dir"),
                          engine="spark", spark_master=master, workers=2, max_attempts=4)
        except JobFailed as e:
            print(json.dumps({"name": name, "took": time.monotonic() - t0}), flush=True)
            print("mrviz: job failed:", e, file=sys.stderr)
            sys.exit(1)
        with open(f"{root}/out-{name}", "wb") as f:
            for b in r.outputs:
                f.write(b.keys.tobytes() + b.values.tobytes())
        print(json.dumps({"name": name, "retries": r.report["spark_retries"]}), flush=True)
""")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cmdline(pid: int) -> bytes:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read()
    except OSError:
        return b""


def _parent(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as f:
        return int(f.read().rsplit(")", 1)[1].split()[1])


def _ancestor(pid: int, marker: bytes) -> int:
    """The nearest ancestor of ``pid`` whose command line contains ``marker``."""
    while pid > 1:
        pid = _parent(pid)
        if marker in _cmdline(pid):
            return pid
    raise AssertionError(f"no {marker!r} above the task")


def _all_with(marker: bytes) -> list[int]:
    return [int(p) for p in os.listdir("/proc") if p.isdigit() and marker in _cmdline(int(p))]


EXECUTOR = b"CoarseGrainedExecutorBackend"
WORKER = b"org.apache.spark.deploy.worker.Worker"


def test_killed_executors_and_workers_on_a_standalone_cluster(tmp_path):
    ref = mrviz.run(J.pause_job("none", str(tmp_path)), engine="inline")
    ref_bytes = b"".join(b.keys.tobytes() + b.values.tobytes() for b in ref.outputs)
    assert sum(len(b) for b in ref.outputs) == 4 * 20000
    cluster = Cluster(str(tmp_path / "state"), port=_free_port(), webui_port=_free_port())
    cluster.start(workers=2, cores=1, memory="1g")
    try:
        def kill_executor(task_pid):
            os.kill(_ancestor(task_pid, EXECUTOR), signal.SIGKILL)

        def kill_worker(task_pid):
            ex = _ancestor(task_pid, EXECUTOR)
            os.kill(_ancestor(ex, WORKER), signal.SIGKILL)
            os.kill(ex, signal.SIGKILL)

        def kill_all(task_pid):
            for pid in _all_with(WORKER) + _all_with(EXECUTOR):
                if cluster.master_url.encode() in _cmdline(pid) or \
                        str(tmp_path).encode() in _cmdline(pid):
                    os.kill(pid, signal.SIGKILL)

        scenarios = [("executor-map", "map", kill_executor),
                     ("executor-reduce", "reduce", kill_executor),
                     ("worker-map", "map", kill_worker), ("all", "map", kill_all)]
        for name, _, _ in scenarios:
            (tmp_path / f"flags-{name}").mkdir()
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([SRC, HERE, os.environ.get(
            "PYTHONPATH", "")]), MRVIZ_TMPDIR=str(tmp_path), MRVIZ_SPARK_EXECUTOR_WAIT="10",
            MRVIZ_SPARK_EXECUTOR_MEMORY="512m")
        proc = subprocess.Popen(
            [sys.executable, "-c", DRIVER, cluster.master_url, str(tmp_path),
             *[f"{n}:{p}" for n, p, _ in scenarios]],
            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        t0 = time.monotonic()
        for name, phase, kill in scenarios:
            flag = tmp_path / f"flags-{name}" / phase
            while not flag.exists():
                assert proc.poll() is None, (name, proc.communicate())
                assert time.monotonic() - t0 < 400, f"{name}: the task never started"
                time.sleep(0.1)
            kill(int(flag.read_text()))
        stdout, stderr = proc.communicate(timeout=300)
        rows = {r["name"]: r for r in map(json.loads, stdout.splitlines())}
        for name, _, _ in scenarios[:3]:
            assert (tmp_path / f"out-{name}").read_bytes() == ref_bytes, name
            retries = rows[name]["retries"]
            assert retries["failed_task_attempts"] + retries["stage_reattempts"] >= 1, \
                (name, retries)
        # no worker left: the job fails, in a bounded time, and publishes nothing
        assert proc.returncode == 1, stderr[-3000:]
        assert stderr.strip().splitlines()[-1].startswith(
            "mrviz: job failed: no Spark executor for 10 s"), stderr[-2000:]
        assert rows["all"]["took"] < 120
        assert not (tmp_path / "out-all.dir").exists()
        assert not [p for p in os.listdir(tmp_path) if p.startswith(".out-all")]
    finally:
        cluster.stop()
    left = [p for p in os.listdir(tmp_path) if p.startswith(("mrviz-", "spark-", "blockmgr-"))]
    assert left == []
