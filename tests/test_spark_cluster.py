"""A real standalone cluster: master and two workers on 127.0.0.1, a job
against spark://127.0.0.1:PORT, then everything stopped."""

from __future__ import annotations

import json
import socket
import subprocess
import sys


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_baseline_on_a_standalone_cluster_with_two_workers(tmp_path):
    port, ui = _free_port(), _free_port()
    out = tmp_path / "out"
    p = subprocess.run(
        [sys.executable, "-m", "mrviz.cli", "spark-cluster", "run", "--workers", "2",
         "--port", str(port), "--webui-port", str(ui), "--state-dir", str(tmp_path / "state"),
         "--", sys.executable, "-m", "mrviz.cli", "baseline", "--size", "8M", "-o", str(out),
         "--engine", "spark", "--reducers", "2", "--no-progress"],
        capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    assert f"spark://127.0.0.1:{port}: master and 2 workers up" in p.stdout
    rep = json.loads((tmp_path / "out.report.json").read_text())
    assert rep["spark_master"] == f"spark://127.0.0.1:{port}"
    assert rep["verify"]["ok"] and rep["verify"]["records_out"] == (8 << 20) // 64
    with socket.socket() as s:  # the master is gone
        assert s.connect_ex(("127.0.0.1", port)) != 0
    assert not list((tmp_path / "state").glob("*.pid"))
