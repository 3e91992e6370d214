"""``mrviz server status|stop|start``: see, end or start this user's warm server."""

from __future__ import annotations

import argparse
import json
import os
import socket
import time

from mrviz.errors import InputError


def register(sub) -> None:
    p = sub.add_parser(
        "server",
        help="see, stop or start the warm server that runs mrviz commands",
        description="Every mrviz command runs in a warm server (one per user and install, "
        "started on first use, exiting after $MRVIZ_SERVER_IDLE seconds without a command, "
        "default 600), which holds numpy, numba and the compiled kernels loaded; a command "
        "then starts in milliseconds. MRVIZ_SERVER=0 or --no-server runs a command in its "
        "own process instead.",
    )
    p.add_argument("action", choices=["status", "stop", "start"])
    p.add_argument("--json", action="store_true", help="status as JSON")
    p.set_defaults(func=run)


def _servers(directory: str) -> list[str]:
    try:
        names = sorted(os.listdir(directory))
    except OSError:
        return []
    return [os.path.join(directory, n) for n in names
            if n.startswith("server-") and n.endswith(".sock")]


def _ask(path: str, request: dict) -> dict | None:
    from mrviz.server import protocol

    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(5.0)
    try:
        protocol.unix_call(s, "connect", path)
        if protocol.peer_uid(s) != os.getuid():
            return None
        hello, _ = protocol.recv(s)
        if hello is None:
            return None
        protocol.send(s, request)
        reply, _ = protocol.recv(s)
        return reply
    except (OSError, ValueError):
        return None
    finally:
        s.close()


def run(args: argparse.Namespace) -> int:
    from mrviz.server import client, protocol

    try:
        directory = protocol.server_dir()
    except protocol.Unusable as e:
        raise InputError(f"server: {e}") from None
    if args.action == "start":
        if not protocol.enabled(["start"]):
            raise InputError("server: MRVIZ_SERVER=0 is set")
        sock = client.connect(directory, protocol.fingerprint(), start=True)
        if sock is None:
            raise InputError(f"server: could not start a server in {directory}")
        sock.close()
        args.action = "status"
    found = [(p, _ask(p, {"cmd": "status" if args.action == "status" else "stop"}))
             for p in _servers(directory)]
    live = [(p, r) for p, r in found if r is not None]
    if args.json:
        print(json.dumps([r for _, r in live], indent=1))
        return 0
    if not live:
        print(f"no mrviz server running (sockets in {directory})")
        return 0
    current = protocol.fingerprint()
    for path, r in live:
        if args.action == "stop":
            print(f"stopping server {r.get('pid', '?')}"
                  + (f" after its {r['running']} running command(s)" if r.get("running")
                     else ""))
            continue
        state = (f"running {len(r['running'])} command(s)" if r["running"]
                 else f"idle {r['idle']:.0f} s of {r['idle_limit']:.0f} s")
        which = "this install" if r["fingerprint"] == current else "another install (retiring)"
        print(f"server {r['pid']}: {which}, up {_ago(r['uptime'])}, {r['commands']} "
              f"command(s) served, {state}, {r['kernels']} kernels loaded\n"
              f"  socket {path}\n  mrviz {r['mrviz']}"
              + (f"\n  Spark context held by process {r['spark_host']}" if r.get("spark_host")
                 else "")
              + (f"\n  Dask LocalCluster held by process {r['dask_host']}" if r.get("dask_host")
                 else ""))
    if args.action == "stop":
        _wait_gone([p for p, _ in live])
    return 0


def _ago(seconds: float) -> str:
    return time.strftime("%H:%M:%S", time.gmtime(seconds))


def _wait_gone(paths: list[str], timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and any(os.path.exists(p) for p in paths):
        time.sleep(0.05)
