"""Engine settings shared by every engine, with their defaults."""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field, fields
from typing import Any

from mrviz.errors import InputError

DEFAULT_MEMORY = 512 << 20
MIN_MEMORY = 16 << 20
ENGINES = ("inline", "local", "spark", "dask")
#: How the Dask engine moves map outputs to reduce tasks: files in a scratch
#: directory every worker reads, or numpy arrays held (and spilled) by Dask.
DASK_SHUFFLES = ("file", "memory")

#: At most this many concurrent tasks per core (more only thrash and, on the
#: local engine, each is a process with its own memory).
WORKERS_PER_CORE = 4


def cores() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
        os.cpu_count() or 1)


def physical_memory() -> int | None:
    """Bytes of physical memory, or None when unknown."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def is_remote(engine: str, spark_master: str | None = None,
              dask_scheduler: str | None = None, client: Any = None) -> bool:
    """Whether the tasks run on a cluster of their own (a Spark master that is
    not ``local[...]``, a Dask scheduler or client): this machine's cores,
    memory and disk then bound nothing but the driver."""
    if engine == "spark":
        master = spark_master or os.environ.get("MRVIZ_SPARK_MASTER")
        return bool(master) and not str(master).startswith("local")
    if engine == "dask":
        return client is not None or bool(dask_scheduler or os.environ.get("MRVIZ_DASK_SCHEDULER"))
    return False


def check_limits(engine: str, workers: int | None, memory: int | None,
                 spark_master: str | None = None, dask_scheduler: str | None = None,
                 client: Any = None) -> None:
    """Refuse worker counts and memory budgets the machine cannot hold, before
    any work starts (:class:`InputError`, with the limit in the message).

    On a cluster (:func:`is_remote`) the tasks run elsewhere: no limit is
    checked here."""
    if is_remote(engine, spark_master, dask_scheduler, client):
        return
    n = cores()
    if workers is not None and workers > WORKERS_PER_CORE * n:
        raise InputError(f"--workers: at most {WORKERS_PER_CORE * n} ({WORKERS_PER_CORE} per "
                         f"core, {n} cores), got {workers}")
    ram = physical_memory()
    w = 1 if engine == "inline" else (workers or n)
    mem = DEFAULT_MEMORY if memory is None else int(memory)
    if ram and mem * w > ram:
        raise InputError(f"--memory: {w} tasks of {mem >> 20}M need more than this machine's "
                         f"{ram >> 20}M of memory (at most {ram // w >> 20}M per task)")


@dataclass
class Settings:
    """Resolved engine options.

    Attributes
    ----------
    engine : str
        ``inline``, ``local``, ``spark`` or ``dask``.
    workers : int or None
        Concurrent tasks (local processes, Spark cores for ``local[N]``, the
        processes of a Dask ``LocalCluster``). None only on a Dask cluster
        given by address or client: its driver counts the cluster's threads.
    reducers : int or None
        Reducer count the user asked for (None: each step chooses from the data).
    memory : int
        Memory budget of one task in bytes.
    split_bytes : int
        Target size of a record-file split.
    spark_master : str or None
    dask_scheduler : str or None
        Dask scheduler address (``tcp://HOST:PORT``) or scheduler file; None:
        a ``LocalCluster`` of ``workers`` processes (unless ``client``).
    dask_shuffle : {"file", "memory"}
        Dask: map outputs as files under ``tmp_dir`` (every worker must read
        it) or as arrays held by Dask.
    client : distributed.Client or None
        Dask: an existing client to run on (never in the report).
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
    dask_scheduler: str | None = None
    dask_shuffle: str = "file"
    client: Any = field(default=None, repr=False, compare=False)
    max_attempts: int = 4
    progress: bool | None = None
    tmp_dir: str | None = None

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "client"}


def resolve(engine: str = "local", workers: int | None = None, reducers: int | None = None,
            memory: int | None = None, split_bytes: int | None = None,
            spark_master: str | None = None, dask_scheduler: str | None = None,
            dask_shuffle: str = "file", client: Any = None, max_attempts: int = 4,
            progress: bool | None = False, tmp_dir: str | None = None) -> Settings:
    """Validate options and fill defaults (raises :class:`InputError`)."""
    if engine not in ENGINES:
        raise InputError(f"--engine: unknown engine {engine!r} (choose from {', '.join(ENGINES)})")
    if engine == "dask":
        dask_scheduler = check_dask_scheduler(
            dask_scheduler or os.environ.get("MRVIZ_DASK_SCHEDULER") or None)
        if dask_shuffle not in DASK_SHUFFLES:
            raise InputError(f"--dask-shuffle: unknown shuffle {dask_shuffle!r} (choose from "
                             f"{', '.join(DASK_SHUFFLES)})")
    else:
        dask_scheduler, client = None, None
    if workers is None and not (engine == "dask" and (dask_scheduler or client is not None)):
        workers = cores()  # (a Dask cluster's driver counts its threads)
    if workers is not None and workers < 1:
        raise InputError(f"--workers: must be at least 1, got {workers}")
    check_limits(engine, workers, memory, spark_master, dask_scheduler, client)
    if reducers is not None and reducers < 1:
        raise InputError(f"--reducers: must be at least 1, got {reducers}")
    memory = DEFAULT_MEMORY if memory is None else int(memory)
    if memory < MIN_MEMORY:
        raise InputError(f"--memory: at least {MIN_MEMORY >> 20}M per task, got {memory} bytes")
    if max_attempts < 1:
        raise InputError(f"--max-attempts: must be at least 1, got {max_attempts}")
    if split_bytes is None:
        split_bytes = max(1 << 20, min(64 << 20, memory // 4))
    spark_master = spark_master or (os.environ.get("MRVIZ_SPARK_MASTER") or None
                                    if engine == "spark" else None)
    tmp_dir = tmp_dir or os.environ.get("MRVIZ_TMPDIR") or None
    if tmp_dir and not os.path.isdir(tmp_dir):
        raise InputError(f"{tmp_dir}: temporary directory does not exist")
    return Settings(engine, workers, reducers, memory, split_bytes, spark_master,
                    dask_scheduler, dask_shuffle, client, max_attempts, progress, tmp_dir)


def check_dask_scheduler(address: str | None) -> str | None:
    """A Dask scheduler address (``tcp://HOST:PORT``, any ``PROTOCOL://``, or
    ``HOST:PORT``) as given, or a scheduler file that must exist."""
    if address is None or "://" in address or re.fullmatch(r"[\w.\-\[\]:]+:\d+", address):
        return address
    if not os.path.isfile(address):
        raise InputError(f"--dask-scheduler {address}: neither an address (tcp://HOST:PORT) "
                         "nor an existing scheduler file")
    return address
