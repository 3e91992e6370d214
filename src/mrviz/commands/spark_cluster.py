"""``mrviz spark-cluster``: a Spark standalone master and workers on 127.0.0.1."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile

from mrviz.commands._common import positive_int
from mrviz.errors import InputError

DEFAULT_STATE = os.path.join(tempfile.gettempdir(), "mrviz-spark-cluster")


def register(sub) -> None:
    p = sub.add_parser(
        "spark-cluster",
        help="start / stop a Spark standalone cluster on 127.0.0.1, or run a command on one",
        description="A Spark master and workers on 127.0.0.1 from the pyspark install's own "
        "classes. 'run -- CMD...' starts the cluster, runs CMD with MRVIZ_SPARK_MASTER set "
        "to its URL (the spark engine's default master), and stops the cluster again.",
    )
    p.add_argument("action", choices=["start", "stop", "status", "run"])
    p.add_argument("cmd", nargs=argparse.REMAINDER, help="with 'run': the command, after --")
    _add_options(p)
    p.set_defaults(func=run)


def _add_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workers", type=positive_int, default=2, help="worker processes (2)")
    p.add_argument("--cores", type=positive_int, default=1, help="cores per worker (1)")
    p.add_argument("--worker-memory", default="3g", help="memory per worker (3g)")
    p.add_argument("--port", type=int, default=None,
                   help="master port (7077; 0: a free one; status/stop: the one start used)")
    p.add_argument("--webui-port", type=int, default=None,
                   help="master web UI port (8080; 0: a free one; status/stop: as start)")
    p.add_argument("--state-dir", default=DEFAULT_STATE, help="pids and logs")


def run(args: argparse.Namespace) -> int:
    from mrviz.engines.spark_cluster import Cluster

    cmd = list(args.cmd)
    if args.action == "run" and "--" in cmd:
        # options written after 'run' (argparse's REMAINDER swallowed them)
        cut = cmd.index("--")
        sub = argparse.ArgumentParser(prog="mrviz spark-cluster run", add_help=False)
        _add_options(sub)
        sub.parse_args(cmd[:cut], namespace=args)
        cmd = cmd[cut + 1:]
    elif args.action != "run" and cmd:
        raise InputError(f"spark-cluster {args.action}: unexpected arguments {' '.join(cmd)}")
    if args.action in ("start", "run"):
        c = Cluster(args.state_dir, port=7077 if args.port is None else args.port,
                    webui_port=8080 if args.webui_port is None else args.webui_port)
    else:
        c = Cluster.remembered(args.state_dir, args.port, args.webui_port)
    if args.action == "run" and cmd:
        import shutil

        if shutil.which(cmd[0]) is None:
            raise InputError(f"spark-cluster run: {cmd[0]}: no such command (or not "
                             "executable)")
    if args.action == "start":
        c.start(args.workers, args.cores, args.worker_memory)
        print(f"{c.master_url}: master and {c.alive_workers()} workers up (logs in {c.state_dir})")
        return 0
    if args.action == "stop":
        c.stop()
        print(f"{c.master_url}: stopped")
        return 0
    if args.action == "status":
        n = c.alive_workers()
        print(f"{c.master_url}: {n} workers alive" if n else f"{c.master_url}: not running")
        return 0 if n else 1
    if not cmd:
        raise InputError("spark-cluster run: give the command after --")
    c.start(args.workers, args.cores, args.worker_memory)
    try:
        print(f"{c.master_url}: master and {c.alive_workers()} workers up", flush=True)
        env = dict(os.environ, MRVIZ_SPARK_MASTER=c.master_url)
        return subprocess.call(cmd, env=env)
    finally:
        c.stop()
        print(f"{c.master_url}: stopped", file=sys.stderr)
