"""The Dask engine (issue 22) beyond the engine fixture's tests: the memory
shuffle, retries, a worker killed mid-job, progress, failures and bad input as
one line, and a real ``dask scheduler`` with two ``dask worker`` processes.

Every job runs on the session's cluster (``dask_scheduler`` in conftest)
unless it says otherwise; every result is checked against the inline engine's
bytes or an independent truth."""

from __future__ import annotations

import itertools
import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

import mrviz
from mrviz.errors import InputError, JobFailed
from mrviz.io.soup import write_soup
from mrviz.job import Job, ListSource, Step
from mrviz.kernels.compile_notice import MESSAGE as COMPILE_NOTICE

import jobs_for_tests as J

HERE = os.path.dirname(os.path.abspath(__file__))
SRC = os.path.join(os.path.dirname(HERE), "src")
SHUFFLES = ["file", "memory"]


@pytest.fixture
def cluster(dask_scheduler, monkeypatch) -> str:
    monkeypatch.setenv("MRVIZ_DASK_SCHEDULER", dask_scheduler)
    return dask_scheduler


def _same(a, b) -> bool:
    return len(a) == len(b) and all(
        x.keys.tobytes() == y.keys.tobytes() and x.values.tobytes() == y.values.tobytes()
        for x, y in zip(a, b, strict=True))


def _env(tmp, **extra) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([SRC, HERE, env.get("PYTHONPATH", "")])
    env["MRVIZ_TMPDIR"] = str(tmp)
    env.pop("MRVIZ_DASK_SCHEDULER", None)
    env.update(extra)
    return env


def _cli(args, cwd, **env):
    return subprocess.run([sys.executable, "-m", "mrviz.cli", *args], cwd=cwd,
                          env=_env(cwd, **env), capture_output=True, text=True, timeout=300)


# --------------------------------------------------------------------------- the memory shuffle


@pytest.mark.parametrize("make", [
    J.sum_job, J.chain_job, lambda: J.identity_job(J.splits(key_range=50)),
    lambda: __import__("map_only_jobs").map_only_then_sum_job(),
    lambda: __import__("map_only_jobs").sum_then_map_only_job(),
], ids=["sum", "chain", "ties", "map-only-then-sum", "sum-then-map-only"])
def test_memory_shuffle_gives_the_inline_bytes(cluster, make):
    ref = mrviz.run(make(), engine="inline")
    r = mrviz.run(make(), engine="dask", workers=2, dask_shuffle="memory")
    assert _same(ref.outputs, r.outputs)
    assert r.report["dask"]["shuffle"] == "memory"
    assert r.report["steps"][0]["map"]["tasks"] == ref.report["steps"][0]["map"]["tasks"]


@pytest.mark.parametrize("shuffle", SHUFFLES)
def test_steps_too_large_to_embed_travel_as_one_future(cluster, monkeypatch, shuffle):
    """Steps above ``EMBED_STEPS_BYTES`` (a volume's tables) go to the
    workers once, as a future every worker holds."""
    import mrviz.engines.dask as D

    monkeypatch.setattr(D, "EMBED_STEPS_BYTES", 0)
    ref = mrviz.run(J.chain_job(), engine="inline")
    r = mrviz.run(J.chain_job(), engine="dask", workers=2, dask_shuffle=shuffle)
    assert _same(ref.outputs, r.outputs)


def test_memory_shuffle_external_sort_gives_the_same_bytes(cluster):
    """Partitions larger than the task budget: the reduce sorts spilled runs."""
    big = J.splits(n_splits=4, n=300_000, key_range=1 << 40)
    r = mrviz.run(J.identity_job(big, reducers=2, key_range=1 << 40), engine="dask",
                  workers=2, memory=16 << 20, dask_shuffle="memory")
    ref = mrviz.run(J.identity_job(big, reducers=2, key_range=1 << 40), engine="inline",
                    memory=2 << 30)
    assert r.report["steps"][0]["reduce"]["spilled_bytes"] > 0
    assert _same(ref.outputs, r.outputs)


def test_render_with_the_memory_shuffle_gives_the_inline_png(cluster, tmp_path):
    rng = np.random.default_rng(7)
    c = rng.uniform(-1, 1, size=(3000, 1, 3))
    src = str(tmp_path / "scene.soup")
    write_soup(src, (c + rng.normal(scale=0.12, size=(3000, 3, 3))).astype(np.float32))
    kw = dict(size=(96, 64), supersample=2, azimuth=30, elevation=20)
    mrviz.render(src, str(tmp_path / "ref.png"), engine="inline", **kw)
    mrviz.render(src, str(tmp_path / "mem.png"), engine="dask", workers=2, reducers=3,
                 split_bytes=36 * 700, dask_shuffle="memory", **kw)
    assert (tmp_path / "mem.png").read_bytes() == (tmp_path / "ref.png").read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mem.png", "ref.png", "scene.soup",
                                                          "scene.soup.json"]


def test_memory_shuffle_map_outputs_spill_to_disk_beyond_the_workers_target():
    """Held map outputs count at their arrays' bytes (the Batch sizeof): on
    workers whose memory target is 1 MiB Dask spills them to disk (counted
    at ~56 bytes each, they would never leave memory) and the job still gives
    the inline engine's bytes."""
    import dask
    from distributed import Client, LocalCluster

    big = J.splits(n_splits=4, n=100_000, key_range=1 << 40)
    ref = mrviz.run(J.identity_job(big, reducers=2, key_range=1 << 40), engine="inline")
    limits = {"distributed.worker.memory.target": (1 << 20) / (1 << 30),
              "distributed.worker.memory.spill": False, "distributed.worker.memory.pause": False,
              "distributed.worker.memory.terminate": False}
    with dask.config.set(limits), \
            LocalCluster(n_workers=2, threads_per_worker=1, processes=False, memory_limit="1GiB",
                         dashboard_address=None) as cl, Client(cl, set_as_default=False) as c:
        r = mrviz.run(J.identity_job(big, reducers=2, key_range=1 << 40), engine="dask",
                      client=c, dask_shuffle="memory")
        spilled = c.run(_bytes_spilled)
    assert _same(ref.outputs, r.outputs)
    # at least the map outputs (the input's bytes) went to disk and back
    assert sum(spilled.values()) >= sum(sp.nbytes for sp in big), spilled


def _bytes_spilled(dask_worker) -> int:
    """Bytes a worker's tasks wrote to its spill directory so far (Dask's
    own metrics: ``(context, ..., "disk-write", "bytes")``)."""
    return int(sum(v for k, v in dask_worker.digests_total.items()
                   if isinstance(k, tuple) and k[-2:] == ("disk-write", "bytes")))


# --------------------------------------------------------------------------- faults


@pytest.mark.parametrize("shuffle", SHUFFLES)
def test_a_task_that_fails_once_is_retried(cluster, tmp_path, shuffle):
    sp = J.splits(fail_dir=str(tmp_path), fail_mode="raise")
    r = mrviz.run(J.identity_job(sp), engine="dask", workers=2, dask_shuffle=shuffle)
    ref = mrviz.run(J.identity_job(J.splits()), engine="inline")
    assert _same(ref.outputs, r.outputs)
    assert r.report["steps"][0]["map"]["attempts"] == 5
    assert r.report["dask"]["failed_attempts"] == 1
    assert (tmp_path / "map-attempts-1").read_text() == "xx"
    assert (tmp_path / "map-attempts-0").read_text() == "x"


def _paused_job(phase: str, flags: str) -> Job:
    """pause_job whose splits mark every map execution in ``flags``."""
    p = J.Pause(phase, flags)
    sp = [J.RandomSplit(i, 20000, 500, fail_dir=flags) for i in range(4)]
    step = Step("identity", J.PauseMap(p), J.VAL, J.KeyRange(500, 2), J.PauseReduce(p), J.VAL)
    return Job("identity", ListSource(sp), [step], collect=True)


@pytest.mark.parametrize("shuffle,phase", [("file", "map"), ("memory", "reduce")])
def test_a_worker_killed_mid_job_is_survived_with_the_same_bytes(cluster, tmp_path, shuffle,
                                                                  phase):
    """SIGKILL of the worker process running a task: the scheduler reruns it
    (and, with the memory shuffle, the maps whose outputs the worker held)."""
    flags = tmp_path / "flags"
    flags.mkdir()
    box: dict = {}

    def run() -> None:
        try:
            box["r"] = mrviz.run(_paused_job(phase, str(flags)), engine="dask", workers=2,
                                 dask_shuffle=shuffle)
        except BaseException as e:  # noqa: BLE001 - reported by the test below
            box["e"] = e

    t = threading.Thread(target=run)
    t.start()
    end = time.monotonic() + 60
    while not (flags / phase).exists() and t.is_alive() and time.monotonic() < end:
        time.sleep(0.02)
    assert (flags / phase).exists(), box
    pid = int((flags / phase).read_text())
    assert pid != os.getpid()
    os.kill(pid, signal.SIGKILL)
    t.join(120)
    assert not t.is_alive() and "e" not in box, box.get("e")
    maps = sum(len((flags / f"map-attempts-{i}").read_text()) for i in range(4))
    ref = mrviz.run(_paused_job(phase, str(flags)), engine="inline")  # the flag exists: no pause
    assert _same(ref.outputs, box["r"].outputs)
    if phase == "map":  # the killed attempt paused before its mark: the rerun made it
        assert maps == 4, maps
    else:  # the maps whose outputs the killed worker held ran again
        assert maps >= 5, maps


def test_input_error_in_a_task_is_not_retried(cluster, tmp_path):
    sp = J.splits(fail_dir=str(tmp_path), fail_mode="input")
    with pytest.raises(InputError, match="split 1: injected bad input"):
        mrviz.run(J.identity_job(sp), engine="dask", workers=2)
    assert (tmp_path / "map-attempts-1").read_text() == "x"


@pytest.mark.parametrize("shuffle", SHUFFLES)
def test_last_failed_attempt_fails_the_job_and_publishes_nothing(cluster, tmp_path, shuffle):
    out = tmp_path / "result"
    (tmp_path / "f").mkdir()
    sp = J.splits(fail_dir=str(tmp_path / "f"), fail_mode="always")
    with pytest.raises(JobFailed, match=r"map task \d failed after 2 attempts: RuntimeError: "
                                        r"injected failure in split \d"):
        mrviz.run(J.identity_job(sp, output=str(out)), engine="dask", workers=2,
                  max_attempts=2, dask_shuffle=shuffle, tmp_dir=str(tmp_path))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]  # no output, no temporary
    tries = [p.read_text().count("x") for p in (tmp_path / "f").glob("map-attempts-*")]
    assert max(tries) == 2


def test_a_job_reports_byte_weighted_progress_to_100_percent(cluster, capsys):
    sizes = [30_000, 3_000, 90_000]
    sp = [J.RandomSplit(i, n, 500) for i, n in enumerate(sizes)]
    mrviz.run(J.identity_job(sp), engine="dask", workers=2, progress=True)
    lines = [seg for seg in capsys.readouterr().err.split("\n") if seg.strip()]
    assert len(lines) == 2  # map line, reduce line
    for seg in lines:
        pct = [float(m) for m in re.findall(r"\]\s+([0-9.]+)%", seg)]
        assert pct and pct[-1] == 100.0
        assert all(b >= a for a, b in zip(pct, pct[1:], strict=False))
    # the map line moves by whole tasks' bytes: every figure is a subset's share
    shares = {round(100 * sum(c) / sum(sizes), 1)
              for k in range(4) for c in itertools.combinations(sizes, k)}
    assert set(float(m) for m in re.findall(r"\]\s+([0-9.]+)%", lines[0])) <= shares


def test_every_kernel_releases_the_gil():
    """Every numba kernel of mrviz is compiled with ``nogil=True``: a Dask
    worker's thread talks to the scheduler (heartbeats, transfers) while its
    task runs a long kernel."""
    import importlib
    import pkgutil

    from numba.core.registry import CPUDispatcher

    kernels, holding = 0, []
    for info in pkgutil.walk_packages(mrviz.__path__, "mrviz."):
        mod = importlib.import_module(info.name)
        for name, obj in vars(mod).items():
            if isinstance(obj, CPUDispatcher) and obj.__module__ == mod.__name__:
                kernels += 1
                if not obj.targetoptions.get("nogil"):
                    holding.append(f"{info.name}.{name}")
    assert kernels > 50  # the walk found the kernels (143 when written)
    assert holding == []


# --------------------------------------------------------------------------- one line, exit 1 or 2

FAILING = textwrap.dedent("""
    import sys, mrviz, jobs_for_tests as J
    from mrviz.errors import JobFailed
    try:
        mrviz.run(J.identity_job(J.splits(fail_dir=sys.argv[1], fail_mode="always")),
                  engine="dask", workers=2, max_attempts=2)
    except JobFailed as e:
        print("mrviz: job failed:", e, file=sys.stderr)
        sys.exit(1)
""")


def test_own_local_cluster_failed_job_is_one_line_and_leaves_nothing(tmp_path):
    """Without a scheduler the engine starts its own LocalCluster; a job whose
    task fails every attempt is one line, and nothing is left in the
    temporary directory (Dask's worker directories included)."""
    (tmp_path / "f").mkdir()
    r = subprocess.run([sys.executable, "-c", FAILING, str(tmp_path / "f")],
                       env=_env(tmp_path), capture_output=True, text=True, timeout=300)
    assert r.returncode == 1, r.stderr
    assert re.fullmatch(r"mrviz: job failed: step 0 map task \d failed after 2 attempts: "
                        r"RuntimeError: injected failure in split \d", r.stderr.strip()), r.stderr
    assert sorted(os.listdir(tmp_path)) == ["f"]


UNGUARDED = textwrap.dedent("""
    # no __main__ guard, read from standard input; a worker is killed mid-map
    import os, signal, threading, time, mrviz, jobs_for_tests as J
    from mrviz.engines.dask import _OWN
    flags = os.environ["FLAGS"]
    box = {}
    run = lambda: box.update(r=mrviz.run(J.pause_job("map", flags), engine="dask", workers=2,
                                         memory=300 << 20))
    t = threading.Thread(target=run)
    t.start()
    while not os.path.exists(os.path.join(flags, "map")):
        time.sleep(0.02)
    os.kill(int(open(os.path.join(flags, "map")).read()), signal.SIGKILL)
    t.join()
    _OWN["cluster"].client.wait_for_workers(2, timeout=60)  # the nanny started a new one
    again = mrviz.run(J.pause_job("map", flags), engine="dask", workers=2, memory=300 << 20)
    print("records", sum(len(o) for o in box["r"].outputs), sum(len(o) for o in again.outputs))
    info = _OWN["cluster"].client.scheduler_info()["workers"].values()
    print("workers", *sorted(f"{w['nthreads']}:{w['memory_limit']}" for w in info))
""")


def test_own_local_cluster_restarts_a_killed_worker_for_an_unguarded_script(tmp_path):
    """Worker processes, the nanny's restart included, never import the
    caller's ``__main__`` (here standard input, which they could not)."""
    (tmp_path / "flags").mkdir()
    r = subprocess.run([sys.executable, "-"], input=UNGUARDED, cwd=tmp_path,
                       env=_env(tmp_path, FLAGS=str(tmp_path / "flags")), capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    # its own LocalCluster: --workers processes of one thread, the memory limit of the budget
    limit = 2 * (300 << 20) + (512 << 20)
    assert r.stdout.split() == ["records", "80000", "80000", "workers", f"1:{limit}",
                                f"1:{limit}"], r.stdout
    assert r.stderr == ""
    assert sorted(os.listdir(tmp_path)) == ["flags"]


def test_bad_input_and_bad_schedulers_exit_2_with_one_line(tmp_path):
    (tmp_path / "bad.bin").write_bytes(b"x" * 100)
    for args, needle in [
        (["--input", "bad.bin"], "bad.bin: size 100 bytes is not a whole number of 64"),
        (["--size", "1M", "--dask-scheduler", "tcp://127.0.0.1:9"],
         "--dask-scheduler tcp://127.0.0.1:9: cannot connect"),
        (["--size", "1M", "--dask-scheduler", "no-such.json"],
         "--dask-scheduler no-such.json: neither an address"),
        (["--size", "1M", "--dask-shuffle", "disk"], "invalid choice: 'disk'"),
    ]:
        r = _cli(["baseline", *args, "-o", "b", "--engine", "dask", "--no-progress"], tmp_path,
                 MRVIZ_DASK_CONNECT_TIMEOUT="2")
        assert r.returncode == 2, (args, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and needle in r.stderr, (args, r.stderr)
    assert sorted(os.listdir(tmp_path)) == ["bad.bin"]


def test_missing_extra_is_named(tmp_path):
    code = ("import sys; sys.modules['distributed'] = None; from mrviz.cli import main; "
            "sys.exit(main(['baseline', '--size', '1M', '-o', 'b', '--engine', 'dask']))")
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=_env(tmp_path),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.strip() == ("mrviz: error: --engine dask needs dask and distributed: "
                                "pip install 'mrviz[dask]'")


# --------------------------------------------------------------------------- a real cluster


def _wait_file(path, procs, timeout=60.0) -> None:
    end = time.monotonic() + timeout
    while not os.path.exists(path):
        for p in procs:
            assert p.poll() is None, p.communicate()
        assert time.monotonic() < end, f"{path} never appeared"
        time.sleep(0.05)


def test_on_a_dask_scheduler_and_two_dask_workers(tmp_path):
    """``dask scheduler`` and two ``dask worker`` processes started from their
    command-line tools: the CLI by scheduler file (file shuffle), then a
    Python call with ``client=`` (memory shuffle)."""
    from distributed import Client

    sfile = str(tmp_path / "scheduler.json")
    env = _env(tmp_path)
    procs = [subprocess.Popen(["dask", "scheduler", "--host", "127.0.0.1", "--port", "0",
                               "--no-dashboard", "--scheduler-file", sfile],
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)]
    try:
        _wait_file(sfile, procs)
        for k in range(2):
            procs.append(subprocess.Popen(
                ["dask", "worker", "--scheduler-file", sfile, "--nthreads", "1",
                 "--no-dashboard", "--memory-limit", "2GiB",
                 "--local-directory", str(tmp_path / f"w{k}")],
                env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                start_new_session=True))
        with Client(scheduler_file=sfile, timeout=30) as client:
            client.wait_for_workers(2, timeout=120)
            out = tmp_path / "out"
            r = _cli(["baseline", "--size", "8M", "-o", str(out), "--engine", "dask",
                      "--dask-scheduler", sfile, "--reducers", "3", "--no-progress"], tmp_path)
            assert r.returncode == 0, r.stderr[-3000:]
            import json

            rep = json.loads((tmp_path / "out.report.json").read_text())
            assert rep["verify"]["ok"] and rep["verify"]["records_out"] == (8 << 20) // 64
            assert rep["dask"]["scheduler"] == client.scheduler.address
            assert rep["dask"]["threads"] == 2 and rep["settings"]["workers"] == 2
            ref = mrviz.run(J.chain_job(), engine="inline")
            res = mrviz.run(J.chain_job(), engine="dask", client=client, dask_shuffle="memory")
            assert _same(ref.outputs, res.outputs)
            assert res.report["dask"]["scheduler"] == client.scheduler.address
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


# --------------------------------------------------------------------------- signals


def _session_processes(sid: int) -> list[str]:
    out = subprocess.run(["ps", "-o", "pid=,sid=,args=", "-e"], capture_output=True,
                         text=True).stdout
    return [ln for ln in out.splitlines() if ln.split()[1] == str(sid)]


def _holding(path) -> set[int]:
    """Processes with a file open under ``path`` (a Dask worker holds its
    directory's lock file)."""
    path = str(path) + os.sep
    pids = set()
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            fds = os.listdir(f"/proc/{pid}/fd")
            if any(os.readlink(f"/proc/{pid}/fd/{fd}").startswith(path) for fd in fds):
                pids.add(int(pid))
        except OSError:  # gone, or not ours to read
            continue
    return pids


@pytest.mark.parametrize("to", ["driver", "group", "client of the warm server"])
def test_sigterm_mid_job_exits_143_and_stops_its_own_cluster(tmp_path, data_dir, to):
    """SIGTERM to a ``mrviz render --engine dask`` on its own LocalCluster,
    once the job's work directory exists (the cluster is up, the maps run):
    exit 143 with one line, no temporary file or directory left (the job's
    nor Dask's worker directories), no worker process alive: in-process
    (``MRVIZ_SERVER=0``), none left in the command's session, signalled alone
    or with its whole group; through the warm server (the command runs in a
    forked child of the server, which the client forwards the signal to), the
    processes that held the cluster's worker directories are gone."""
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    out = tmp_path / "b.png"
    served = to.startswith("client")
    proc = subprocess.Popen(
        [sys.executable, "-m", "mrviz.cli", "render", os.path.join(data_dir, "bunny.obj"),
         "-o", str(out), "--size", "4096x4096", "--supersample", "4", "--engine", "dask",
         "--workers", "2", "--no-progress"], env=_env(tmp, MRVIZ_SERVER="1" if served else "0"),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    end = time.monotonic() + 120
    while not [n for n in os.listdir(tmp) if n.startswith("mrviz-render-")]:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < end, "the job never started"
        time.sleep(0.05)
    workers = _holding(tmp) - {proc.pid}
    assert len(workers) >= 2, workers  # the cluster's two worker processes (and nannies)
    if not served:
        assert workers <= {int(ln.split()[0]) for ln in _session_processes(proc.pid)}
    time.sleep(0.5)
    if to == "group":
        os.killpg(proc.pid, signal.SIGTERM)
    else:
        os.kill(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    *before, last = err.strip().splitlines()
    assert last == "mrviz: terminated" and before in ([], [COMPILE_NOTICE]), err
    assert os.listdir(tmp) == []
    assert sorted(os.listdir(tmp_path)) == ["tmp"]

    def alive() -> list:
        return [p for p in workers if os.path.exists(f"/proc/{p}")] + (
            [] if served else _session_processes(proc.pid))

    deadline = time.monotonic() + 10
    while alive() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert alive() == [], "cluster processes left running"
    if served:  # the server's Dask host runs the next command, on a new cluster
        _small_soup(tmp_path / "s.soup")
        args = ["render", "s.soup", "--size", "64x48", "--no-progress"]
        ref = _cli([*args, "-o", "ref.png", "--engine", "inline"], tmp_path, MRVIZ_SERVER="0")
        assert ref.returncode == 0, ref.stderr
        r = subprocess.run([sys.executable, "-m", "mrviz.cli", *args, "-o", "next.png",
                            "--engine", "dask", "--workers", "2"], cwd=tmp_path,
                           env=_env(tmp, MRVIZ_SERVER="1"), capture_output=True, text=True,
                           timeout=300)
        assert r.returncode == 0, r.stderr
        assert (tmp_path / "next.png").read_bytes() == (tmp_path / "ref.png").read_bytes()


# --------------------------------------------------------------------------- kept warm


def _small_soup(path, n=600, seed=4) -> None:
    rng = np.random.default_rng(seed)
    c = rng.random((n, 1, 3)).astype(np.float32)
    write_soup(str(path), c + 0.04 * rng.standard_normal((n, 3, 3)).astype(np.float32))


OWN_CLUSTER_JOBS = textwrap.dedent("""
    # three jobs on this process's own LocalCluster, each from its own directory
    # with its own $MRVIZ_TEST_MARK; a worker is killed between the second and third
    import json, os, signal, sys, mrviz, jobs_for_tests as J
    from mrviz.engines.dask import _OWN
    runs = []
    for i, mark in enumerate(["first", "second", "third"]):
        d = os.path.join(sys.argv[1], f"run{i}")
        os.mkdir(d)
        os.chdir(d)
        os.environ["MRVIZ_TEST_MARK"] = mark
        r = mrviz.run(J.where_job(d, n_splits=4), engine="dask", workers=2)
        where = [open(os.path.join(d, n)).read().split("\\n")[:3]
                 for n in sorted(os.listdir(d)) if n.startswith("where-")]
        runs.append({"records": sum(len(b) for b in r.outputs), "where": where,
                     "scheduler": r.report["dask"]["scheduler"],
                     "workers": sorted(_OWN["cluster"].client.run(os.getpid).values())})
        if i == 1:
            os.kill(runs[-1]["workers"][0], signal.SIGKILL)
    print(json.dumps(runs))
""")


def test_own_local_cluster_tasks_run_in_the_callers_directory_and_environment(tmp_path):
    """The engine's own LocalCluster serves one job after another (the warm
    server's Dask host relies on it): each job's tasks see the working
    directory and environment of its caller at the time of the call, not the
    ones the workers started with; a worker killed between jobs is replaced
    (its nanny's new process) and the next job runs on two workers again."""
    r = subprocess.run([sys.executable, "-c", OWN_CLUSTER_JOBS, str(tmp_path)], cwd=tmp_path,
                       env=_env(tmp_path), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    runs = json.loads(r.stdout)
    for i, (run, mark) in enumerate(zip(runs, ["first", "second", "third"], strict=True)):
        assert run["records"] == 4
        assert {(cwd, m) for _, cwd, m in run["where"]} == {(str(tmp_path / f"run{i}"), mark)}
        assert {int(p) for p, _, _ in run["where"]} <= set(run["workers"])
        assert len(run["workers"]) == 2 and run["scheduler"] == runs[0]["scheduler"]
    assert runs[0]["workers"] == runs[1]["workers"]  # the same processes
    killed = runs[1]["workers"][0]
    assert killed not in runs[2]["workers"] and runs[1]["workers"][1] in runs[2]["workers"]


def _worker_pids(address: str) -> list[int]:
    from distributed import Client

    with Client(address, timeout=20, set_as_default=False) as c:
        return sorted(c.run(os.getpid).values())


def test_the_warm_server_keeps_a_local_cluster_between_dask_commands(tmp_path):
    """``--engine dask`` commands without a scheduler run in the server's Dask
    host on one LocalCluster: the inline engine's bytes, the same scheduler and
    worker processes for the next command (no start-up in its report), a
    killed worker replaced, a new cluster for another worker count, and
    nothing left once the server stops (processes, worker directories)."""
    srv, tmp = tmp_path / "srv", tmp_path / "tmp"
    srv.mkdir(mode=0o700)
    tmp.mkdir()
    env = _env(tmp, MRVIZ_SERVER="1", MRVIZ_SERVER_DIR=str(srv), MRVIZ_SERVER_IDLE="120")
    _small_soup(tmp_path / "s.soup")
    args = ["render", "s.soup", "--size", "64x48", "--no-progress"]

    def mrviz_cli(*extra, **kw):
        return subprocess.run([sys.executable, "-m", "mrviz.cli", *extra], cwd=tmp_path,
                              env={**env, **kw}, capture_output=True, text=True, timeout=300)

    def render(name, *extra):
        r = mrviz_cli(*args, "-o", f"{name}.png", "--engine", "dask", *extra)
        assert r.returncode == 0, r.stderr
        assert (tmp_path / f"{name}.png").read_bytes() == (tmp_path / "ref.png").read_bytes()
        rep = json.loads((tmp_path / f"{name}.png.report.json").read_text())
        return rep["dask"]

    ref = mrviz_cli(*args, "-o", "ref.png", "--engine", "inline", MRVIZ_SERVER="0")
    assert ref.returncode == 0, ref.stderr
    try:
        first = render("d0", "--workers", "2")
        pids = _worker_pids(first["scheduler"])
        second = render("d1", "--workers", "2")
        assert second["scheduler"] == first["scheduler"] and second["startup"] < 0.5
        assert _worker_pids(first["scheduler"]) == pids and len(pids) == 2
        status = mrviz_cli("server", "status", "--json")
        (s,) = json.loads(status.stdout)
        host = s["dask_host"]
        assert host is not None and s["running"] == []
        os.kill(pids[0], signal.SIGKILL)
        third = render("d2", "--workers", "2")
        assert third["scheduler"] == first["scheduler"]
        now = _worker_pids(first["scheduler"])
        assert len(now) == 2 and pids[0] not in now and pids[1] in now
        other = render("d3", "--workers", "1")
        assert other["scheduler"] != first["scheduler"] and other["threads"] == 1
        held = _worker_pids(other["scheduler"]) + [host]
    finally:
        stop = mrviz_cli("server", "stop")
    assert stop.returncode == 0, stop.stderr
    deadline = time.monotonic() + 20
    while [p for p in held if os.path.exists(f"/proc/{p}")] and time.monotonic() < deadline:
        time.sleep(0.1)
    assert [p for p in held if os.path.exists(f"/proc/{p}")] == []
    assert os.listdir(tmp) == []
