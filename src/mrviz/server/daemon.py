"""The warm server's process: ``python -m mrviz.server.daemon DIR FINGERPRINT``.

It listens first (so the client that started it can connect at once), then
warms up (imports every command and job, loads every kernel numba has cached
for this machine), then greets its clients. For each command it forks a child
that takes the client's standard streams, working directory, environment and
umask and runs :func:`mrviz.cli.run_in_process`; the child sends its exit
status to the client itself, so a command finishes and reports even if the
server is killed meanwhile. The server stays single-threaded (it forks), reaps
its children, sends SIGTERM to a command whose client has gone, reloads newly
cached kernels between commands, and exits after ``MRVIZ_SERVER_IDLE`` seconds
(default 600) without a command, or when a server of a newer install starts.

Two engines are kept warm in a *host* of their own, a child of the server that
runs their commands one at a time in its main thread (:class:`EngineHost`):
``spark`` (its driver JVM, SparkContext and Python workers) and ``dask``
without a scheduler (the engine's own ``LocalCluster``: scheduler, nannies and
worker processes). A host exits with the server.
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import socket
import sys
import time

from mrviz.server import protocol


class Server:
    def __init__(self, directory: str, fp: str, idle: float):
        self.directory, self.fp, self.idle = directory, fp, idle
        self.path = protocol.socket_path(directory, fp)
        self.listener: socket.socket | None = _listen(self.path)
        self._inode = os.stat(self.path).st_ino
        self.children: dict[int, socket.socket] = {}  # command pid -> its client
        self.started = time.time()
        self.last_active = time.monotonic()
        self.commands = 0
        self.kernels = 0
        self.hosts: dict[str, EngineHost] = {}  # engine -> its host
        self.why = ""
        self.stopping = False
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_w, False)
        signal.set_wakeup_fd(self._wake_w)
        signal.signal(signal.SIGCHLD, lambda *a: None)
        signal.signal(signal.SIGTERM, self._on_term)
        signal.signal(signal.SIGINT, signal.SIG_IGN)

    def _on_term(self, *a) -> None:
        self.stopping = True
        self.why = "SIGTERM"

    # ------------------------------------------------------------------ warm-up
    def warm(self) -> None:
        import mrviz.cli as cli
        from mrviz.engines.kernel_cache import import_everything, load_cached

        t = time.perf_counter()
        cli.build_parser()  # every command and, through them, the jobs and kernels
        import_everything()
        t1 = time.perf_counter()
        self.kernels = load_cached()
        _retire_other_servers(self.directory, self.path)
        self.last_active = time.monotonic()
        _log(f"server {os.getpid()} ready: imports {t1 - t:.2f} s, {self.kernels} kernels "
             f"loaded in {time.perf_counter() - t1:.2f} s")

    # ------------------------------------------------------------------ loop
    def serve(self) -> None:
        while True:
            self._reap()
            if self.stopping:
                if self.listener is not None:
                    _log(f"server {os.getpid()} stops: {self.why or 'asked to'}")
                self.close()  # new commands start a new server (or run in-process)
                if not self._running():
                    return
            conns = list(self.children.values())
            hosts = list(self.hosts.items())
            ctrls = {h.ctrl for _, h in hosts}
            for _, h in hosts:
                conns += [h.ctrl] + ([h.conn] if h.conn is not None else [])
            wait = 1.0 if self._running() else max(0.05, self.idle - (
                time.monotonic() - self.last_active))
            listening = [self.listener] if self.listener is not None else []
            ready, _, _ = select.select([*listening, self._wake_r, *conns], [], [], wait)
            if not ready and not self._running() and \
                    time.monotonic() - self.last_active > self.idle:
                self.stopping = True  # nobody waiting, nothing running, idle long enough
                self.why = f"idle for {self.idle:.0f} s"
                continue
            if self._wake_r in ready:
                os.read(self._wake_r, 4096)
            for engine, h in hosts:
                if h.ctrl in ready:
                    if not h.done() and self.hosts.get(engine) is h:
                        del self.hosts[engine]  # gone; the engine's next command makes one
                    self.last_active = time.monotonic()
            for conn in conns:
                if conn in ready and conn not in ctrls:
                    self._client_gone(conn)
            if listening and self.listener in ready:
                try:
                    conn, _ = self.listener.accept()
                except OSError:
                    continue
                self._handle(conn)

    def _handle(self, conn: socket.socket) -> None:
        if protocol.peer_uid(conn) != os.getuid():
            conn.close()
            return
        try:
            conn.settimeout(10.0)
            protocol.send(conn, {"fingerprint": self.fp, "pid": os.getpid()})
            msg, fds = protocol.recv(conn, max_fds=3)
        except (OSError, ValueError):
            conn.close()
            return
        cmd = (msg or {}).get("cmd")
        try:
            if cmd == "run" and len(fds) == 3:
                self.last_active = time.monotonic()
                engine = hosted_engine(msg)
                if engine is not None and self._host(engine, conn, msg, fds):
                    return
                self._run(conn, msg, fds)
                return
            if cmd == "status":
                protocol.send(conn, self.status())
            elif cmd == "stop":
                self.stopping = True
                protocol.send(conn, {"stopping": True, "pid": os.getpid(),
                                     "running": len(self.children)})
            elif cmd == "retire":
                self.stopping = True
                self.why = "a server of a newer install started"
        except OSError:
            pass
        finally:
            for fd in fds:
                os.close(fd)
        conn.close()

    def _running(self) -> bool:
        return bool(self.children) or any(h.conn is not None for h in self.hosts.values())

    def _sockets(self) -> list[socket.socket]:
        """Every socket the server holds: a forked process closes them all."""
        held = [c for c in (self.listener, *self.children.values()) if c is not None]
        for h in self.hosts.values():
            held += [h.ctrl] + ([h.conn] if h.conn is not None else [])
        return held

    def _host(self, engine: str, conn: socket.socket, msg: dict, fds: list[int]) -> bool:
        """Hand a command to ``engine``'s host (started on its first command);
        False when the host is busy or was started for another environment."""
        host = self.hosts.get(engine)
        if host is None:
            # the host must hold no descriptor of this command (its pipes would
            # stay open after it) nor of the server's
            host = self.hosts[engine] = EngineHost(engine, msg, [conn, *self._sockets()], fds)
        if not host.accepts(msg):
            return False
        try:
            host.take(conn, msg, fds)
        except OSError:
            host.stop()
            del self.hosts[engine]
            return False
        for fd in fds:
            os.close(fd)
        fds.clear()
        self.commands += 1
        return True

    def status(self) -> dict:
        return {"pid": os.getpid(), "fingerprint": self.fp, "socket": self.path,
                "started": self.started, "uptime": time.time() - self.started,
                "idle": time.monotonic() - self.last_active if not self.children else 0.0,
                "idle_limit": self.idle, "commands": self.commands,
                "running": sorted([*self.children, *(
                    h.pid for h in self.hosts.values() if h.conn is not None)]),
                "spark_host": self.hosts["spark"].pid if "spark" in self.hosts else None,
                "dask_host": self.hosts["dask"].pid if "dask" in self.hosts else None,
                "kernels": self.kernels,
                "mrviz": os.path.dirname(os.path.dirname(os.path.abspath(__file__)))}

    def _run(self, conn: socket.socket, msg: dict, fds: list[int]) -> None:
        conn.settimeout(None)
        pid = os.fork()
        if pid == 0:  # the command's process
            code = 1
            try:
                for c in self._sockets():
                    c.close()
                signal.set_wakeup_fd(-1)
                os.close(self._wake_r)
                os.close(self._wake_w)
                code = _child(msg, fds)
            finally:
                try:
                    protocol.send(conn, {"exit": code})
                except OSError:
                    pass
                os._exit(code)
        for fd in fds:
            os.close(fd)
        fds.clear()
        self.commands += 1
        self.children[pid] = conn
        try:
            protocol.send(conn, {"pid": pid})
        except OSError:
            pass

    def _client_gone(self, conn: socket.socket) -> None:
        """A client's connection is readable: it closed (the command has nobody
        to report to), so the command is stopped as SIGTERM stops it."""
        try:
            data = conn.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if data:
            return
        pids = [pid for pid, c in self.children.items() if c is conn]
        pids += [h.pid for h in self.hosts.values() if h.conn is conn]
        for pid in pids:
            try:
                os.kill(pid, signal.SIGTERM)
            except ProcessLookupError:
                pass

    def _reap(self) -> None:
        while self.children:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                return
            if pid == 0:
                return
            engine = next((e for e, h in self.hosts.items() if h.pid == pid), None)
            if engine is not None:
                h = self.hosts.pop(engine)
                if h.conn is not None:  # died during a command
                    code = os.waitstatus_to_exitcode(status)
                    with contextlib.suppress(OSError):
                        protocol.send(h.conn, {"exit": 128 - code if code < 0 else code or 1})
                    h.conn.close()
                h.ctrl.close()
                continue
            conn = self.children.pop(pid, None)
            if conn is None:
                continue
            code = os.waitstatus_to_exitcode(status)
            try:  # the child reports itself; this covers a child killed by a signal
                protocol.send(conn, {"exit": 128 - code if code < 0 else code})
            except OSError:
                pass
            conn.close()
            self.last_active = time.monotonic()
            self._refresh_kernels()

    def _refresh_kernels(self) -> None:
        """Load what the last command compiled, so the next one forks with it."""
        from mrviz.engines.kernel_cache import load_cached

        try:
            self.kernels += load_cached()
        except Exception:  # noqa: BLE001 - a cache being written; next time
            pass

    def shutdown(self) -> None:
        """At exit: each host stops what it keeps (SparkContext, LocalCluster)
        and exits too."""
        self.close()
        hosts = list(self.hosts.values())
        self.hosts.clear()
        for h in hosts:
            h.stop()
        for h in hosts:
            with contextlib.suppress(ChildProcessError):
                os.waitpid(h.pid, 0)

    def close(self) -> None:
        """Stop listening; remove the socket if it is still this server's."""
        if self.listener is None:
            return
        try:
            if os.stat(self.path).st_ino == self._inode:
                os.unlink(self.path)
        except OSError:
            pass
        self.listener.close()
        self.listener = None


def _log(text: str) -> None:
    """A line in the server's log (its standard error: ``server-FP.log``)."""
    print(time.strftime("%Y-%m-%d %H:%M:%S ") + text, file=sys.stderr, flush=True)


def _listen(path: str) -> socket.socket:
    """Listen on ``path``: bound under a temporary name, then renamed into
    place, so a client never connects to a half-made socket."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    tmp = f"{path}.tmp-{os.getpid()}"
    try:
        protocol.unix_call(s, "bind", tmp)
        os.chmod(tmp, 0o600)
        s.listen(64)
        os.replace(tmp, path)
    except BaseException:
        s.close()
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return s


def _retire_other_servers(directory: str, mine: str) -> None:
    """Ask servers of other installs (older fingerprints) to exit when idle."""
    for name in os.listdir(directory):
        p = os.path.join(directory, name)
        if not (name.startswith("server-") and name.endswith(".sock")) or p == mine:
            continue
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(2.0)
        try:
            protocol.unix_call(s, "connect", p)
            protocol.recv(s)
            protocol.send(s, {"cmd": "retire"})
        except OSError:
            try:
                os.unlink(p)  # nobody listens: a killed server's socket
            except OSError:
                pass
        except ValueError:
            pass
        finally:
            s.close()


def _child(msg: dict, fds: list[int]) -> int:
    """Become the command's process: its streams, directory, environment; run it."""
    _adopt(msg, fds)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGCHLD, signal.SIG_DFL)
    signal.signal(signal.SIGHUP, signal.SIG_DFL)
    from mrviz.engines import forkserver

    forkserver.use_fork()  # workers forked from this warm process
    import atexit

    code = _run_cli(msg["argv"])
    try:
        atexit._run_exitfuncs()
    except BaseException:  # noqa: BLE001 - a closed pipe at exit
        pass
    return code


def _adopt(msg: dict, fds: list[int]) -> None:
    """Take the client's standard streams (``fds``: its 0, 1, 2), working
    directory, umask and environment."""
    import tempfile

    sys.stdout.flush()
    sys.stderr.flush()
    for target, fd in enumerate(fds):
        os.dup2(fd, target)
        os.close(fd)
    _streams()
    os.chdir(msg["cwd"])
    os.umask(int(msg.get("umask", 0o022)))
    _set_environ(msg["env"])
    tempfile.tempdir = None  # re-read TMPDIR


def _set_environ(env: dict) -> None:
    if os.environ != env:
        os.environ.clear()
        os.environ.update(env)


def _streams() -> None:
    """``sys.stdin/stdout/stderr`` anew over descriptors 0, 1, 2 (line-buffered
    on a terminal, as a fresh interpreter's)."""
    sys.stdin = _text_stream(0, "r")
    sys.stdout = _text_stream(1, "w")
    sys.stderr = _text_stream(2, "w", errors="backslashreplace")
    sys.__stdin__, sys.__stdout__, sys.__stderr__ = sys.stdin, sys.stdout, sys.stderr


def _run_cli(argv: list[str]) -> int:
    """:func:`mrviz.cli.run_in_process` as the ``mrviz`` process would run it:
    ``sys.argv`` set, ``SystemExit`` (argparse) and stray exceptions turned
    into an exit status, the streams flushed."""
    import mrviz.cli as cli

    sys.argv = ["mrviz", *argv]
    try:
        code = cli.run_in_process(list(argv))
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        if e.code is not None and not isinstance(e.code, int):
            print(e.code, file=sys.stderr)
    except BaseException:  # noqa: BLE001 - as an uncaught exception would be
        import traceback

        traceback.print_exc()
        code = 1
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except BaseException:  # noqa: BLE001 - a closed pipe
        pass
    return int(code)


# ---------------------------------------------------------------------- engine hosts

#: Environment that a Spark host's JVM and Python workers were started with and
#: that a command must share to run there (the rest is per command).
_SPARK_PER_COMMAND = ("MRVIZ_TMPDIR", "MRVIZ_SPARK_MASTER", "MRVIZ_SERVER",
                      "MRVIZ_COMPILE_NOTICE", "MRVIZ_SPARK_EXECUTOR_WAIT")


def _spark_env(env: dict) -> dict:
    return {k: v for k, v in env.items()
            if k.startswith(("MRVIZ_", "SPARK_", "PYSPARK", "JAVA")) and
            not k.startswith(_SPARK_PER_COMMAND)}


def _dask_env(env: dict) -> dict:
    """Dask's configuration from the environment, read once when dask is
    imported: a command must share it to run in the Dask host. (Worker count,
    memory budget and ``$MRVIZ_TMPDIR`` are the engine's business: it starts a
    new cluster when they change.)"""
    return {k: v for k, v in env.items() if k.startswith("DASK_")}


def _spark_start() -> None:
    from mrviz.engines import spark

    try:
        spark.start_gateway()
    except Exception:  # noqa: BLE001 - no Java: every command then says so itself
        pass


def _spark_reset() -> None:
    from mrviz.engines import spark

    spark._stop_active_context()


def _dask_start() -> None:
    # the processes of the cluster that the first command starts must not
    # inherit its streams (its caller would wait for them to close): the
    # workers' fork server starts now, with the host's own
    from mrviz.engines import dask

    try:
        with dask.prestart_workers():
            pass
    except ImportError:  # no distributed: every command then says so itself
        pass


def _dask_reset() -> None:
    from mrviz.engines import dask

    dask.close_all()


#: engine -> (the environment a command must share with its host, what the host
#: does first, what it does after an interrupted command and at exit)
_HOSTED = {"spark": (_spark_env, _spark_start, _spark_reset),
           "dask": (_dask_env, _dask_start, _dask_reset)}


def _option(head: list[str], name: str) -> str | None:
    """The value of the last ``name VALUE`` or ``name=VALUE`` in ``head``."""
    value = None
    for a, b in zip(head, [*head[1:], None], strict=True):
        if a == name:
            value = b
        elif a.startswith(name + "="):
            value = a[len(name) + 1:]
    return value


def hosted_engine(msg: dict) -> str | None:
    """The engine whose host runs this command: ``spark`` for ``--engine
    spark``; ``dask`` for ``--engine dask`` without a scheduler
    (``--dask-scheduler`` or ``$MRVIZ_DASK_SCHEDULER``: such a command runs in
    a forked child and connects to that cluster); None for any other command
    and with ``--verbose`` (whose log settings are fixed when the JVM or the
    cluster starts)."""
    argv = msg.get("argv", [])
    head = argv[:argv.index("--")] if "--" in argv else argv
    env = msg["env"]
    if "--verbose" in head or env.get("MRVIZ_VERBOSE"):
        return None
    engine = _option(head, "--engine")
    if engine == "dask" and (_option(head, "--dask-scheduler") or
                             env.get("MRVIZ_DASK_SCHEDULER")):
        return None
    return engine if engine in _HOSTED else None


class EngineHost:
    """A child of the server that keeps an engine warm between its commands
    and runs them one at a time in its main thread, with each command's
    streams, directory and environment: for ``spark`` one driver JVM,
    SparkContext and its Python workers; for ``dask`` the engine's own
    ``LocalCluster`` (:mod:`mrviz.engines.dask` keeps it in the process, and
    starts another when the worker count, memory budget or scratch directory
    changes, or when a worker is lost for good). What the host starts before
    any command has the host's own streams (the JVM; the fork server that the
    cluster's workers come from), so that no process it keeps holds a
    command's streams open after the command.
    While it is busy, another command of the engine runs in a forked child as
    any command does. A command interrupted by SIGINT or SIGTERM stops what
    the host keeps after it (the next one starts afresh)."""

    def __init__(self, engine: str, msg: dict, close_in_child: list, fds_in_child: list[int]):
        self.engine = engine
        self.env = _HOSTED[engine][0](msg["env"])
        self.ctrl, child = socket.socketpair()
        self.conn: socket.socket | None = None
        self.pid = os.fork()
        if self.pid == 0:
            code = 0
            try:
                for c in close_in_child:
                    c.close()
                for fd in fds_in_child:
                    os.close(fd)
                self.ctrl.close()
                code = _host_main(child, msg, engine)
            finally:
                os._exit(code)
        child.close()

    def accepts(self, msg: dict) -> bool:
        return self.conn is None and _HOSTED[self.engine][0](msg["env"]) == self.env

    def take(self, conn: socket.socket, msg: dict, fds: list[int]) -> None:
        protocol.send(self.ctrl, msg, [conn.fileno(), *fds])
        self.conn = conn

    def done(self) -> bool:
        """The host said its command ended (True), or it is gone (False)."""
        try:
            reply, _ = protocol.recv(self.ctrl)
        except OSError:
            reply = None
        if self.conn is not None:
            self.conn.close()
            self.conn = None
        return reply is not None

    def stop(self) -> None:
        try:
            os.kill(self.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        self.ctrl.close()


def _host_main(ctrl: socket.socket, first: dict, engine: str) -> int:
    shared_env, start, reset = _HOSTED[engine]
    stop = []
    signal.signal(signal.SIGTERM, lambda *a: stop.append(True))
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGCHLD, signal.SIG_DFL)
    signal.set_wakeup_fd(-1)
    home = {k: v for k, v in os.environ.items()}
    home.update(shared_env(first["env"]))  # what the engine starts with: the caller's
    _set_environ(home)
    own = [os.dup(i) for i in (0, 1, 2)]
    start()
    while not stop:
        try:
            msg, fds = protocol.recv(ctrl, max_fds=4)
        except InterruptedError:
            continue
        except OSError:
            break
        if msg is None:
            break
        conn = socket.socket(fileno=fds[0])
        try:
            protocol.send(conn, {"pid": os.getpid()})
        except OSError:
            pass
        _adopt(msg, fds[1:])
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)  # the command's: Terminated
        code = 1
        try:
            code = _run_cli(msg["argv"])
        finally:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            signal.signal(signal.SIGTERM, lambda *a: stop.append(True))
            for i, fd in enumerate(own):
                os.dup2(fd, i)
            _streams()
            os.chdir("/")
            _set_environ(home)
            if code in (130, 143):
                reset()
        try:  # the server first: it must know the host is free before the next command
            protocol.send(ctrl, {"done": code})
        except OSError:
            break
        finally:
            with contextlib.suppress(OSError):
                protocol.send(conn, {"exit": code})
            conn.close()
    reset()
    return 0


def _text_stream(fd: int, mode: str, errors: str = "strict"):
    import io

    tty = os.isatty(fd)
    raw = io.FileIO(fd, mode, closefd=False)
    if mode == "r":
        return io.TextIOWrapper(io.BufferedReader(raw), encoding="utf-8", errors=errors)
    return io.TextIOWrapper(io.BufferedWriter(raw), encoding="utf-8", errors=errors,
                            line_buffering=tty, write_through=(fd == 2))


def main(argv: list[str]) -> int:
    directory, fp = argv[0], argv[1]
    idle = float(os.environ.get("MRVIZ_SERVER_IDLE", protocol.DEFAULT_IDLE))
    try:
        protocol.check_private(directory)
    except protocol.Unusable as e:
        print(f"mrviz server: {e}", file=sys.stderr)
        return 2
    server = Server(directory, fp, idle)
    try:
        server.warm()
        server.serve()
    finally:
        server.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
