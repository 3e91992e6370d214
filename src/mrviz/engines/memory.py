"""Peak resident memory of the whole job (driver plus worker processes)."""

from __future__ import annotations

import os
import threading


def rss_bytes(pid: int) -> int:
    """Resident set size of process ``pid`` in bytes (0 if it is gone)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return 0


def _children(pid: int) -> list[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(x) for x in f.read().split()]
    except OSError:
        return []


def tree_rss(pid: int) -> int:
    """Summed RSS of ``pid`` and all its descendants."""
    total, stack = 0, [pid]
    while stack:
        p = stack.pop()
        total += rss_bytes(p)
        stack.extend(_children(p))
    return total


class PeakRSS:
    """Samples the summed RSS of this process tree until stopped.

    >>> with PeakRSS() as peak:   # doctest: +SKIP
    ...     run_job()
    >>> peak.value
    """

    def __init__(self, interval: float = 0.05):
        self.interval = interval
        self.value = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.available = os.path.exists(f"/proc/{os.getpid()}/status")

    def _run(self) -> None:
        me = os.getpid()
        while not self._stop.is_set():
            self.value = max(self.value, tree_rss(me))
            self._stop.wait(self.interval)

    def __enter__(self) -> PeakRSS:
        if self.available:
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        if self.available:
            self._stop.set()
            self._thread.join()
            self.value = max(self.value, tree_rss(os.getpid()))
