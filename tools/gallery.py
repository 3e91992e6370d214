"""Make the pictures of ``docs/gallery.md`` again, by its own commands.

Runs every command of the page's ``sh`` blocks, as a user would type it, in a
scratch directory holding links to the files of the shared data (``$MRVIZ_DATA``
or ``../shared/data``) and the synthetic CT of ``tools/ct_phantom.py``, then
copies each PNG into ``docs/gallery/``. Look at the pictures before committing.

Usage: ``python tools/gallery.py [--only NAME ...] [--workdir DIR]``
"""

from __future__ import annotations

import argparse
import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAGE = os.path.join(ROOT, "docs", "gallery.md")
OUT = os.path.join(ROOT, "docs", "gallery")


def commands(page: str = PAGE) -> list[list[str]]:
    """The ``mrviz`` commands of the page's ``sh`` blocks, as argument lists."""
    text = open(page).read()
    out = []
    for block in re.findall(r"```sh\n(.*?)```", text, re.S):
        for line in block.splitlines():
            if line.strip().startswith("mrviz "):
                out.append(shlex.split(line))
    return out


def output_of(cmd: list[str]) -> str:
    for flag in ("-o", "--render"):
        if flag in cmd:
            return cmd[cmd.index(flag) + 1]
    raise ValueError(f"no output in {' '.join(cmd)}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", default=None, help="outputs to make (default all)")
    ap.add_argument("--workdir", default=None)
    args = ap.parse_args()
    data = os.environ.get("MRVIZ_DATA") or os.path.join(ROOT, "..", "shared", "data")
    work = args.workdir or tempfile.mkdtemp(prefix="mrviz-gallery-")
    os.makedirs(work, exist_ok=True)
    for name in os.listdir(data):
        dst = os.path.join(work, name)
        if not os.path.exists(dst):
            os.symlink(os.path.join(os.path.abspath(data), name), dst)
    if not os.path.exists(os.path.join(work, "ct.raw")):
        subprocess.run([sys.executable, os.path.join(ROOT, "tools", "ct_phantom.py"),
                        os.path.join(work, "ct.raw")], check=True)
    os.makedirs(OUT, exist_ok=True)
    for cmd in commands():
        out = output_of(cmd)
        if args.only and out not in args.only:
            continue
        print("$", " ".join(cmd), flush=True)
        # each in a fresh process (no warm server left behind by a tool)
        subprocess.run(cmd + ["--overwrite", "--no-progress"], cwd=work, check=True,
                       env=dict(os.environ, MRVIZ_SERVER="0"))
        shutil.copyfile(os.path.join(work, out), os.path.join(OUT, out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
