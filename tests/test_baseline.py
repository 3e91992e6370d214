"""The baseline job: nothing lost, partitions sorted, same bytes on every
engine, the checker catches damage, and the CLI's errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

import mrviz
from mrviz.jobs import baseline as B


@pytest.fixture(scope="module")
def records(tmp_path_factory) -> str:
    path = str(tmp_path_factory.mktemp("bl") / "in.bin")
    B.generate(path, 3 << 20, seed=7)
    return path


def _sorted_reference(path: str) -> np.ndarray:
    rec = np.fromfile(path, B.RECORD)
    return rec[np.lexsort((rec["key_lo"], rec["key_hi"]))]


def test_output_is_the_input_sorted_on_every_engine(records, tmp_path, engine):
    out = tmp_path / "out"
    job = B.baseline_job(records, str(out), split_bytes=1 << 20)
    r = mrviz.run(job, engine=engine, workers=2, reducers=3)
    parts = sorted(out.glob("part-*.bin"))
    assert len(parts) == 3
    got = np.concatenate([np.fromfile(p, np.uint8) for p in parts])
    expect = _sorted_reference(records).view(np.uint8)
    assert got.tobytes() == expect.tobytes()
    assert r.counters["output_records"] == os.path.getsize(records) // 64
    assert r.report["steps"][0]["maps"] == 3


def test_ties_in_the_first_eight_key_bytes_are_ordered_by_the_rest(tmp_path):
    rec = np.zeros(5000, B.RECORD)
    rng = np.random.default_rng(3)
    rec["key_hi"] = rng.integers(0, 20, 5000)  # many ties
    rec["key_lo"] = rng.integers(0, 2**63, 5000)
    path = tmp_path / "ties.bin"
    rec.tofile(path)
    out = tmp_path / "out"
    mrviz.run(B.baseline_job(str(path), str(out), split_bytes=64 * 700), engine="local",
              workers=2, reducers=2)
    got = b"".join(p.read_bytes() for p in sorted(out.glob("part-*")))
    assert got == _sorted_reference(str(path)).tobytes()
    assert B.verify(str(path), str(out))["ok"]


def test_checker_catches_a_lost_a_changed_and_a_misplaced_record(records, tmp_path):
    out = tmp_path / "out"
    mrviz.run(B.baseline_job(records, str(out)), engine="inline", reducers=2)
    assert B.verify(records, str(out))["ok"]
    part = sorted(out.glob("part-*.bin"))[0]
    good = part.read_bytes()
    part.write_bytes(good[:-64])  # one record lost
    v = B.verify(records, str(out))
    assert not v["ok"] and v["records_out"] == v["records_in"] - 1
    part.write_bytes(good[:100] + bytes([good[100] ^ 1]) + good[101:])  # one bit flipped
    assert B.verify(records, str(out))["checksum_in"] != B.verify(records, str(out))[
        "checksum_out"]
    part.write_bytes(good[64:128] + good[:64] + good[128:])  # two records swapped
    v = B.verify(records, str(out))
    assert v["checksum_in"] == v["checksum_out"] and not v["sorted"] and not v["ok"]


def test_checksum_is_order_independent_and_content_sensitive():
    rec = np.random.default_rng(0).integers(0, 2**63, (100, 8)).astype(np.uint64)
    rec = rec.view(B.RECORD).ravel()
    assert B.checksum(rec) == B.checksum(rec[::-1]) == B.checksum(rec[np.argsort(rec["key_lo"])])
    assert B.checksum(rec) != B.checksum(rec[:-1])
    dup = rec.copy()
    dup[1] = dup[0]
    assert B.checksum(dup) != B.checksum(rec)


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "mrviz.cli", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=300)


def test_cli_runs_prints_figure4_row_and_writes_report(tmp_path):
    out = tmp_path / "o"
    p = _cli("baseline", "--size", "2M", "-o", str(out), "--engine", "local", "--workers", "2")
    assert p.returncode == 0, p.stderr
    assert "| 2 MiB | 1 | 2 |" in p.stdout
    assert "partitions sorted: True" in p.stdout
    rep = json.loads((tmp_path / "o.report.json").read_text())
    assert rep["verify"]["ok"] and rep["figure4"]["data_size"] == 2 << 20


def test_cli_weak_scaling_writes_table_csv_and_plot(tmp_path):
    out = tmp_path / "ws"
    p = _cli("baseline", "--weak-scaling", "--min-size", "1M", "--max-size", "4M", "-o",
             str(out), "--engine", "inline")
    assert p.returncode == 0, p.stderr
    md = (out / "weak_scaling.md").read_text()
    assert md.count("\n| ") == 4  # header + 3 sizes (1, 2, 4 MiB)
    assert (out / "weak_scaling.csv").read_text().count("\n") == 4
    from PIL import Image

    assert Image.open(out / "weak_scaling.png").size == (900, 520)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--input", "/nonexistent/x.bin"], "/nonexistent/x.bin: no such file"),
        (["--input", "{bad}"], "bad.bin: size 100 bytes is not a whole number of 64-byte"),
        (["--size", "1M", "-o", "/nonexistent-dir/out"], "output directory /nonexistent-dir"),
        (["--size", "1M", "--workers", "0"], "--workers: must be at least 1"),
        (["--size", "lots"], "not a size: 'lots'"),
        (["--size", "1M", "--engine", "hadoop"], "invalid choice: 'hadoop'"),
    ],
)
def test_cli_bad_input_is_one_clear_line_and_status_2(tmp_path, args, message):
    bad = tmp_path / "bad.bin"
    bad.write_bytes(b"\0" * 100)
    args = [a.replace("{bad}", str(bad)) for a in args]
    if "-o" not in args:
        args += ["-o", str(tmp_path / "out")]
    p = _cli("baseline", *args)
    assert p.returncode == 2, (p.stdout, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], p.stderr
    assert "Traceback" not in p.stderr
    assert not (tmp_path / "out").exists()


def test_unwritable_output_directory(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if os.access(locked, os.W_OK):  # root ignores permission bits: use a file as parent
            target = tmp_path / "file"
            target.write_text("x")
            out = target / "out"
        else:
            out = locked / "out"
        p = _cli("baseline", "--size", "1M", "-o", str(out))
        assert p.returncode == 2
        assert str(out.parent) in p.stderr and len(p.stderr.strip().splitlines()) == 1
    finally:
        locked.chmod(0o700)
