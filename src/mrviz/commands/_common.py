"""Options and helpers shared by every command."""

from __future__ import annotations

import argparse
import re
from typing import Any

from mrviz.errors import InputError

_UNITS = {"": 1, "B": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}


def parse_size(text: str) -> int:
    """Parse a size such as ``256M``, ``4G``, ``1.5GiB`` or ``1048576`` into bytes."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([KMGT]?)(?:I?B)?\s*", str(text).upper())
    if not m:
        raise argparse.ArgumentTypeError(f"not a size: {text!r} (use e.g. 256M, 4G)")
    value = float(m.group(1)) * _UNITS[m.group(2)]
    if value < 1:
        raise argparse.ArgumentTypeError(f"size must be positive: {text!r}")
    return int(value)


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1: {text!r}")
    return value


def add_engine_args(p: argparse.ArgumentParser) -> None:
    """Add the engine options every command shares."""
    g = p.add_argument_group("engine")
    g.add_argument("--engine", choices=["inline", "local", "spark"], default="local",
                   help="inline: one process; local: process pool (default); spark: PySpark")
    g.add_argument("--workers", type=positive_int, default=None,
                   help="concurrent tasks (default: the cores)")
    g.add_argument("--reducers", type=positive_int, default=None,
                   help="reduce tasks (default: chosen from the data)")
    g.add_argument("--memory", type=parse_size, default=None,
                   help="memory budget of one task, e.g. 256M (default 512M)")
    g.add_argument("--spark-master", default=None,
                   help="Spark master URL (default local[WORKERS])")
    g.add_argument("--max-attempts", type=positive_int, default=4,
                   help="attempts per task before the job fails (default 4)")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    g.add_argument("--report", default=None,
                   help="where to write the JSON job report (default: next to the output)")
    g.add_argument("--verbose", action="store_true",
                   help="a failed job prints its task's full trace; Spark's own log shows")
    g.add_argument("--overwrite", action="store_true",
                   help="replace whatever is at the output paths (default: only a previous "
                        "mrviz output of the same kind; inputs are never replaced)")


def engine_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """The keyword arguments of :func:`mrviz.run` from parsed engine options
    (worker count and memory budget checked against the machine first)."""
    from mrviz.engines.settings import check_limits

    check_limits(args.engine, args.workers, args.memory, args.spark_master)
    if args.verbose:
        import os

        os.environ["MRVIZ_VERBOSE"] = "1"
    return {
        "engine": args.engine,
        "workers": args.workers,
        "reducers": args.reducers,
        "memory": args.memory,
        "spark_master": args.spark_master,
        "max_attempts": args.max_attempts,
        "progress": None if not args.no_progress else False,
        "overwrite": args.overwrite,
    }


def report_path(args: argparse.Namespace, output: str, directory: bool = False) -> str:
    """``--report``, or the default beside ``output``: its name without the
    extension (a directory output: its whole name) + ``.report.json``."""
    import os

    if args.report:
        return args.report
    out = os.path.normpath(output)
    return (out if directory else os.path.splitext(out)[0]) + ".report.json"


def check_report(args: argparse.Namespace, report: str, inputs: Any = (),
                 outputs: Any = ()) -> str:
    """Check, before the job runs, that ``report`` can be written and clashes
    with no input and no other output (``outputs``: paths or (path, kind)); returns it."""
    from mrviz.io.atomic import check_outputs, input_files

    others = [o[0] if isinstance(o, tuple) else o for o in outputs]
    check_outputs([(report, "report")], input_files(*inputs), args.overwrite, others=others)
    return report


def require_file(path: str) -> str:
    """Raise :class:`InputError` unless ``path`` is a readable file."""
    import os

    if not os.path.exists(path):
        raise InputError(f"{path}: no such file")
    if not os.path.isfile(path):
        raise InputError(f"{path}: not a file")
    if not os.access(path, os.R_OK):
        raise InputError(f"{path}: not readable")
    return path
