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
DATA = os.path.abspath(
    os.environ.get("MRVIZ_DATA") or os.path.join(_here, "..", "..", "shared", "data")
)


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
