"""``mrviz demo`` on an installed wheel: the packaged bunny, the viewer's
assets in the wheel, and the one-line notice while numba compiles."""

from __future__ import annotations

import glob
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile

import numpy as np
import pytest

from mrviz.io.image import read_png
from mrviz.io.meshes import read_mesh
from mrviz.kernels.compile_notice import MESSAGE

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_packaged_bunny_is_the_real_bunny(data_dir):
    from mrviz.data import packaged_bunny

    v, f = packaged_bunny()
    ref = read_mesh(os.path.join(data_dir, "bunny.obj"))
    assert v.shape == (42411, 3) and f.shape == (84818, 3)  # shared/data README
    np.testing.assert_array_equal(v, ref.vertices)
    np.testing.assert_array_equal(f, ref.faces)


def test_demo_mesh_lookup_order(monkeypatch, tmp_path, data_dir):
    from mrviz.commands.demo import demo_mesh

    monkeypatch.setenv("MRVIZ_DATA", data_dir)
    assert demo_mesh(None)[1] == os.path.join(data_dir, "bunny.obj")
    monkeypatch.setenv("MRVIZ_DATA", str(tmp_path))  # no bunny there: the packaged one
    mesh, what, bunny, path = demo_mesh(None)
    assert bunny and path is None and "packaged" in what and len(mesh.faces) == 84818


@pytest.mark.timeout(900)
def test_wheel_installs_and_demo_renders_the_packaged_bunny(tmp_path, data_dir):
    """Build a wheel, install it alone in a fresh venv (its dependencies are
    found in this interpreter's site-packages), and run ``mrviz demo`` outside
    any checkout and without ``$MRVIZ_DATA``."""
    tree = tmp_path / "tree"  # a copy, so the build leaves nothing in the checkout
    shutil.copytree(os.path.join(ROOT, "src"), tree / "src",
                    ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(os.path.join(ROOT, name), tree / name)
    env = {k: v for k, v in os.environ.items() if k not in ("MRVIZ_DATA", "PYTHONPATH")}
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheels),
                    str(tree)], check=True, capture_output=True, env=env)
    wheel = glob.glob(str(wheels / "mrviz-*.whl"))[0]
    names = set(zipfile.ZipFile(wheel).namelist())
    for want in ["mrviz/data/bunny.npz", "mrviz/data/README.md", "mrviz/viewer/page.html",
                 "mrviz/viewer/openseadragon/openseadragon.min.js",
                 "mrviz/viewer/openseadragon/LICENSE.txt",
                 "mrviz/viewer/openseadragon/images/home_rest.png"]:
        assert want in names, want
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = str(venv / "bin" / "python")
    subprocess.run([py, "-m", "pip", "install", "--no-deps", "--no-index", "-q", wheel],
                   check=True, capture_output=True, env=env)
    # then the dependencies from this interpreter's site-packages, as plain path entries after
    # the venv's own (so its .pth files, such as an editable mrviz's finder, do not run)
    site = subprocess.run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    deps = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    with open(os.path.join(site, "_system_deps.pth"), "w") as f:
        f.write("\n".join(sorted(deps)) + "\n")
    where = subprocess.run([py, "-c", "import mrviz; print(mrviz.__file__)"], env=env,
                           cwd=tmp_path, capture_output=True, text=True, check=True).stdout
    assert where.startswith(str(venv)), where  # the wheel's copy, not a checkout's
    runs = []
    for name in ("first.png", "second.png"):
        r = subprocess.run([str(venv / "bin" / "mrviz"), "demo", "-o", name, "--size", "192x144",
                            "--no-progress"], env=env, cwd=tmp_path, capture_output=True,
                           text=True)
        assert r.returncode == 0, r.stderr
        runs.append(r)
    assert "the Stanford bunny (packaged with mrviz)" in runs[0].stdout
    assert runs[0].stderr.count(MESSAGE) == 1, runs[0].stderr  # a cold cache: said once
    assert MESSAGE not in runs[1].stderr, runs[1].stderr       # cached now: silent
    # the same picture as the checkout's code renders from shared/data's bunny.obj
    from mrviz.cli import main as cli

    ref = tmp_path / "ref.png"
    old = os.environ.get("MRVIZ_DATA")
    os.environ["MRVIZ_DATA"] = data_dir
    try:
        assert cli(["demo", "-o", str(ref), "--size", "192x144", "--engine", "inline",
                    "--no-progress"]) == 0
    finally:
        if old is None:
            del os.environ["MRVIZ_DATA"]
        else:
            os.environ["MRVIZ_DATA"] = old
    got = read_png(str(tmp_path / "first.png"))
    assert got.shape == (144, 192, 3 if got.shape[-1] == 3 else 4)
    np.testing.assert_array_equal(got, read_png(str(ref)))
    assert (got[..., :3] != (250, 250, 247)).any(axis=-1).mean() > 0.1  # a bunny, not blank
