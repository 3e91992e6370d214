"""The README's Python section runs as written, as a plain script without a
``__main__`` guard, on the real data; its outputs are checked by other readers
(Pillow, meshio, numpy) against what the calls promise."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
SRC = os.path.join(ROOT, "src")
DATA_FILES = ("bunny_scan.ply", "t1_head_256.nii.gz", "reactor_tets.vtu")


def readme_python() -> str:
    """The first ``python`` code block of the README's "Python" section."""
    text = open(os.path.join(ROOT, "README.md")).read()
    section = text.split("\n## Python\n", 1)[1].split("\n## ", 1)[0]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_readme_python_section_runs_as_a_plain_script(tmp_path, data_dir):
    import meshio
    from PIL import Image

    for name in DATA_FILES:
        os.symlink(os.path.join(data_dir, name), tmp_path / name)
    script = tmp_path / "t.py"
    script.write_text(readme_python())
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([SRC, os.environ.get("PYTHONPATH", "")]),
               MRVIZ_TMPDIR=str(tmp_path))
    r = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"'data_size': {64 << 20}" in r.stdout, r.stdout

    # baseline: the input's records come out sorted, none lost (numpy, not the job)
    rec = np.dtype([("hi", ">u8"), ("lo", ">u8"), ("payload", "V48")])
    inp = np.fromfile(tmp_path / "records.bin", rec)
    parts = sorted(p for p in os.listdir(tmp_path / "sorted-again") if not p.startswith("."))
    out = np.concatenate([np.fromfile(tmp_path / "sorted-again" / p, rec) for p in parts])
    assert len(out) == len(inp) == (16 << 20) // 64
    keys = out["hi"].astype(object) * (1 << 64) + out["lo"].astype(object)
    assert all(keys[i] <= keys[i + 1] for i in range(0, len(keys) - 1, 997))
    assert sorted(inp["hi"].tolist()) == out["hi"].tolist()

    img = np.asarray(Image.open(tmp_path / "bunny.png"))
    assert img.shape == (2048, 2048, 4)
    covered = img[..., 3] > 0
    assert 0.05 < covered.mean() < 0.9  # the bunny, on a transparent background
    rep = json.loads((tmp_path / "bunny.report.json").read_text())
    assert rep["render"]["size"] == [2048, 2048] and rep["input"] == "bunny_scan.ply"

    for i in (0, 1):
        m = meshio.read(tmp_path / "surfaces" / f"iso_{i:03d}.ply")
        assert len(m.cells_dict["triangle"]) > 10_000
    small = meshio.read(tmp_path / "small.ply")
    assert 1_000 < len(small.cells_dict["triangle"]) < 30_000

    vol = np.asarray(Image.open(tmp_path / "reactor.png"))
    assert vol.shape == (512, 512, 4) and (vol[..., 3] > 0).mean() > 0.05
