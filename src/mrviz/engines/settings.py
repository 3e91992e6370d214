"""Engine settings shared by every engine, with their defaults."""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass

from mrviz.errors import InputError

DEFAULT_MEMORY = 512 << 20
MIN_MEMORY = 16 << 20
ENGINES = ("inline", "local", "spark")


@dataclass
class Settings:
    """Resolved engine options.

    Attributes
    ----------
    engine : str
        ``inline``, ``local`` or ``spark``.
    workers : int
        Concurrent tasks (local processes, or Spark cores for ``local[N]``).
    reducers : int or None
        Reducer count the user asked for (None: each step chooses from the data).
    memory : int
        Memory budget of one task in bytes.
    split_bytes : int
        Target size of a record-file split.
    spark_master : str or None
    max_attempts : int
        Attempts per task before the job fails.
    progress : bool or None
        None: a progress bar when stderr is a terminal.
    tmp_dir : str or None
        Where map outputs and spills go (default: ``$MRVIZ_TMPDIR`` or the
        system temporary directory).
    """

    engine: str = "local"
    workers: int = 1
    reducers: int | None = None
    memory: int = DEFAULT_MEMORY
    split_bytes: int = 64 << 20
    spark_master: str | None = None
    max_attempts: int = 4
    progress: bool | None = None
    tmp_dir: str | None = None

    def to_dict(self) -> dict:
        return asdict(self)


def resolve(engine: str = "local", workers: int | None = None, reducers: int | None = None,
            memory: int | None = None, split_bytes: int | None = None,
            spark_master: str | None = None, max_attempts: int = 4,
            progress: bool | None = False, tmp_dir: str | None = None) -> Settings:
    """Validate options and fill defaults (raises :class:`InputError`)."""
    if engine not in ENGINES:
        raise InputError(f"--engine: unknown engine {engine!r} (choose from {', '.join(ENGINES)})")
    if workers is None:
        workers = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
            os.cpu_count() or 1)
    if workers < 1:
        raise InputError(f"--workers: must be at least 1, got {workers}")
    if reducers is not None and reducers < 1:
        raise InputError(f"--reducers: must be at least 1, got {reducers}")
    memory = DEFAULT_MEMORY if memory is None else int(memory)
    if memory < MIN_MEMORY:
        raise InputError(f"--memory: at least {MIN_MEMORY >> 20}M per task, got {memory} bytes")
    if max_attempts < 1:
        raise InputError(f"--max-attempts: must be at least 1, got {max_attempts}")
    if split_bytes is None:
        split_bytes = max(1 << 20, min(64 << 20, memory // 4))
    tmp_dir = tmp_dir or os.environ.get("MRVIZ_TMPDIR") or None
    if tmp_dir and not os.path.isdir(tmp_dir):
        raise InputError(f"{tmp_dir}: temporary directory does not exist")
    return Settings(engine, workers, reducers, memory, split_bytes, spark_master, max_attempts,
                    progress, tmp_dir)
