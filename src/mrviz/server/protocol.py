"""What the client and the warm server share: the socket's directory and name,
the installation's fingerprint, and the message framing. Standard library
only: the client imports this before anything else."""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import socket
import stat
import struct
import sys

#: Seconds a server without commands waits before it exits.
DEFAULT_IDLE = 600.0

#: Environment variables read when numba or mrviz is imported: a server started
#: under other values would not run the command as an in-process run would.
_IMPORT_ENV_PREFIXES = ("NUMBA_", "PYTHON", "LD_PRELOAD", "LD_LIBRARY_PATH")

_HEADER = struct.Struct("!I")
MAX_MESSAGE = 64 << 20


class Unusable(Exception):
    """The server cannot be used here (the command then runs in-process)."""


def enabled(argv: list[str]) -> bool:
    """Whether a command may go through the server: not with ``MRVIZ_SERVER=0``
    or ``--no-server``, and never ``mrviz server ...`` itself."""
    if os.environ.get("MRVIZ_SERVER", "1").strip().lower() in ("0", "no", "off", "false"):
        return False
    head = argv[:argv.index("--")] if "--" in argv else argv
    return "--no-server" not in head and not (argv and argv[0] == "server")


def server_dir(create: bool = True) -> str:
    """The directory of this user's server sockets: ``$MRVIZ_SERVER_DIR``, else
    ``$XDG_RUNTIME_DIR/mrviz``, else ``~/.cache/mrviz/server``; created with mode
    0700. Raises :class:`Unusable` if it is not a directory of this user that
    nobody else may enter."""
    d = os.environ.get("MRVIZ_SERVER_DIR")
    if not d:
        run = os.environ.get("XDG_RUNTIME_DIR")
        if run and os.path.isdir(run):
            d = os.path.join(run, "mrviz")
        else:
            d = os.path.join(os.path.expanduser("~"), ".cache", "mrviz", "server")
    if create:
        try:
            os.makedirs(d, mode=0o700, exist_ok=True)
        except OSError as e:
            raise Unusable(f"cannot create {d}: {e.strerror}") from None
    check_private(d)
    return d


def check_private(d: str) -> None:
    """Raise :class:`Unusable` unless ``d`` is a directory of this user with
    no access for anyone else."""
    try:
        st = os.lstat(d)
    except OSError as e:
        raise Unusable(f"{d}: {e.strerror}") from None
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o077:
        raise Unusable(f"{d} is not a private directory of this user (mode 0700)")


def fingerprint() -> str:
    """A hash of what a server must share with the command it runs: the mrviz
    package's files (paths, sizes, modification times), numba's and numpy's
    installs, the Python executable and version, and the import-time
    environment."""
    h = hashlib.sha256()
    h.update(f"{sys.executable}\0{sys.version}\0".encode())
    pkg = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    for root, dirs, files in os.walk(pkg):
        dirs[:] = sorted(d for d in dirs if d != "__pycache__")
        for f in sorted(files):
            if f.endswith(".py"):
                p = os.path.join(root, f)
                st = os.stat(p)
                h.update(f"{p}\0{st.st_size}\0{st.st_mtime_ns}\0".encode())
    for name in ("numba", "numpy", "llvmlite"):
        spec = importlib.util.find_spec(name)
        origin = spec.origin if spec is not None and spec.origin else ""
        try:
            st = os.stat(origin)
            h.update(f"{origin}\0{st.st_size}\0{st.st_mtime_ns}\0".encode())
        except OSError:
            h.update(f"{name}:missing\0".encode())
    for k in sorted(os.environ):
        if k.startswith(_IMPORT_ENV_PREFIXES):
            h.update(f"{k}={os.environ[k]}\0".encode())
    return h.hexdigest()[:20]


def socket_path(directory: str, fp: str) -> str:
    return os.path.join(directory, f"server-{fp}.sock")


def unix_call(sock: socket.socket, method: str, path: str) -> None:
    """``sock.connect(path)`` or ``sock.bind(path)`` for a path of any length: a
    Unix socket's address is limited to 107 bytes, so a longer one is reached
    by its name from inside its directory."""
    if len(os.fsencode(path)) < 100:
        getattr(sock, method)(path)
        return
    here = os.open(".", os.O_RDONLY)
    try:
        os.chdir(os.path.dirname(path))
        getattr(sock, method)(os.path.basename(path))
    finally:
        os.fchdir(here)
        os.close(here)


def peer_uid(sock: socket.socket) -> int:
    """The uid of the process at the other end of a Unix socket."""
    cred = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    return struct.unpack("3i", cred)[1]


def send(sock: socket.socket, message: dict, fds: list[int] | None = None) -> None:
    """One JSON message (length-prefixed), optionally with file descriptors."""
    data = json.dumps(message).encode()
    frame = _HEADER.pack(len(data)) + data
    if fds:
        sent = socket.send_fds(sock, [frame[:1]], fds)
        sock.sendall(frame[sent:])
    else:
        sock.sendall(frame)


def recv(sock: socket.socket, max_fds: int = 0) -> tuple[dict | None, list[int]]:
    """The next message and the file descriptors sent with it; ``(None, [])``
    when the other side closed the connection."""
    fds: list[int] = []
    if max_fds:
        first, fds, _, _ = socket.recv_fds(sock, 1, max_fds)
    else:
        first = sock.recv(1)
    if not first:
        return None, fds
    rest = _recv_exact(sock, _HEADER.size - 1)
    if rest is None:
        return None, fds
    (n,) = _HEADER.unpack(first + rest)
    if n > MAX_MESSAGE:
        raise ValueError(f"message of {n} bytes")
    body = _recv_exact(sock, n)
    if body is None:
        return None, fds
    return json.loads(body), fds


def _recv_exact(sock: socket.socket, n: int) -> bytes | None:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            return None
        buf += chunk
    return bytes(buf)
