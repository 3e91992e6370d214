"""A progress bar weighted by work really done: map by input bytes, reduce by
shuffled bytes (known exactly once the maps finished)."""

from __future__ import annotations

import sys
import time


class Progress:
    """Progress of one phase at a time, drawn on stderr when it is a terminal.

    Parameters
    ----------
    enabled : bool or None
        None: on when stderr is a terminal.
    """

    def __init__(self, enabled: bool | None = None, stream=None):
        self.stream = stream or sys.stderr
        if enabled is None:
            enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.enabled = enabled
        self.label = ""
        self.total = 1
        self.done = 0
        self.tasks = self.tasks_done = 0
        self._last = 0.0
        self._t0 = time.perf_counter()

    def start(self, label: str, total_bytes: int, tasks: int) -> None:
        self.label, self.total, self.done = label, max(1, int(total_bytes)), 0
        self.tasks, self.tasks_done = tasks, 0
        self._t0 = time.perf_counter()
        self._draw(force=True)

    def advance(self, nbytes: int) -> None:
        self.done = min(self.total, self.done + int(nbytes))
        self._draw()

    def task_done(self, credit: int = 0) -> None:
        """A task finished; ``credit`` is its bytes not yet reported."""
        self.tasks_done += 1
        self.done = min(self.total, self.done + int(max(0, credit)))
        self._draw(force=self.tasks_done == self.tasks)

    def set_fraction(self, fraction: float, tasks_done: int | None = None) -> None:
        self.done = int(self.total * max(0.0, min(1.0, fraction)))
        if tasks_done is not None:
            self.tasks_done = tasks_done
        self._draw()

    def finish(self) -> None:
        if self.enabled:
            self._draw(force=True)
            self.stream.write("\n")
            self.stream.flush()

    @property
    def fraction(self) -> float:
        return self.done / self.total

    def _draw(self, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if not force and now - self._last < 0.1:
            return
        self._last = now
        width = 30
        fill = int(width * self.fraction)
        bar = "#" * fill + "-" * (width - fill)
        self.stream.write(
            f"\r{self.label:<16} [{bar}] {100 * self.fraction:5.1f}% "
            f"{self.tasks_done}/{self.tasks} tasks {now - self._t0:6.1f}s"
        )
        self.stream.flush()
