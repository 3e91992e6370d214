"""The ``mrviz`` command's side of the warm server (standard library only).

:func:`run` connects to this user's server for this installation (starting
one if there is none), hands it the command with this process's standard
streams, forwards SIGINT, SIGTERM and SIGHUP to the process that runs the
command, and returns its exit status. Whenever the server cannot be used
(disabled, no private directory, a socket that does not answer, another
user's socket) it returns ``None`` and the caller runs the command
in-process, so a command never fails for the server's sake.
"""

from __future__ import annotations

import fcntl
import os
import signal
import socket
import subprocess
import sys
import time

from mrviz.server import protocol

#: Seconds to wait for a server's greeting (a new server imports numpy, numba
#: and mrviz first) before running the command in-process instead.
GREETING_TIMEOUT = 60.0

_FORWARDED = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def run(argv: list[str]) -> int | None:
    """Run ``mrviz ARGV`` through the warm server; its exit status, or None
    when the command must run in-process."""
    if not protocol.enabled(argv):
        return None
    try:
        d = protocol.server_dir()
        fp = protocol.fingerprint()
        sock = connect(d, fp, start=True)
    except (protocol.Unusable, OSError, ValueError) as e:
        _debug(f"in-process: {e}")
        return None
    if sock is None:
        return None
    with sock:
        return _run_command(sock, argv)


def connect(directory: str, fp: str, start: bool) -> socket.socket | None:
    """A connection to the server of ``fp`` that has greeted us, or None. With
    ``start``, a missing or stale server is (re)started first, under a lock so
    that concurrent commands start only one."""
    path = protocol.socket_path(directory, fp)
    sock = _try_connect(path)
    if sock is None and start:
        with open(os.path.join(directory, "start.lock"), "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            sock = _try_connect(path)
            if sock is None:
                _remove_stale(path)
                proc = _spawn(directory, fp)
                deadline = time.monotonic() + 10.0
                while sock is None and time.monotonic() < deadline and proc.poll() is None:
                    time.sleep(0.01)
                    sock = _try_connect(path)
    if sock is None:
        return None
    if protocol.peer_uid(sock) != os.getuid():
        sock.close()
        raise protocol.Unusable(f"{path} belongs to another user")
    sock.settimeout(GREETING_TIMEOUT)
    try:
        hello, _ = protocol.recv(sock)
    except (OSError, ValueError):
        hello = None
    if not hello or hello.get("fingerprint") != fp:
        sock.close()
        return None
    sock.settimeout(None)
    return sock


def _try_connect(path: str) -> socket.socket | None:
    if not os.path.exists(path):
        return None
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        protocol.unix_call(s, "connect", path)
    except OSError:
        s.close()
        return None
    return s


def _remove_stale(path: str) -> None:
    """A socket nobody listens on (its server was killed): remove it."""
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


def _spawn(directory: str, fp: str) -> subprocess.Popen:
    """Start a server in the background, detached from this terminal (its
    output goes to ``server-FP.log`` beside the socket)."""
    log = os.path.join(directory, f"server-{fp}.log")
    with open(log, "ab") as out:
        return subprocess.Popen(
            [sys.executable, "-m", "mrviz.server.daemon", directory, fp],
            stdin=subprocess.DEVNULL, stdout=out, stderr=out, start_new_session=True,
            close_fds=True, cwd="/")


def _run_command(sock: socket.socket, argv: list[str]) -> int | None:
    request = {"cmd": "run", "argv": argv, "cwd": os.getcwd(), "env": dict(os.environ),
               "umask": _umask()}
    try:
        protocol.send(sock, request, [0, 1, 2])
        started, _ = protocol.recv(sock)
    except OSError as e:
        _debug(f"in-process: {e}")
        return None
    if not started or "pid" not in started:
        return None  # the server did not take the command: nothing has run yet
    pid = int(started["pid"])

    def forward(signum, frame):
        try:
            os.kill(pid, signum)
        except ProcessLookupError:
            pass

    previous = {s: signal.signal(s, forward) for s in _FORWARDED}
    try:
        while True:
            try:
                msg, _ = protocol.recv(sock)
            except InterruptedError:
                continue
            except OSError:
                msg = None
            if msg is None:
                print("mrviz: the warm server stopped during the command; its exit status "
                      "is unknown (run with MRVIZ_SERVER=0 to run it in-process)",
                      file=sys.stderr)
                return 1
            if "exit" in msg:
                return int(msg["exit"])
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _debug(text: str) -> None:
    if os.environ.get("MRVIZ_VERBOSE") or os.environ.get("MRVIZ_SERVER_DEBUG"):
        print(f"mrviz: server: {text}", file=sys.stderr)
