"""Counters per task and phase, the job report and the job result."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from typing import Any

from mrviz.job import Batch

#: Counters every task reports; summed per phase. Times in seconds.
TASK_COUNTERS = (
    "records_in",
    "bytes_in",
    "records_emitted",
    "records_out",
    "bytes_out",
    "disk_read",
    "disk_written",
    "spilled_bytes",
    "wall",
    "cpu",
    "fetch_time",
    "sort_time",
    "reduce_time",
)


def new_stats() -> dict[str, float]:
    """A zeroed per-task counter dict."""
    return {name: 0 for name in TASK_COUNTERS}


@dataclass
class PhaseReport:
    """Summed counters of one phase (map or reduce) of one step."""

    tasks: int = 0
    attempts: int = 0
    wall: float = 0.0
    counters: dict[str, float] = field(default_factory=new_stats)
    task_wall: list[float] = field(default_factory=list)

    def add_task(self, stats: dict[str, float]) -> None:
        self.tasks += 1
        for k, v in stats.items():
            if k in self.counters:
                self.counters[k] += v
        self.task_wall.append(float(stats.get("wall", 0.0)))

    def to_dict(self) -> dict[str, Any]:
        """Counters summed over tasks; ``wall`` is the phase's elapsed time and
        ``task_wall`` the tasks' summed wall time."""
        n = max(1, len(self.task_wall))
        summed = {k: (round(v, 6) if isinstance(v, float) else v)
                  for k, v in self.counters.items() if k != "wall"}
        return {
            "tasks": self.tasks,
            "attempts": self.attempts,
            **summed,
            "wall": round(self.wall, 6),
            "task_wall": round(self.counters["wall"], 6),
            "mean_task_wall": round(sum(self.task_wall) / n, 6),
        }


@dataclass
class StepReport:
    name: str
    maps: int = 0
    reducers: int = 0
    map: PhaseReport = field(default_factory=PhaseReport)
    reduce: PhaseReport = field(default_factory=PhaseReport)

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "maps": self.maps,
            "reducers": self.reducers,
            "map": self.map.to_dict(),
            "reduce": self.reduce.to_dict(),
        }


@dataclass
class JobResult:
    """What :func:`mrviz.run` returns.

    Attributes
    ----------
    outputs : list of Batch
        The last step's reduce output, one batch per partition (when
        ``job.collect``), in partition order.
    counters : dict
        Job-specific counters (``ctx.count``) summed over all tasks of all steps.
    report : dict
        The job report: engine, settings, per-step per-phase counters, times.
    output : str or None
        Where the job's output was published.
    """

    outputs: list[Batch]
    counters: dict[str, float]
    report: dict[str, Any]
    output: str | None = None

    @property
    def wall(self) -> float:
        return float(self.report.get("wall", 0.0))


def build_report(
    job_name: str,
    engine: str,
    settings: dict[str, Any],
    steps: list[StepReport],
    counters: dict[str, float],
    wall: float,
    peak_rss: int | None,
) -> dict[str, Any]:
    """Assemble the JSON-serialisable job report."""
    disk_read = sum(s.map.counters["disk_read"] + s.reduce.counters["disk_read"] for s in steps)
    disk_written = sum(
        s.map.counters["disk_written"] + s.reduce.counters["disk_written"] for s in steps
    )
    return {
        "job": job_name,
        "engine": engine,
        "settings": settings,
        "wall": round(wall, 6),
        "peak_rss": peak_rss,
        "disk_read": disk_read,
        "disk_written": disk_written,
        "counters": {k: (int(v) if float(v).is_integer() else v) for k, v in counters.items()},
        "steps": [s.to_dict() for s in steps],
    }


def _fmt_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n}"


def format_report(report: dict[str, Any]) -> str:
    """Human-readable summary of a job report (printed at the end of a command)."""
    lines = [
        f"job {report['job']} on {report['engine']}: {report['wall']:.2f} s"
        + (f", peak RSS {_fmt_bytes(report['peak_rss'])}" if report.get("peak_rss") else "")
    ]
    for s in report["steps"]:
        for phase in ("map", "reduce"):
            p = s[phase]
            lines.append(
                f"  {s['name']:>10} {phase:<6} {p['tasks']:>4} tasks {p['attempts']:>4} attempts "
                f"{p['wall']:8.2f} s wall {p['cpu']:8.2f} s cpu | in {p['records_in']:>12,} rec "
                f"{_fmt_bytes(p['bytes_in']):>10} | out {p['records_out']:>12,} rec "
                f"{_fmt_bytes(p['bytes_out']):>10} | spilled {_fmt_bytes(p['spilled_bytes'])}"
            )
    read, written = _fmt_bytes(report["disk_read"]), _fmt_bytes(report["disk_written"])
    lines.append(f"  disk read {read}, written {written}")
    if report["counters"]:
        items = ", ".join(f"{k}={v:,}" for k, v in report["counters"].items())
        lines.append(f"  counters: {items}")
    return "\n".join(lines)


def write_report(report: dict[str, Any], path: str) -> None:
    """Write the report as JSON, atomically."""
    from mrviz.io.atomic import temp_name

    tmp = temp_name(path)
    with open(tmp, "w") as f:
        json.dump(report, f, indent=2, default=_json_default)
        f.write("\n")
    os.replace(tmp, path)


def _json_default(o: Any) -> Any:
    try:
        import numpy as np

        if isinstance(o, np.generic):
            return o.item()
    except ImportError:  # pragma: no cover
        pass
    return str(o)
