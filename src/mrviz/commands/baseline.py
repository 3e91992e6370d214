"""``mrviz baseline``: the paper's baseline job and its weak-scaling series."""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import sys

from mrviz.commands._common import (
    add_engine_args,
    engine_kwargs,
    parse_size,
    prestart_engine,
    report_path,
    require_file,
)
from mrviz.errors import InputError

COLUMNS = [
    ("data_size", "Data size"), ("maps", "#Maps"), ("reducers", "#Reducers"),
    ("map_time", "Map time"), ("shuffle_time", "Shuffle time"), ("reduce_time", "Reduce time"),
    ("total_time", "Total time"), ("io_rate", "I/O rate"), ("data_rate", "Data rate"),
    ("peak_rss", "Peak RSS"),
]


def register(sub) -> None:
    p = sub.add_parser(
        "baseline",
        help="the paper's baseline job: 64-byte records through map, shuffle and reduce",
        description="Pass 64-byte records with 16-byte random keys through an identity map "
        "and reduce; reducers write their partition sorted by key. Checks that nothing was "
        "lost and prints the paper's Figure 4 row.",
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--input", help="file of 64-byte records (default: generate --size)")
    src.add_argument("--size", type=parse_size, default=None,
                     help="generate this much input, e.g. 1G (default 256M)")
    p.add_argument("-o", "--output", required=True, help="output directory")
    p.add_argument("--seed", type=int, default=0, help="seed of the generated input")
    p.add_argument("--weak-scaling", action="store_true",
                   help="run the weak-scaling series (data size doubling with the task counts) "
                   "and write it as Markdown, CSV and a PNG plot into the output directory")
    p.add_argument("--min-size", type=parse_size, default=128 << 20,
                   help="first size of the weak-scaling series (default 128M)")
    p.add_argument("--max-size", type=parse_size, default=4 << 30,
                   help="last size of the weak-scaling series (default 4G)")
    p.add_argument("--no-verify", action="store_true", help="skip the output check")
    add_engine_args(p)
    p.set_defaults(func=run)


def _fmt(key: str, v) -> str:
    if v is None:
        return "-"
    if key in ("data_size", "peak_rss"):
        return _bytes(v)
    if key.endswith("_rate"):
        return f"{v / 1e6:.0f} MB/s"
    if key.endswith("_time"):
        return f"{v:.2f}s"
    return str(v)


def _bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if n == int(n) else f"{n:.1f} {unit}"
        n /= 1024
    return str(n)


def markdown_table(rows: list[dict]) -> str:
    head = "| " + " | ".join(title for _, title in COLUMNS) + " |"
    sep = "|" + "|".join("---:" for _ in COLUMNS) + "|"
    body = ["| " + " | ".join(_fmt(k, r.get(k)) for k, _ in COLUMNS) + " |" for r in rows]
    return "\n".join([head, sep, *body]) + "\n"


def run(args: argparse.Namespace) -> int:
    prestart_engine(args, ("mrviz.jobs.baseline",))
    import mrviz
    from mrviz.engines.report import format_report

    kw = engine_kwargs(args)
    if args.input:
        require_file(args.input)
    if args.weak_scaling:
        return _weak_scaling(args, kw)
    size = None if args.input else (args.size or 256 << 20)
    report = report_path(args, args.output)
    result = mrviz.baseline(args.input, args.output, size=size, seed=args.seed,
                            verify_output=not args.no_verify, **dict(kw, report=report))
    row, checks = result.report["figure4"], result.report["verify"]
    print(format_report(result.report))
    print(markdown_table([row]), end="")
    if checks is not None:
        print(f"check: {checks['records_in']:,} records in, {checks['records_out']:,} out; "
              f"checksum {checks['checksum_in']} -> {checks['checksum_out']}; "
              f"partitions sorted: {checks['sorted']}")
        if not checks["ok"]:
            print("mrviz: baseline check FAILED: output differs from input", file=sys.stderr)
            return 1
    print(f"output: {args.output} (report {report})")
    return 0


def _weak_scaling(args: argparse.Namespace, kw: dict) -> int:
    from mrviz.engines.settings import resolve
    from mrviz.io.atomic import check_outputs, publish, remove, temp_name

    if args.input:
        raise InputError("--weak-scaling generates its own inputs; drop --input")
    if args.min_size > args.max_size:
        raise InputError("--min-size must not exceed --max-size")
    settings = resolve(**{k: v for k, v in kw.items() if k not in ("overwrite", "report")})
    check_outputs([(args.output, "baseline-weak-scaling")], overwrite=args.overwrite)
    tmp = temp_name(args.output)
    os.makedirs(tmp)
    try:
        status = _weak_scaling_into(tmp, args, kw, settings)
        if status == 0:
            publish(tmp, args.output, kind="baseline-weak-scaling")
            print(f"tables and plot in {args.output}")
        return status
    finally:
        remove(tmp)


def _weak_scaling_into(out: str, args: argparse.Namespace, kw: dict, settings) -> int:
    import mrviz

    rows = []
    size = args.min_size
    split = 64 << 20
    kw = dict(kw, overwrite=False)
    while size <= args.max_size:
        # maps double with the data (64 MiB splits, the paper's block size); reducers
        # too, chosen so each partition sorts in memory (the paper's fixed 16:1
        # ratio would make every reducer an external sort here), unless --reducers
        run_dir = os.path.join(out, f"run-{size >> 20}M")
        res = mrviz.baseline(None, run_dir, size=size, seed=args.seed,
                             verify_output=not args.no_verify, **kw, split_bytes=split)
        row, checks = res.report["figure4"], res.report["verify"]
        row["ok"] = None if checks is None else checks["ok"]
        rows.append(row)
        shutil.rmtree(run_dir, ignore_errors=True)
        print(markdown_table([row]).splitlines()[-1], flush=True)
        if checks is not None and not checks["ok"]:
            print(f"mrviz: baseline check FAILED at {_bytes(size)}", file=sys.stderr)
            return 1
        size *= 2
    md = os.path.join(out, "weak_scaling.md")
    with open(md, "w") as f:
        f.write(f"Weak scaling of the baseline job on {kw['engine']} "
                f"({settings.workers} workers)\n\n")
        f.write(markdown_table(rows))
    with open(os.path.join(out, "weak_scaling.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    with open(os.path.join(out, "weak_scaling.json"), "w") as f:
        json.dump(rows, f, indent=2)
    plot_phases(rows, os.path.join(out, "weak_scaling.png"))
    print(markdown_table(rows), end="")
    return 0


def plot_phases(rows: list[dict], path: str) -> None:
    """Stacked bars of mean map / shuffle / reduce task time and the job's total
    time per data size (the paper's Figure 4 plot), drawn with Pillow."""
    from PIL import Image, ImageDraw

    W, H, L, B, T = 900, 520, 70, 60, 40
    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img)
    top = max(max(r["total_time"], r["map_time"] + r["shuffle_time"] + r["reduce_time"])
              for r in rows) * 1.1 or 1.0
    plot_w, plot_h = W - L - 160, H - B - T
    y = lambda v: T + plot_h - v / top * plot_h  # noqa: E731
    d.line([(L, T), (L, T + plot_h), (L + plot_w, T + plot_h)], fill="black")
    for i in range(6):
        v = top * i / 5
        d.line([(L - 4, y(v)), (L, y(v))], fill="black")
        d.text((8, y(v) - 6), f"{v:.1f}s", fill="black")
    colors = {"map_time": (70, 130, 180), "shuffle_time": (230, 140, 40),
              "reduce_time": (90, 170, 90)}
    bw = plot_w / len(rows)
    prev = None
    for i, r in enumerate(rows):
        x0 = L + i * bw + bw * 0.2
        x1 = L + (i + 1) * bw - bw * 0.2
        base = 0.0
        for key, col in colors.items():
            d.rectangle([x0, y(base + r[key]), x1, y(base)], fill=col)
            base += r[key]
        cx = (x0 + x1) / 2
        pt = (cx, y(r["total_time"]))
        if prev:
            d.line([prev, pt], fill="black", width=2)
        d.ellipse([pt[0] - 3, pt[1] - 3, pt[0] + 3, pt[1] + 3], fill="black")
        prev = pt
        d.text((x0, T + plot_h + 8), _bytes(r["data_size"]), fill="black")
        d.text((x0, T + plot_h + 22), f"{r['maps']}/{r['reducers']}", fill="black")
    lx = L + plot_w + 20
    for j, (key, col) in enumerate(colors.items()):
        d.rectangle([lx, T + 20 * j, lx + 12, T + 20 * j + 12], fill=col)
        d.text((lx + 18, T + 20 * j), key.replace("_time", " (mean task)"), fill="black")
    d.line([(lx, T + 70), (lx + 12, T + 70)], fill="black", width=2)
    d.text((lx + 18, T + 64), "total (job)", fill="black")
    d.text((L, 10), "mrviz baseline: weak scaling (data size, maps/reducers)", fill="black")
    from mrviz.io.atomic import atomic_path

    with atomic_path(path) as tmp:
        img.save(tmp, format="PNG")
