"""The progress bar weighs work by bytes really done, not by task counts."""

from __future__ import annotations

import io
import re

import mrviz
from mrviz.engines.progress import Progress

import jobs_for_tests as J


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def _percents(text: str) -> list[float]:
    return [float(m) for m in re.findall(r"\]\s+([0-9.]+)%", text)]


def test_progress_is_weighted_by_bytes_not_tasks():
    s = _Tty()
    p = Progress(True, s)
    p.start("map", total_bytes=1000, tasks=4)
    p.task_done(credit=900)  # one big task of four done: 90 %, not 25 %
    assert p.fraction == 0.9
    p.advance(50)
    p.task_done(credit=0)
    p.task_done(credit=25)
    p.task_done(credit=25)
    assert _percents(s.getvalue())[-1] == 100.0


def test_progress_is_off_when_not_a_terminal():
    s = io.StringIO()
    p = Progress(None, s)
    p.start("map", 10, 1)
    p.task_done(10)
    p.finish()
    assert s.getvalue() == ""


def test_a_job_reports_monotone_progress_to_100_percent(capsys):
    sp = [J.RandomSplit(0, 30_000, 500), J.RandomSplit(1, 3_000, 500),
          J.RandomSplit(2, 90_000, 500)]
    mrviz.run(J.identity_job(sp), engine="local", workers=2, progress=True)
    err = capsys.readouterr().err
    phases = [seg for seg in err.split("\n") if seg.strip()]
    assert len(phases) == 2  # map line, reduce line
    for seg in phases:
        pct = _percents(seg)
        assert pct and pct[-1] == 100.0
        assert all(b >= a for a, b in zip(pct, pct[1:], strict=False))
