"""The warm server (issue 18): a command run through it behaves as the same
command run in its own process — exit status, standard streams, working
directory, environment, signals, the bytes it writes — and every fault
(a stale or foreign socket, a server killed mid-command, another install's
server, two commands at once, a directory that cannot hold a socket) ends
with the command run correctly or one clear line, never a hang.

The truth each test checks against is the in-process run (``MRVIZ_SERVER=0``)
of the same command, or what a user would see: a status, a file, a line.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
SRC = os.path.join(os.path.dirname(HERE), "src")


def _soup(path, n=2000, seed=0) -> str:
    from mrviz.io.soup import write_soup

    rng = np.random.default_rng(seed)
    c = rng.random((n, 1, 3)).astype(np.float32)
    tris = c + 0.04 * rng.standard_normal((n, 3, 3)).astype(np.float32)
    write_soup(str(path), tris)
    return str(path)


@pytest.fixture
def server_env(tmp_path):
    """An environment whose commands go through a server of their own
    (a private socket directory under ``tmp_path``); the server is stopped
    afterwards."""
    d = tmp_path / "srv"
    d.mkdir(mode=0o700)
    env = dict(os.environ)
    env.update(MRVIZ_SERVER="1", MRVIZ_SERVER_DIR=str(d), MRVIZ_SERVER_IDLE="120",
               MRVIZ_TMPDIR=str(tmp_path / "scratch"),
               PYTHONPATH=os.pathsep.join([SRC, env.get("PYTHONPATH", "")]))
    (tmp_path / "scratch").mkdir()
    yield env
    subprocess.run([sys.executable, "-m", "mrviz.cli", "server", "stop"], env=env,
                   capture_output=True, timeout=60)


def _mrviz(args, env, cwd, **kw):
    return subprocess.run([sys.executable, "-m", "mrviz.cli", *args], env=env, cwd=cwd,
                          capture_output=True, text=True, timeout=kw.pop("timeout", 180), **kw)


def _status(env) -> list[dict]:
    r = subprocess.run([sys.executable, "-m", "mrviz.cli", "server", "status", "--json"],
                       env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def _in_process(env) -> dict:
    e = dict(env)
    e["MRVIZ_SERVER"] = "0"
    return e


def test_a_command_through_the_server_is_the_in_process_command(tmp_path, server_env):
    soup = _soup(tmp_path / "s.soup")
    args = ["render", soup, "--size", "96x64", "--no-progress", "--azimuth", "30"]
    ref = _mrviz([*args, "-o", "ref.png"], _in_process(server_env), tmp_path)
    assert ref.returncode == 0, ref.stderr
    for i in range(2):  # the first starts the server, the second finds it
        r = _mrviz([*args, "-o", f"out{i}.png"], server_env, tmp_path)
        assert r.returncode == 0, r.stderr
        assert r.stdout.replace(f"out{i}.png", "ref.png").split(",")[:3] == \
            ref.stdout.split(",")[:3]
        assert (tmp_path / f"out{i}.png").read_bytes() == (tmp_path / "ref.png").read_bytes()
    (s,) = _status(server_env)
    assert s["commands"] == 2 and s["pid"] != os.getpid()
    # relative paths were the caller's: the outputs are in tmp_path, not the server's cwd
    assert list(tmp_path.glob("out1*.report.json"))


def test_bad_input_and_option_errors_are_the_same_through_the_server(tmp_path, server_env):
    junk = tmp_path / "junk.soup"
    junk.write_bytes(b"\x01" * 35)
    for args in (["render", str(junk), "-o", "x.png"], ["render", "--size", "0x3", "a", "-o",
                                                         "x.png"], ["no-such-command"]):
        want = _mrviz(args, _in_process(server_env), tmp_path)
        got = _mrviz(args, server_env, tmp_path)
        assert (got.returncode, got.stdout, got.stderr) == \
            (want.returncode, want.stdout, want.stderr)
        assert got.returncode == 2 and len(got.stderr.strip().splitlines()) >= 1
    assert not (tmp_path / "x.png").exists()


def test_the_callers_environment_reaches_the_command(tmp_path, server_env):
    soup = _soup(tmp_path / "s.soup", n=50)
    env = dict(server_env)
    env["MRVIZ_TMPDIR"] = str(tmp_path / "no-such-dir" / "x")  # the caller's, not the server's
    want = _mrviz(["render", soup, "-o", "a.png", "--no-progress"], _in_process(env), tmp_path)
    got = _mrviz(["render", soup, "-o", "b.png", "--no-progress"], env, tmp_path)
    assert want.returncode == got.returncode
    assert got.stderr.replace("b.png", "a.png") == want.stderr


@pytest.mark.parametrize("sig,code,line", [(signal.SIGINT, 130, "mrviz: interrupted"),
                                           (signal.SIGTERM, 143, "mrviz: terminated")])
def test_signals_reach_the_job_and_clean_up(tmp_path, server_env, data_dir, sig, code, line):
    _mrviz(["server", "start"], server_env, tmp_path)
    out = tmp_path / "b.png"
    proc = subprocess.Popen([sys.executable, "-m", "mrviz.cli", "render",
                             os.path.join(data_dir, "bunny.obj"), "-o", str(out), "--size",
                             "4096x4096", "--supersample", "4", "--workers", "2",
                             "--no-progress"],
                            env=server_env, cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    scratch = tmp_path / "scratch"
    end = time.monotonic() + 60
    while not os.listdir(scratch) and proc.poll() is None and time.monotonic() < end:
        time.sleep(0.02)
    assert proc.poll() is None, proc.communicate()
    time.sleep(0.3)
    os.kill(proc.pid, sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    assert err.strip().splitlines()[-1] == line
    end = time.monotonic() + 10
    while os.listdir(scratch) and time.monotonic() < end:  # the job's own clean-up
        time.sleep(0.05)
    assert os.listdir(scratch) == []
    assert not out.exists()
    (s,) = _status(server_env)
    assert s["running"] == []  # the server lives on, the command is gone


def test_a_server_killed_mid_command_lets_the_command_finish(tmp_path, server_env):
    _mrviz(["server", "start"], server_env, tmp_path)
    (s,) = _status(server_env)
    out = tmp_path / "records"
    proc = subprocess.Popen([sys.executable, "-m", "mrviz.cli", "baseline", "--size", "256M",
                             "-o", str(out), "--no-progress"], env=server_env, cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    end = time.monotonic() + 60
    while not os.listdir(tmp_path / "scratch") and time.monotonic() < end:
        time.sleep(0.02)
    os.kill(s["pid"], signal.SIGKILL)
    _, e = proc.communicate(timeout=120)
    assert proc.returncode == 0, e
    assert (out / ".mrviz-output").exists()
    # the next command starts a new server over the dead one's socket
    r = _mrviz(["render", _soup(tmp_path / "s.soup", n=20), "-o", "p.png"], server_env,
               tmp_path)
    assert r.returncode == 0, r.stderr
    (s2,) = _status(server_env)
    assert s2["pid"] != s["pid"]


def test_stale_socket_and_foreign_directory(tmp_path, server_env):
    from mrviz.server import protocol

    soup = _soup(tmp_path / "s.soup", n=20)
    d = server_env["MRVIZ_SERVER_DIR"]
    env = dict(server_env)
    fp = subprocess.run([sys.executable, "-c", "from mrviz.server import protocol; "
                         "print(protocol.fingerprint())"], env=env, capture_output=True,
                        text=True).stdout.strip()
    stale = protocol.socket_path(d, fp)
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(stale)  # bound, never listening: what a killed server leaves
    s.close()
    r = _mrviz(["render", soup, "-o", "a.png"], env, tmp_path, timeout=60)
    assert r.returncode == 0, r.stderr
    assert len(_status(env)) == 1
    # a directory others may enter is never used: the command runs in-process
    open_dir = tmp_path / "open"
    open_dir.mkdir(mode=0o755)
    os.chmod(open_dir, 0o755)
    env2 = dict(env, MRVIZ_SERVER_DIR=str(open_dir))
    r = _mrviz(["render", soup, "-o", "b.png"], env2, tmp_path, timeout=60)
    assert r.returncode == 0, r.stderr
    assert os.listdir(open_dir) == []
    # nor a directory that cannot be made (no space, no permission): in-process
    env3 = dict(env, MRVIZ_SERVER_DIR="/proc/mrviz-cannot-be-made")
    r = _mrviz(["render", soup, "-o", "c.png"], env3, tmp_path, timeout=60)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "c.png").read_bytes() == (tmp_path / "a.png").read_bytes()


@pytest.mark.skipif(os.getuid() != 0, reason="needs root to listen as another user")
def test_a_socket_of_another_user_is_refused(tmp_path, server_env):
    from mrviz.server import protocol

    d = server_env["MRVIZ_SERVER_DIR"]
    fp = subprocess.run([sys.executable, "-c", "from mrviz.server import protocol; "
                         "print(protocol.fingerprint())"], env=server_env,
                        capture_output=True, text=True).stdout.strip()
    path = protocol.socket_path(d, fp)
    ready = tmp_path / "ready"
    impostor = subprocess.Popen([sys.executable, "-c", f"""
import os, socket, time
s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
s.bind({path!r})
os.setgid(65534); os.setuid(65534)  # nobody: the socket's peer credentials
s.listen(4)
open({str(ready)!r}, "w").close()
while True:
    c, _ = s.accept()
    c.sendall(b"\\x00\\x00\\x00\\x02{{}}")
    time.sleep(0.1)
"""])
    try:
        end = time.monotonic() + 30
        while not ready.exists() and time.monotonic() < end:
            time.sleep(0.02)
        soup = _soup(tmp_path / "s.soup", n=20)
        r = _mrviz(["render", soup, "-o", "a.png"], server_env, tmp_path, timeout=60)
        assert r.returncode == 0, r.stderr  # ran, in-process
        assert (tmp_path / "a.png").exists()
    finally:
        impostor.kill()
        impostor.wait()


def test_two_commands_at_once_and_another_install(tmp_path, server_env):
    a, b = _soup(tmp_path / "a.soup", seed=1), _soup(tmp_path / "b.soup", seed=2)
    procs = [subprocess.Popen([sys.executable, "-m", "mrviz.cli", "render", s, "-o", o,
                               "--no-progress"], env=server_env, cwd=tmp_path,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for s, o in ((a, "a.png"), (b, "b.png"))]
    for p in procs:
        _, err = p.communicate(timeout=180)
        assert p.returncode == 0, err
    for s, o in ((a, "a.png"), (b, "b.png")):
        r = _mrviz(["render", s, "-o", "ref-" + o, "--no-progress"], _in_process(server_env),
                   tmp_path)
        assert r.returncode == 0
        assert (tmp_path / o).read_bytes() == (tmp_path / ("ref-" + o)).read_bytes()
    first = _status(server_env)
    assert len(first) == 1
    # another install (here: another import-time environment) gets its own server, and
    # the old one retires
    other = dict(server_env, NUMBA_MRVIZ_TEST_MARKER="1")
    r = _mrviz(["render", a, "-o", "c.png"], other, tmp_path)
    assert r.returncode == 0, r.stderr
    end = time.monotonic() + 30
    while len(_status(other)) > 1 and time.monotonic() < end:
        time.sleep(0.1)
    (now,) = _status(other)
    assert now["pid"] != first[0]["pid"]


def test_idle_server_exits_and_stop_ends_it(tmp_path, server_env):
    env = dict(server_env, MRVIZ_SERVER_IDLE="1")
    r = _mrviz(["server", "start"], env, tmp_path)
    assert r.returncode == 0 and "server" in r.stdout, r.stderr
    end = time.monotonic() + 30
    while _status(env) and time.monotonic() < end:
        time.sleep(0.2)
    assert _status(env) == []
    assert not [n for n in os.listdir(env["MRVIZ_SERVER_DIR"]) if n.endswith(".sock")]
    r = _mrviz(["server", "start"], server_env, tmp_path)
    assert len(_status(server_env)) == 1
    r = _mrviz(["server", "stop"], server_env, tmp_path)
    assert r.returncode == 0 and "stopping" in r.stdout
    assert _status(server_env) == []


def test_disabled_server_runs_in_process(tmp_path, server_env):
    soup = _soup(tmp_path / "s.soup", n=20)
    for env, args in ((_in_process(server_env), []), (server_env, ["--no-server"])):
        r = _mrviz(["render", soup, "-o", "a.png", *args], env, tmp_path)
        assert r.returncode == 0, r.stderr
    assert _status(server_env) == []
    assert not [n for n in os.listdir(server_env["MRVIZ_SERVER_DIR"]) if n.endswith(".sock")]


def test_fingerprint_follows_the_install(tmp_path, monkeypatch):
    from mrviz.server import protocol

    base = protocol.fingerprint()
    monkeypatch.setenv("NUMBA_OPT", "2")
    assert protocol.fingerprint() != base
    monkeypatch.delenv("NUMBA_OPT")
    assert protocol.fingerprint() == base
    monkeypatch.setenv("MRVIZ_TMPDIR", str(tmp_path))  # read per command: same server
    assert protocol.fingerprint() == base


def test_spark_commands_share_one_context_in_the_server(tmp_path, server_env):
    """The Spark host keeps its SparkContext between commands (the second
    command's report shows no start-up), relative paths mean the caller's
    directory, and the bytes are the local engine's."""
    soup = _soup(tmp_path / "s.soup", n=500)
    ref = _mrviz(["render", "s.soup", "-o", "ref.png", "--size", "64x48"],
                 _in_process(server_env), tmp_path)
    assert ref.returncode == 0, ref.stderr
    startup = []
    for i in range(2):
        r = _mrviz(["render", "s.soup", "-o", f"sp{i}.png", "--size", "64x48", "--engine",
                    "spark", "--workers", "2", "--no-progress"], server_env, tmp_path,
                   timeout=300)
        assert r.returncode == 0, r.stderr
        assert (tmp_path / f"sp{i}.png").read_bytes() == (tmp_path / "ref.png").read_bytes()
        (path,) = tmp_path.glob(f"sp{i}*.report.json")
        report = json.loads(path.read_text())
        startup.append(report["spark_startup"])
    (s,) = _status(server_env)
    assert s["spark_host"] is not None and s["running"] == []
    assert startup[1] < 0.5 < startup[0]  # the first started Spark, the second found it
    assert os.path.exists(soup)
