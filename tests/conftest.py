"""Shared fixtures: the engine parametrization and the real data folder."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile

import pytest

os.environ.setdefault("SPARK_LOCAL_IP", "127.0.0.1")
# commands the tests run go through a warm server of the suite's own (never the
# user's), as a user's commands do; it is stopped when the session ends
_SERVER_DIR = tempfile.mkdtemp(prefix="mrviz-test-server-")
os.environ["MRVIZ_SERVER_DIR"] = _SERVER_DIR
os.environ.setdefault("MRVIZ_SERVER_IDLE", "600")
# Spark's Python workers must import the tests' own job modules (jobs_for_tests)
_here = os.path.dirname(os.path.abspath(__file__))
os.environ["PYTHONPATH"] = os.pathsep.join(
    p for p in [_here, os.environ.get("PYTHONPATH", "")] if p
)

ENGINES = ["inline", "local", "spark", "dask"]


def _find_data() -> str:
    """``$MRVIZ_DATA``, else ``shared/data`` beside the checkout or beside its
    folder (``.ci/run`` exports ``MRVIZ_DATA`` when the machine has the data)."""
    if os.environ.get("MRVIZ_DATA"):
        return os.path.abspath(os.environ["MRVIZ_DATA"])
    checkout = os.path.dirname(_here)
    # beside the checkout, or beside the folder that holds it (a git worktree in wt/NAME)
    for up in (os.path.dirname(checkout), os.path.dirname(os.path.dirname(checkout))):
        if os.path.isdir(os.path.join(up, "shared", "data")):
            return os.path.join(up, "shared", "data")
    return os.path.join(os.path.dirname(checkout), "shared", "data")


DATA = _find_data()
IN_CI = bool(os.environ.get("CI"))


def unavailable(reason: str) -> None:
    """A test prerequisite is missing: skip here, fail in CI (where ``.ci/run``
    installs every prerequisite, so a skip there would hide a check)."""
    if IN_CI:
        pytest.fail(f"{reason} (CI must provide it: see .ci/run)", pytrace=False)
    pytest.skip(reason)


@pytest.fixture(params=ENGINES)
def engine(request, monkeypatch) -> str:
    """Every engine by name; a job test using it must give the same output on each.
    ``dask`` runs on the session's cluster (:func:`dask_scheduler`)."""
    if request.param == "dask":
        monkeypatch.setenv("MRVIZ_DASK_SCHEDULER", request.getfixturevalue("dask_scheduler"))
    return request.param


@pytest.fixture(scope="session")
def dask_scheduler() -> str:
    """The address of the suite's one Dask cluster, a ``LocalCluster`` of 2
    worker processes with one thread each (started once: each test's jobs
    connect to it, as ``--dask-scheduler`` does)."""
    from mrviz.engines.dask import OwnCluster, close_all

    try:
        cluster = OwnCluster(2, 512 << 20)
    except ImportError:
        unavailable("distributed is not installed (pip install 'mrviz[dask]')")
    yield cluster.address
    close_all()  # the jobs' clients first: they would retry a scheduler that is gone
    cluster.close()


@pytest.fixture(scope="session")
def data_dir() -> str:
    """The real datasets of ../shared/data (skips with a reason when absent, fails in CI)."""
    if not os.path.isdir(DATA):
        unavailable(f"real data folder {DATA} is absent (set MRVIZ_DATA)")
    return DATA


def pytest_sessionfinish(session, exitstatus):
    subprocess.run([sys.executable, "-m", "mrviz.cli", "server", "stop"], capture_output=True,
                   timeout=120, check=False)
    shutil.rmtree(_SERVER_DIR, ignore_errors=True)
