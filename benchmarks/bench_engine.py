"""Engine benchmark: the baseline job against this machine's physical limits and
a hand-written PySpark identity job, in one run, on the same input.

For each size (default 1 GiB and 4 GiB) it measures and prints side by side:

* raw sequential write (with fsync) and read of the input size, and an
  in-memory sort of the keys (numpy, and mrviz's radix sort);
* plain PySpark: numpy blocks per map task, ``partitionBy`` with one blob per
  (map task, partition), a numpy sort per partition, files written — the
  plain-Spark peer (its context start-up is not timed);
* the baseline job on the local engine with 1 and 2 workers, on the Spark
  engine (``local[2]``), and on the Dask engine (a LocalCluster of 2 worker
  processes, started by the warm-up and reused as a Dask user's running
  cluster would be) with both shuffles: files and memory.

and the ratios the engine issues set as targets. With ``--cli`` it also times
``mrviz baseline --input`` as a user does, a fresh process from the shell:
local with 2 workers, Dask with its own LocalCluster (cluster start-up
included), Dask on a running ``dask scheduler`` with two ``dask worker``
processes (both shuffles), and Spark ``local[2]`` (JVM start-up included).
Usage::

    python benchmarks/bench_engine.py                  # 1G and 4G
    python benchmarks/bench_engine.py --sizes 256M     # quick
    python benchmarks/bench_engine.py --sizes 1G --cli # + the commands as a user runs them
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time

import numpy as np

import mrviz
from mrviz.commands._common import parse_size
from mrviz.jobs import baseline as B


def raw_write_read(path: str, size: int, chunk: int = 64 << 20) -> tuple[float, float]:
    """Sequential write with fsync and sequential read of ``size`` bytes (MB/s)."""
    buf = np.random.default_rng(1).integers(0, 255, chunk, dtype=np.uint8)
    t = time.perf_counter()
    with open(path, "wb") as f:
        for _ in range(size // chunk):
            f.write(buf)
        f.flush()
        os.fsync(f.fileno())
    w = size / (time.perf_counter() - t) / 1e6
    _drop_caches()
    t = time.perf_counter()
    with open(path, "rb", buffering=0) as f:
        while f.readinto(memoryview(buf)):
            pass
    r = size / (time.perf_counter() - t) / 1e6
    os.remove(path)
    return w, r


def _drop_caches() -> bool:
    try:
        os.sync()
        with open("/proc/sys/vm/drop_caches", "w") as f:
            f.write("3\n")
        return True
    except OSError:
        return False


def sort_keys(path: str) -> tuple[float, float]:
    """Seconds to sort the input's 8-byte keys in memory: numpy, radix."""
    from mrviz.kernels.sort import argsort_keys

    keys = np.fromfile(path, B.RECORD)["key_hi"].astype(np.uint64)
    t = time.perf_counter()
    np.sort(keys)
    t_np = time.perf_counter() - t
    argsort_keys(keys[:5000])
    t = time.perf_counter()
    argsort_keys(keys)
    return t_np, time.perf_counter() - t


# --------------------------------------------------------------------------- plain PySpark peer


def _peer_map(path, split, nred):
    def f(_index, it):
        for i in it:
            off, length = split[i]
            rec = np.fromfile(path, B.RECORD, length // 64, offset=off)
            keys = rec["key_hi"].astype(np.uint64)
            pid = (keys // np.uint64(-(-(1 << 64) // nred))).astype(np.int64)
            order = np.argsort(pid, kind="stable")
            rec, pid = rec[order], pid[order]
            bounds = np.searchsorted(pid, np.arange(nred + 1))
            for p in range(nred):
                if bounds[p + 1] > bounds[p]:
                    yield p, (i, rec[bounds[p]:bounds[p + 1]].tobytes())
    return f


def _peer_reduce(out_dir):
    def f(p, it):
        blobs = [b for _, (_, b) in sorted(it, key=lambda x: x[1][0])]
        rec = np.frombuffer(b"".join(blobs), B.RECORD)
        rec = rec[np.argsort(rec["key_hi"].astype(np.uint64))]  # ties: 1 in 2**40 pairs
        rec.tofile(os.path.join(out_dir, f"part-{p:05d}.bin"))
        yield len(rec)
    return f


def plain_spark(path: str, out_dir: str, workers: int, nred: int,
                split_bytes: int = 64 << 20) -> float:
    """Wall seconds of the hand-written PySpark identity job (context warm)."""
    from mrviz.engines.settings import resolve
    from mrviz.engines.spark import spark_context

    sc = spark_context(resolve("spark", workers))
    size = os.path.getsize(path)
    split = [(o, min(split_bytes, size - o)) for o in range(0, size, split_bytes)]
    os.makedirs(out_dir, exist_ok=True)
    t = time.perf_counter()
    n = (sc.parallelize(range(len(split)), len(split))
         .mapPartitionsWithIndex(_peer_map(path, split, nred))
         .partitionBy(nred, lambda p: p)
         .mapPartitionsWithIndex(_peer_reduce(out_dir))
         .sum())
    wall = time.perf_counter() - t
    assert n == size // 64, (n, size // 64)
    return wall


# --------------------------------------------------------------------------- the commands


def cli_times(inp: str, work: str, nred: int, no_spark: bool, no_dask: bool,
              memory: int | None, repeat: int = 1) -> dict:
    """Wall seconds (best of ``repeat``, every run printed) of ``mrviz baseline
    --input`` per engine, run from the shell (through the warm server, which
    keeps Spark's JVM and the own LocalCluster after their first command, or
    in its own process: see :func:`_common.commands_server`)."""
    from _common import dask_cluster, time_cli

    def run(name: str, extra: list[str]) -> float:
        out = os.path.join(work, f"cli-{name}")
        walls = []
        for _ in range(max(1, repeat)):
            walls.append(time_cli(["baseline", "--input", inp, "-o", out, "--reducers",
                                   str(nred), "--no-verify", "--no-progress", *extra]
                                  + (["--memory", str(memory)] if memory else [])))
            shutil.rmtree(out)
            os.remove(out + ".report.json")
        print(f"  cli {name}: {min(walls):.2f} s (runs {' '.join(f'{w:.2f}' for w in walls)})",
              flush=True)
        return min(walls)

    row = {"cli_local2_s": run("local2", ["--engine", "local", "--workers", "2"])}
    if not no_dask:
        row["cli_dask_own_s"] = run("dask_own", ["--engine", "dask", "--workers", "2"])
        row["cli_dask_own_mem_s"] = run("dask_own_mem", ["--engine", "dask", "--workers", "2",
                                                         "--dask-shuffle", "memory"])
        with dask_cluster(2, work) as sfile:
            warm = os.path.join(work, "warm.bin")
            B.generate(warm, 8 << 20)  # the running cluster's workers load the kernels once
            mrviz.run(B.baseline_job(warm, os.path.join(work, "warm-out")), engine="dask",
                      dask_scheduler=sfile, reducers=2)
            for shuffle in ("file", "memory"):
                key = "cli_dask_s" if shuffle == "file" else "cli_dask_mem_s"
                row[key] = run(f"dask_{shuffle}", ["--engine", "dask", "--dask-scheduler",
                                                   sfile, "--dask-shuffle", shuffle])
            from mrviz.engines.dask import close_all

            close_all()  # this process's client, before its scheduler stops
    if not no_spark:
        row["cli_spark_s"] = run("spark", ["--engine", "spark", "--workers", "2"])
    return row


# --------------------------------------------------------------------------- main


def warm_up(tmp: str, no_spark: bool, no_dask: bool, memory: int | None) -> None:
    """A tiny baseline job on each engine first, so that no timed run pays for
    compiling the numba kernels into their cache, starting Spark's JVM or the
    Dask cluster."""
    work = tempfile.mkdtemp(prefix="mrviz-warm-", dir=tmp)
    inp = os.path.join(work, "input.bin")
    B.generate(inp, 8 << 20)
    runs = [("inline", "file"), ("local", "file")]
    runs += [] if no_spark else [("spark", "file")]
    runs += [] if no_dask else [("dask", "file"), ("dask", "memory")]
    for engine, shuffle in runs:
        mrviz.run(B.baseline_job(inp, os.path.join(work, f"out-{engine}-{shuffle}")),
                  engine=engine, workers=2, reducers=2, memory=memory, dask_shuffle=shuffle)
    shutil.rmtree(work)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", nargs="+", type=parse_size, default=[1 << 30, 4 << 30])
    ap.add_argument("--tmp", default=os.environ.get("MRVIZ_TMPDIR", tempfile.gettempdir()))
    ap.add_argument("--memory", type=parse_size, default=None, help="task budget (512M)")
    ap.add_argument("--no-spark", action="store_true")
    ap.add_argument("--no-dask", action="store_true")
    ap.add_argument("--cli", action="store_true",
                    help="also time the command per engine in a fresh process")
    ap.add_argument("--no-server", action="store_true",
                    help="--cli: each command in its own process (MRVIZ_SERVER=0), not "
                         "through a warm server started for this run")
    ap.add_argument("--cli-repeat", type=int, default=1,
                    help="--cli: best of this many runs of each command")
    ap.add_argument("--cli-only", action="store_true",
                    help="--cli: only the commands (no raw I/O, sorts, calls or plain Spark)")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args(argv)
    os.environ.setdefault("SPARK_LOCAL_IP", "127.0.0.1")
    print(f"load average {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f}", flush=True)
    if not args.cli_only:
        warm_up(args.tmp, args.no_spark, args.no_dask, args.memory)
    rows = []
    for size in args.sizes:
        work = tempfile.mkdtemp(prefix="mrviz-bench-", dir=args.tmp)
        inp = os.path.join(work, "input.bin")
        B.generate(inp, size)
        row = {"size": size}
        nred = max(2, size // (170 << 20))
        runs = [("local1", "local", 1, "file"), ("local2", "local", 2, "file")]
        if not args.no_spark:
            runs.append(("spark", "spark", 2, "file"))
        if not args.no_dask:
            runs += [("dask", "dask", 2, "file"), ("dask_mem", "dask", 2, "memory")]
        if args.cli_only:
            runs = []
        else:
            row["raw_write_MBs"], row["raw_read_MBs"] = raw_write_read(
                os.path.join(work, "raw.bin"), size)
            row["sort_numpy_s"], row["sort_radix_s"] = sort_keys(inp)
        for name, engine, workers, shuffle in runs:
            out = os.path.join(work, f"out-{name}")
            job = B.baseline_job(inp, out)
            r = mrviz.run(job, engine=engine, workers=workers, reducers=nred,
                          memory=args.memory, dask_shuffle=shuffle)
            fig = B.figure4_row(r, size)
            row[f"{name}_s"] = r.wall
            row[f"{name}_MBs"] = size / r.wall / 1e6
            row[f"{name}_io_MBs"] = fig["io_rate"] / 1e6
            row[f"{name}_peak_rss"] = r.report.get("peak_rss")
            ok = B.verify(inp, out)["ok"]
            row[f"{name}_ok"] = ok
            shutil.rmtree(out)
            print(f"  {name}: {r.wall:.2f} s, {size / r.wall / 1e6:.0f} MB/s, ok={ok}",
                  flush=True)
        if args.cli:
            from _common import commands_server

            with commands_server(args.no_server, work) as how:
                print(f"  {how}", flush=True)
                row.update(cli_times(inp, work, nred, args.no_spark, args.no_dask, args.memory,
                                     args.cli_repeat))
            row["cli_server"] = not args.no_server
        if not args.no_spark and not args.cli_only:
            out = os.path.join(work, "out-peer")
            wall = min(plain_spark(inp, out, 2, nred) for _ in range(1))
            row["plain_spark_s"] = wall
            row["plain_spark_MBs"] = size / wall / 1e6
        shutil.rmtree(work)
        row["load"] = os.getloadavg()[:2]
        rows.append(row)
        _print_row(row)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)
    return 0


def _print_row(r: dict) -> None:
    gib = r["size"] / (1 << 30)
    print(f"\n== {gib:g} GiB ==")
    if "local2_s" in r:
        _print_calls(r)
    if "cli_local2_s" in r:
        print("the command from the shell, " + ("through the warm server" if r.get("cli_server")
              else "each in its own process") + " (mrviz baseline --input ... --no-verify):")
        names = {"cli_local2_s": "local, 2 workers", "cli_dask_own_s": "dask, own LocalCluster",
                 "cli_dask_own_mem_s": "dask, own LocalCluster, memory shuffle",
                 "cli_dask_s": "dask, running cluster, file shuffle",
                 "cli_dask_mem_s": "dask, running cluster, memory shuffle",
                 "cli_spark_s": "spark local[2]"}
        for key, label in names.items():
            if key in r:
                extra = "" if key == "cli_local2_s" else \
                    f"  {r[key] / r['cli_local2_s']:.2f}x local's time (dask target <= 1.5)"
                if key.startswith("cli_dask") and "cli_spark_s" in r:
                    extra += f", {r['cli_spark_s'] / r[key]:.2f}x spark's speed (target >= 1.0)"
                print(f"  {label:<38} {r[key]:7.2f} s{extra}")
    print(f"load average {r['load'][0]:.2f} {r['load'][1]:.2f}")
    sys.stdout.flush()


def _print_calls(r: dict) -> None:
    print(f"raw sequential write+fsync {r['raw_write_MBs']:8.0f} MB/s   "
          f"read {r['raw_read_MBs']:8.0f} MB/s")
    print(f"in-memory key sort: numpy {r['sort_numpy_s']:.2f} s, radix {r['sort_radix_s']:.2f} s")
    for name in ("local1", "local2", "spark", "dask", "dask_mem", "plain_spark"):
        if f"{name}_s" in r:
            extra = (f"  peak RSS {r[name + '_peak_rss'] / 2**20:.0f} MiB"
                     if r.get(name + "_peak_rss") else "")
            print(f"{name:<12} {r[name + '_s']:7.2f} s  {r[name + '_MBs']:7.0f} MB/s{extra}")
    print("ratios:")
    print(f"  local2 / raw write          {r['local2_MBs'] / r['raw_write_MBs']:.2f}  "
          "(target >= 0.33)")
    print(f"  local2 / local1             {r['local2_MBs'] / r['local1_MBs']:.2f}  "
          "(target >= 1.7)")
    if "plain_spark_MBs" in r:
        print(f"  local2 / plain spark        {r['local2_MBs'] / r['plain_spark_MBs']:.2f}  "
              "(target >= 2.5)")
        print(f"  spark engine / plain spark  {r['spark_MBs'] / r['plain_spark_MBs']:.2f}  "
              "(target >= 0.9)")
    for name in ("dask", "dask_mem"):
        if f"{name}_s" in r:
            print(f"  {name + ' time / local2':<27} {r[name + '_s'] / r['local2_s']:.2f}  "
                  "(target <= 1.5)")
            if "spark_s" in r:
                print(f"  {name + ' / spark engine':<27} {r[name + '_MBs'] / r['spark_MBs']:.2f}  "
                      "(target >= 1.0)")


if __name__ == "__main__":
    sys.exit(main())
