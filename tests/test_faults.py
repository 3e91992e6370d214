"""Faults injected into real processes (issue 12): signals at each phase of a
local-engine job, limits checked before work starts, a full disk, and the
Python calls from every kind of main module (issue 13).

Each signal test runs the job in its own session, waits until the job
announces the phase (a flag file written from inside the map task, the reduce
task or the publish step), sends the signal and then checks what a user
would: the exit status, one line on stderr and no traceback, nothing left in
``$MRVIZ_TMPDIR`` or beside the output, and no process of the session alive.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from mrviz.kernels.compile_notice import MESSAGE as COMPILE_NOTICE

HERE = os.path.dirname(os.path.abspath(__file__))
SRC = os.path.join(os.path.dirname(HERE), "src")

RUNNER = textwrap.dedent("""
    import sys
    import mrviz
    import jobs_for_tests as J
    from mrviz.errors import Terminated
    phase, flags, out = sys.argv[1:4]
    try:
        mrviz.run(J.hang_job(phase, flags, out), engine="local", workers=2)
    except Terminated:
        print("mrviz: terminated", file=sys.stderr)
        sys.exit(143)
    except KeyboardInterrupt:
        print("mrviz: interrupted", file=sys.stderr)
        sys.exit(130)
""")


def _env(tmp) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([SRC, HERE, env.get("PYTHONPATH", "")])
    env["MRVIZ_TMPDIR"] = str(tmp)
    return env


def _session_alive(sid: int) -> list[str]:
    out = subprocess.run(["ps", "-o", "pid=,sid=,comm=", "-e"], capture_output=True,
                         text=True).stdout
    return [ln for ln in out.splitlines() if ln.split()[1] == str(sid)]


def _wait_for(path: str, proc, timeout: float = 90) -> None:
    end = time.monotonic() + timeout
    while not os.path.exists(path):
        if proc.poll() is not None:
            raise AssertionError(f"the job ended before {path}: {proc.communicate()}")
        if time.monotonic() > end:
            proc.kill()
            raise AssertionError(f"{path} never appeared")
        time.sleep(0.05)


@pytest.mark.parametrize("phase,how", [
    (phase, how) for phase in ("map", "reduce", "publish")
    for how in ("SIGINT to the group", "SIGTERM to the driver")] + [
    ("map", "SIGTERM to the group")])
def test_signal_at_each_phase_leaves_nothing(tmp_path, phase, how):
    tmp, flags, out_dir = tmp_path / "tmp", tmp_path / "flags", tmp_path / "out"
    for d in (tmp, flags, out_dir):
        d.mkdir()
    out = out_dir / "result"
    proc = subprocess.Popen([sys.executable, "-c", RUNNER, phase, str(flags), str(out)],
                            env=_env(tmp), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    _wait_for(str(flags / phase), proc)
    sig = signal.SIGINT if how.startswith("SIGINT") else signal.SIGTERM
    if how.endswith("group"):
        os.killpg(proc.pid, sig)
    else:
        os.kill(proc.pid, sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == (130 if sig == signal.SIGINT else 143), err
    assert "Traceback" not in err and "Error" not in err, err
    assert err.strip().splitlines()[-1] in ("mrviz: interrupted", "mrviz: terminated")
    assert os.listdir(tmp) == [], "temporary files left"
    assert os.listdir(out_dir) == [], "an output or a partial output left"
    deadline = time.monotonic() + 10
    while _session_alive(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _session_alive(proc.pid) == [], "worker processes left running"


def test_cli_sigterm_exits_143_and_cleans_up(tmp_path, data_dir):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    out = tmp_path / "b.png"
    proc = subprocess.Popen(
        [sys.executable, "-m", "mrviz.cli", "render", os.path.join(data_dir, "bunny.obj"),
         "-o", str(out), "--size", "4096x4096", "--supersample", "4", "--workers", "2",
         "--no-progress"], env=_env(tmp), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True, start_new_session=True)
    # wait until the job's work directory exists (the map phase has started)
    end = time.monotonic() + 90
    while not os.listdir(tmp) and proc.poll() is None and time.monotonic() < end:
        time.sleep(0.05)
    assert proc.poll() is None, proc.communicate()
    time.sleep(0.5)
    os.kill(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    # one line; before it, on a cold numba cache, the one compile notice
    *before, last = err.strip().splitlines()
    assert last == "mrviz: terminated" and before in ([], [COMPILE_NOTICE]), err
    assert os.listdir(tmp) == []
    assert sorted(os.listdir(tmp_path)) == ["tmp"]


# --------------------------------------------------------------------------- limits


def _cli(args, tmp_path, timeout=120, env=None):
    e = _env(tmp_path)
    e.update(env or {})
    return subprocess.run([sys.executable, "-m", "mrviz.cli", *args], env=e,
                          capture_output=True, text=True, timeout=timeout, cwd=tmp_path)


def test_absurd_worker_count_is_refused_before_any_process_starts(tmp_path, data_dir):
    t0 = time.monotonic()
    r = _cli(["render", os.path.join(data_dir, "bunny.obj"), "-o", "b.png", "--size", "64x64",
              "--workers", "1000"], tmp_path)
    assert r.returncode == 2, r.stderr
    assert "--workers: at most" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "b.png").exists()
    assert time.monotonic() - t0 < 60  # refused, not run (a bound, not a speed claim)


def test_local_engine_starts_no_more_workers_than_tasks(tmp_path):
    """One task, eight workers allowed: one worker process is started."""
    import mrviz
    from mrviz.engines.local import LocalDriver
    from mrviz.engines.settings import resolve

    import jobs_for_tests as J

    started = []
    orig = LocalDriver._pool

    def spy(self, steps, tasks):
        ws = orig(self, steps, tasks)
        started.append(len(ws))
        return ws

    LocalDriver._pool = spy
    try:
        r = mrviz.engines.run_with(J.identity_job(J.splits(n_splits=1), reducers=1),
                                   resolve("local", workers=8))
    finally:
        LocalDriver._pool = orig
    assert started and max(started) == 1
    assert sum(len(o) for o in r.outputs) == 3000


def test_memory_budget_beyond_the_machine_is_refused(tmp_path):
    from mrviz.engines.settings import physical_memory

    ram = physical_memory()
    assert ram
    r = _cli(["baseline", "--size", "1M", "-o", "b", "--workers", "2", "--memory",
              f"{ram // 2 + (1 << 30)}"], tmp_path)
    assert r.returncode == 2 and "--memory:" in r.stderr and "per task" in r.stderr, r.stderr
    assert not (tmp_path / "b").exists()


@pytest.mark.parametrize("value", ["inf", "nan", "-inf"])
def test_non_finite_camera_angles_are_refused(tmp_path, value, data_dir):
    r = _cli(["render", os.path.join(data_dir, "bunny.obj"), "-o", "b.png", "--size", "32x32",
              f"--azimuth={value}", "--engine", "inline"], tmp_path)
    assert r.returncode == 2 and "--azimuth" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


# --------------------------------------------------------------------------- main modules

SCRIPT = textwrap.dedent("""
    import mrviz
    out = mrviz.baseline(size=1 << 20, output="out", engine="local", workers=2)
    print("ok", out.report["verify"]["ok"])
""")

JUPYTER_LIKE = textwrap.dedent("""
    # what IPython / Jupyter do: user code runs in a fresh __main__ module
    # object that has no __file__
    import sys, types
    main = types.ModuleType("__main__")
    sys.modules["__main__"] = main
    exec(compile(open(sys.argv[1]).read(), "<cell>", "exec"), main.__dict__)
""")


@pytest.mark.parametrize("how", ["script", "stdin", "-c", "jupyter-like"])
def test_python_calls_work_from_any_main_module(tmp_path, how):
    """The README's calls without an ``if __name__ == "__main__":`` guard."""
    script = tmp_path / "t.py"
    script.write_text(SCRIPT)
    argv = {"script": [str(script)], "stdin": ["-"], "-c": ["-c", SCRIPT],
            "jupyter-like": ["-c", JUPYTER_LIKE, str(script)]}[how]
    r = subprocess.run([sys.executable, *argv], input=SCRIPT if how == "stdin" else None,
                       env=_env(tmp_path), capture_output=True, text=True, timeout=300,
                       cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == ["ok", "True"]


# --------------------------------------------------------------------------- a full disk


@pytest.fixture
def small_disk(tmp_path):
    """A 4 MiB tmpfs mounted for the test (needs root; skipped, saying so, where
    mounting is impossible)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mnt)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip() or 'not root'}): "
                    "the full-disk cases did not run")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_baseline_input_that_cannot_fit_is_refused_before_writing(tmp_path, small_disk):
    r = _cli(["baseline", "--size", "3M", "-o", "b", "--engine", "inline"], tmp_path,
             env={"MRVIZ_TMPDIR": str(small_disk)})
    assert r.returncode == 2, r.stderr
    assert "needs 6 MiB there" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert os.listdir(small_disk) == [] and not (tmp_path / "b").exists()


def test_map_output_that_cannot_fit_is_refused_before_the_job(tmp_path, small_disk):
    from mrviz.jobs.baseline import generate

    generate(str(tmp_path / "in.bin"), 6 << 20)
    r = _cli(["baseline", "--input", "in.bin", "-o", "b", "--engine", "local"], tmp_path,
             env={"MRVIZ_TMPDIR": str(small_disk)})
    assert r.returncode == 2, r.stderr
    assert "map output needs about 6.0 MiB" in r.stderr
    assert os.listdir(small_disk) == [] and not (tmp_path / "b").exists()


def test_disk_filling_up_mid_job_fails_it_and_leaves_nothing(tmp_path, small_disk):
    """The estimate passes (scratch elsewhere) but the output's disk fills in
    the reduce tasks: one line, exit 1, no partial output and no temporary."""
    from mrviz.jobs.baseline import generate

    generate(str(tmp_path / "in.bin"), 6 << 20)
    out = small_disk / "b"
    r = _cli(["baseline", "--input", "in.bin", "-o", str(out), "--engine", "local",
              "--workers", "2", "--max-attempts", "2", "--no-progress"], tmp_path)
    assert r.returncode == 1, r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("mrviz: job failed:")
    assert "No space left on device" in r.stderr and "Traceback" not in r.stderr
    assert os.listdir(small_disk) == []
    assert os.listdir(tmp_path / "tmp") == [] if (tmp_path / "tmp").exists() else True


# --------------------------------------------------------------------------- Spark


def test_spark_failed_job_and_unreachable_master_are_one_line(tmp_path):
    runner = textwrap.dedent("""
        import sys, mrviz, jobs_for_tests as J
        from mrviz.errors import JobFailed
        try:
            mrviz.run(J.identity_job(J.splits(fail_dir=sys.argv[1], fail_mode="always")),
                      engine="spark", workers=2, max_attempts=2)
        except JobFailed as e:
            print("mrviz: job failed:", e, file=sys.stderr)
            sys.exit(1)
    """)
    (tmp_path / "f").mkdir()
    r = subprocess.run([sys.executable, "-c", runner, str(tmp_path / "f")], env=_env(tmp_path),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 1
    assert r.stderr.strip() == "mrviz: job failed: RuntimeError: injected failure in split " \
        + r.stderr.strip()[-1], r.stderr
    # the task directories of the failed attempts are gone, Spark's own too
    assert sorted(os.listdir(tmp_path)) == ["f"]
    t0 = time.monotonic()
    r = _cli(["baseline", "--size", "1M", "-o", "b", "--engine", "spark",
              "--spark-master", "spark://127.0.0.1:9"], tmp_path)
    assert r.returncode == 2
    assert r.stderr.strip() == ("mrviz: error: --spark-master spark://127.0.0.1:9: cannot "
                                "connect (Connection refused)")
    assert time.monotonic() - t0 < 60


def test_spark_cluster_command_errors_and_remembered_ports(tmp_path):
    r = _cli(["spark-cluster", "run", "--", "/missing-command"], tmp_path)
    assert r.returncode == 2 and "/missing-command: no such command" in r.stderr
    state = str(tmp_path / "state")
    r = _cli(["spark-cluster", "--webui-port", "0", "--port", "0", "--state-dir", state,
              "--workers", "1", "start"], tmp_path, timeout=200)
    try:
        assert r.returncode == 0, r.stdout + r.stderr
        url = r.stdout.split(":", 3)
        url = r.stdout.split()[0].rstrip(":")
        s = _cli(["spark-cluster", "--state-dir", state, "status"], tmp_path)
        assert s.returncode == 0 and s.stdout.strip() == f"{url}: 1 workers alive", s.stdout
    finally:
        st = _cli(["spark-cluster", "--state-dir", state, "stop"], tmp_path)
    assert st.returncode == 0 and st.stdout.strip() == f"{url}: stopped"
    s = _cli(["spark-cluster", "--state-dir", state, "status"], tmp_path)
    assert s.returncode == 1
