"""A Spark standalone cluster on this machine, from the pyspark install itself.

Starts ``org.apache.spark.deploy.master.Master`` and N
``org.apache.spark.deploy.worker.Worker`` processes through pyspark's own
``bin/spark-class`` on 127.0.0.1, waits until the workers have registered, and
stops them again. State (pids, logs) lives in a directory, so ``start`` and
``stop`` can be separate commands.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import time
import urllib.request
from dataclasses import dataclass

from mrviz.errors import InputError, JobFailed


def spark_home() -> str:
    try:
        import pyspark
    except ImportError:
        raise InputError("the Spark cluster needs pyspark: pip install 'mrviz[spark]'") from None
    return os.path.dirname(os.path.abspath(pyspark.__file__))


@dataclass
class Cluster:
    """A running (or stopped) standalone cluster."""

    state_dir: str
    host: str = "127.0.0.1"
    port: int = 7077
    webui_port: int = 8080

    @property
    def master_url(self) -> str:
        return f"spark://{self.host}:{self.port}"

    def _state_file(self) -> str:
        return os.path.join(self.state_dir, "cluster.json")

    @classmethod
    def remembered(cls, state_dir: str, port: int | None = None,
                   webui_port: int | None = None) -> Cluster:
        """The cluster ``start`` left in ``state_dir`` (its ports), unless the
        ports are given; the defaults when nothing was started there."""
        try:
            with open(os.path.join(state_dir, "cluster.json")) as f:
                saved = json.load(f)
        except (OSError, ValueError):
            saved = {}
        return cls(state_dir, saved.get("host", "127.0.0.1"),
                   port if port is not None else int(saved.get("port", 7077)),
                   webui_port if webui_port is not None else int(saved.get("webui_port", 8080)))

    def _pidfile(self, name: str) -> str:
        return os.path.join(self.state_dir, f"{name}.pid")

    def _launch(self, name: str, args: list[str]) -> None:
        home = spark_home()
        env = dict(os.environ, SPARK_HOME=home, SPARK_LOCAL_IP=self.host,
                   SPARK_NO_DAEMONIZE="1")
        log = open(os.path.join(self.state_dir, f"{name}.log"), "wb")
        proc = subprocess.Popen([os.path.join(home, "bin", "spark-class"), *args], env=env,
                                stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)
        with open(self._pidfile(name), "w") as f:
            f.write(str(proc.pid))

    def start(self, workers: int = 2, cores: int = 1, memory: str = "3g",
              timeout: float = 90.0) -> None:
        """Start the master and ``workers`` workers; return when all registered.
        Port 0 means a free port, chosen here; the ports are remembered in the
        state directory for ``status`` and ``stop``."""
        os.makedirs(self.state_dir, exist_ok=True)
        if self.port == 0:
            self.port = _free_port(self.host)
        if self.webui_port == 0:
            self.webui_port = _free_port(self.host)
        if _port_open(self.host, self.port):
            raise InputError(f"{self.master_url}: something is already listening there")
        with open(self._state_file(), "w") as f:
            json.dump({"host": self.host, "port": self.port, "webui_port": self.webui_port}, f)
        self._launch("master", ["org.apache.spark.deploy.master.Master", "--host", self.host,
                                "--port", str(self.port), "--webui-port", str(self.webui_port)])
        deadline = time.time() + timeout
        while not _port_open(self.host, self.port):
            self._check_alive("master", deadline)
        for i in range(workers):
            self._launch(f"worker-{i}", ["org.apache.spark.deploy.worker.Worker",
                                         "--host", self.host, "--cores", str(cores),
                                         "--memory", memory, "--webui-port", "0",
                                         "--work-dir", os.path.join(self.state_dir, f"work-{i}"),
                                         self.master_url])
        while self.alive_workers() < workers:
            self._check_alive("master", deadline)

    def _check_alive(self, name: str, deadline: float) -> None:
        if time.time() > deadline:
            self.stop()
            log = os.path.join(self.state_dir, f"{name}.log")
            raise JobFailed(f"Spark {name} did not come up in time; see {log}")
        time.sleep(0.25)

    def alive_workers(self) -> int:
        """Workers registered with the master (from its JSON status page)."""
        try:
            url = f"http://{self.host}:{self.webui_port}/json/"
            with urllib.request.urlopen(url, timeout=2) as r:
                status = json.load(r)
        except (OSError, ValueError):
            return 0
        return sum(1 for w in status.get("workers", []) if w.get("state") == "ALIVE")

    def stop(self) -> None:
        """Stop every process this cluster started (workers first)."""
        if not os.path.isdir(self.state_dir):
            return
        names = sorted(n[:-4] for n in os.listdir(self.state_dir) if n.endswith(".pid"))
        for name in sorted(names, key=lambda n: n == "master"):
            path = self._pidfile(name)
            with open(path) as f:
                pid = int(f.read().strip() or 0)
            _kill_group(pid)
            os.remove(path)
        if os.path.exists(self._state_file()):
            os.remove(self._state_file())


def _free_port(host: str) -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _port_open(host: str, port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex((host, port)) == 0


def _kill_group(pid: int, grace: float = 10.0) -> None:
    if pid <= 0:
        return
    try:
        os.killpg(pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    deadline = time.time() + grace
    while time.time() < deadline:
        try:  # reap it if it is our own child (``run`` starts and stops in one process)
            if os.waitpid(pid, os.WNOHANG)[0] == pid:
                return
        except ChildProcessError:
            pass
        try:
            os.killpg(pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.1)
    try:
        os.killpg(pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
