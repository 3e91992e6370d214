"""Shared fixtures: the engine parametrization and the real data folder."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("SPARK_LOCAL_IP", "127.0.0.1")
# Spark's Python workers must import the tests' own job modules (jobs_for_tests)
_here = os.path.dirname(os.path.abspath(__file__))
os.environ["PYTHONPATH"] = os.pathsep.join(
    p for p in [_here, os.environ.get("PYTHONPATH", "")] if p
)

ENGINES = ["inline", "local", "spark"]


def _find_data() -> str:
    """``$MRVIZ_DATA``, else the workplace's ``shared/data`` beside the checkout
    (a clone elsewhere, as in CI, falls back to ``/work/shared/data``)."""
    if os.environ.get("MRVIZ_DATA"):
        return os.path.abspath(os.environ["MRVIZ_DATA"])
    for cand in (os.path.join(_here, "..", "..", "shared", "data"), "/work/shared/data"):
        if os.path.isdir(cand):
            return os.path.abspath(cand)
    return os.path.abspath(os.path.join(_here, "..", "..", "shared", "data"))


DATA = _find_data()


@pytest.fixture(params=ENGINES)
def engine(request) -> str:
    """Every engine by name; a job test using it must give the same output on each."""
    return request.param


@pytest.fixture(scope="session")
def data_dir() -> str:
    """The real datasets of ../shared/data (skips with a reason when absent)."""
    if not os.path.isdir(DATA):
        pytest.skip(f"real data folder {DATA} is absent")
    return DATA
