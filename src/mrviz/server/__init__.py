"""The warm server: a per-user process that outlives one ``mrviz`` command.

A fresh ``mrviz`` process spends about two seconds before its job starts:
importing numpy, numba and the job's modules, starting numba, and loading the
job's compiled kernels from numba's cache, in the driver and again in every
worker. The warm server pays that once. It imports everything, loads every
cached kernel, and then, for each command, **forks** a child that runs the
command exactly as the ``mrviz`` process would have (the caller's arguments,
working directory, environment, umask and standard streams, passed as file
descriptors); the child's local-engine workers are forked from it in turn, so
they start with the kernels loaded too. The ``mrviz`` command itself
(:mod:`mrviz.server.client`) imports only the standard library.

* :mod:`mrviz.server.protocol`: where the socket lives, the fingerprint of the
  installation a server serves, the message framing (standard library only).
* :mod:`mrviz.server.client`: connect (or start a server), send the command,
  forward SIGINT/SIGTERM/SIGHUP to the command's process, return its exit
  status; ``None`` (run in-process) whenever the server cannot be used.
* :mod:`mrviz.server.daemon`: the server: warm-up, accept loop, one forked
  child per command, idle exit.

Safety: the socket is in a directory of mode 0700 owned by the user (checked
by both sides), and each side checks the other's uid (``SO_PEERCRED``). A
server serves one installation: its socket name carries the fingerprint of
the mrviz package files, numba's version, the Python executable and the
import-time environment (``NUMBA_*``, ``PYTHON*``), so a changed install gets
a new server and the old one exits when idle. ``MRVIZ_SERVER=0`` or
``--no-server`` runs a command in-process.
"""
