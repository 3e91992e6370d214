"""Outputs never destroy what is not theirs (issue 12, item 1).

Each case runs the real command (``mrviz.cli.main``, inline engine) or the
Python call, and checks the files on disk afterwards: what was there before is
byte for byte still there unless it was a previous output of the same kind or
``--overwrite`` was given; an input is never replaced.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

import mrviz
from mrviz.cli import main
from mrviz.errors import InputError
from mrviz.io.atomic import MARKER, output_kind
from mrviz.io.meshes import write_ply

import jobs_for_tests as J

FAST = ["--engine", "inline", "--no-progress"]


def _tree(path) -> dict[str, bytes]:
    """Every file under ``path`` (or the file itself) with its bytes."""
    path = str(path)
    if os.path.isfile(path):
        return {"": open(path, "rb").read()}
    out = {}
    for root, _dirs, files in os.walk(path):
        for f in files:
            p = os.path.join(root, f)
            out[os.path.relpath(p, path)] = open(p, "rb").read()
    return out


def _cube(path) -> str:
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
                  [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], np.float32)
    f = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                  [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])
    write_ply(str(path), v, f)
    return str(path)


def _raw_volume(path) -> str:
    a = (np.indices((12, 12, 12)).sum(0) * 3).astype(np.float32)
    a.tofile(path)
    with open(str(path) + ".json", "w") as f:
        json.dump({"shape": [12, 12, 12], "dtype": "<f4"}, f)
    return str(path)


def _fails(capsys, argv, *needles) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    for n in needles:
        assert n in err, err
    return err


def test_isosurface_into_the_directory_of_its_input_destroys_nothing(tmp_path, capsys):
    d = tmp_path / "d"
    d.mkdir()
    vol = _raw_volume(d / "vol.raw")
    (d / "notes.txt").write_text("mine")
    before = _tree(d)
    _fails(capsys, ["isosurface", vol, "--levels", "10.5", "-o", str(d), *FAST],
           str(d), "holds the input")
    # --overwrite never replaces an input
    _fails(capsys, ["isosurface", vol, "--levels", "10.5", "-o", str(d), "--overwrite", *FAST],
           "holds the input")
    assert _tree(d) == before
    assert sorted(os.listdir(tmp_path)) == ["d"]


def test_isosurface_replaces_only_its_previous_output(tmp_path, capsys):
    vol = _raw_volume(tmp_path / "vol.raw")
    out = tmp_path / "surf"
    out.mkdir()
    (out / "thesis.tex").write_text("years of work")
    _fails(capsys, ["isosurface", vol, "--levels", "10.5", "-o", str(out), *FAST],
           str(out), "--overwrite")
    assert (out / "thesis.tex").read_text() == "years of work"
    os.remove(out / "thesis.tex")
    os.rmdir(out)
    assert main(["isosurface", vol, "--levels", "10.5", "-o", str(out), *FAST]) == 0
    assert output_kind(str(out)) == "isosurface"
    first = _tree(out)
    # a second run replaces its own previous output without --overwrite
    assert main(["isosurface", vol, "--levels", "12.5", "-o", str(out), *FAST]) == 0
    assert _tree(out) != first
    assert (out / MARKER).exists()
    # an existing file is in the way too
    f = tmp_path / "file"
    f.write_text("x")
    _fails(capsys, ["isosurface", vol, "--levels", "10.5", "-o", str(f), *FAST], "--overwrite")
    assert f.read_text() == "x"


def test_isosurface_two_reports_into_one_file_is_refused(tmp_path, capsys):
    vol = _raw_volume(tmp_path / "vol.raw")
    x = str(tmp_path / "X")
    _fails(capsys, ["isosurface", vol, "--levels", "10.5", "-o", x, "--render", x + ".png",
                    "--report", str(tmp_path / "r.json"), *FAST], "r.json", "two outputs")
    assert sorted(os.listdir(tmp_path)) == ["vol.raw", "vol.raw.json"]
    # by default each output has its own report, named after its whole name
    assert main(["isosurface", vol, "--levels", "10.5", "-o", x, "--render", x + ".png",
                 *FAST]) == 0
    assert {"X.report.json", "X.png.report.json"} <= set(os.listdir(tmp_path))


def test_render_into_a_directory_named_like_the_image(tmp_path, capsys):
    mesh = _cube(tmp_path / "cube.ply")
    img = tmp_path / "x.png"
    img.mkdir()
    (img / "photo.jpg").write_bytes(b"\xff\xd8 holiday")
    args = ["render", mesh, "-o", str(img), "--size", "32x32", *FAST]
    _fails(capsys, args, str(img), "directory", "--overwrite")
    assert _tree(img) == {"photo.jpg": b"\xff\xd8 holiday"}
    assert main([*args, "--overwrite"]) == 0
    assert output_kind(str(img)) == "png"
    # its own previous PNG is replaced; somebody else's PNG is not
    assert main(args) == 0
    foreign = tmp_path / "foreign.png"
    from PIL import Image

    Image.new("RGB", (4, 4)).save(foreign)
    before = foreign.read_bytes()
    _fails(capsys, ["render", mesh, "-o", str(foreign), "--size", "32x32", *FAST],
           "not a previous mrviz png output")
    assert foreign.read_bytes() == before


def test_render_never_writes_over_its_input(tmp_path, capsys):
    from mrviz.io.soup import write_soup

    # the report would replace the input (render -o cube.png writes cube.png.report.json);
    # a soup may have any name (its sidecar says what it is)
    rep = tmp_path / "cube.png.report.json"
    write_soup(str(rep), np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], np.float32))
    before = _tree(str(rep))
    _fails(capsys, ["render", str(rep), "-o", str(tmp_path / "cube.png"), "--size", "16x16",
                    *FAST], "input")
    assert _tree(str(rep)) == before


def test_simplify_soup_over_its_own_ply_is_refused(tmp_path, capsys):
    mesh = _cube(tmp_path / "cube.ply")
    y = str(tmp_path / "y.ply")
    _fails(capsys, ["simplify", mesh, "--grid", "8", "-o", y, "--soup", y, *FAST],
           "two outputs")
    assert not os.path.exists(y)
    _fails(capsys, ["simplify", mesh, "--grid", "8", "-o", mesh, *FAST], "is an input")
    # a previous simplify PLY is replaced, a PLY not written by mrviz is not
    assert main(["simplify", mesh, "--grid", "8", "-o", y, *FAST]) == 0
    assert main(["simplify", mesh, "--grid", "4", "-o", y, *FAST]) == 0
    theirs = tmp_path / "theirs.ply"
    theirs.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    _fails(capsys, ["simplify", mesh, "--grid", "8", "-o", str(theirs), *FAST], "--overwrite")
    assert theirs.read_bytes().startswith(b"ply\nformat ascii")


def test_convert_keeps_a_directory_and_a_foreign_file(tmp_path, capsys):
    mesh = _cube(tmp_path / "cube.ply")
    d = tmp_path / "out.soup"
    d.mkdir()
    (d / "keep").write_text("k")
    _fails(capsys, ["convert", mesh, "-o", str(d)], "--overwrite")
    assert (d / "keep").read_text() == "k"
    soup = str(tmp_path / "c.soup")
    assert main(["convert", mesh, "-o", soup]) == 0
    assert main(["convert", mesh, "-o", soup]) == 0  # its own previous soup
    side = tmp_path / "s.soup.json"
    side.write_text('{"mine": 1}')
    _fails(capsys, ["convert", mesh, "-o", str(tmp_path / "s.soup")], "s.soup.json")
    assert side.read_text() == '{"mine": 1}'


def test_baseline_keeps_an_existing_directory_and_file(tmp_path, capsys):
    for existing in ("dir", "file"):
        p = tmp_path / existing
        if existing == "dir":
            p.mkdir()
            (p / "data.bin").write_bytes(b"1234")
        else:
            p.write_bytes(b"1234")
        before = _tree(p)
        _fails(capsys, ["baseline", "--size", "64K", "-o", str(p), *FAST], str(p),
               "--overwrite")
        assert _tree(p) == before
    out = tmp_path / "b"
    assert main(["baseline", "--size", "64K", "-o", str(out), *FAST]) == 0
    assert main(["baseline", "--size", "64K", "-o", str(out), *FAST]) == 0
    assert output_kind(str(out)) == "baseline"
    # the report goes beside the output (b.report.json), none for the refused runs
    assert sorted(os.listdir(tmp_path)) == ["b", "b.report.json", "dir", "file"]


def test_report_problems_are_found_before_the_job_runs(tmp_path, capsys):
    mesh = _cube(tmp_path / "cube.ply")
    img = tmp_path / "a.png"
    _fails(capsys, ["render", mesh, "-o", str(img), "--size", "16x16",
                    "--report", str(tmp_path / "missing" / "r.json"), *FAST],
           "does not exist")
    (tmp_path / "rdir").mkdir()
    _fails(capsys, ["render", mesh, "-o", str(img), "--size", "16x16",
                    "--report", str(tmp_path / "rdir"), *FAST], "directory")
    _fails(capsys, ["render", mesh, "-o", str(img), "--size", "16x16", "--report", str(img),
                    *FAST], "two outputs")
    assert not img.exists()  # nothing was published before the refusal
    vol = _raw_volume(tmp_path / "vol.raw")
    _fails(capsys, ["isosurface", vol, "--levels", "10.5", "-o", str(tmp_path / "s"),
                    "--report", str(tmp_path / "rdir"), *FAST], "directory")
    assert not (tmp_path / "s").exists()


def test_python_calls_and_custom_jobs_are_checked_too(tmp_path):
    d = tmp_path / "d"
    d.mkdir()
    vol = _raw_volume(d / "vol.raw")
    with pytest.raises(InputError, match="holds the input"):
        mrviz.isosurface(vol, [10.5], str(d), engine="inline")
    user = tmp_path / "user"
    user.mkdir()
    (user / "f").write_text("f")
    with pytest.raises(InputError, match="--overwrite"):
        mrviz.isosurface(vol, [10.5], str(user), engine="inline")
    r = mrviz.isosurface(vol, [10.5], str(user), engine="inline", overwrite=True)
    assert r.counters["triangles"] > 0 and not (user / "f").exists()
    # a hand-built job with an output: the engine itself refuses the directory
    job = J.identity_job(J.splits(), output=str(d))
    for engine in ("inline", "local"):
        with pytest.raises(InputError, match="--overwrite"):
            mrviz.run(job, engine=engine, workers=1)
    assert sorted(os.listdir(d)) == ["vol.raw", "vol.raw.json"]


def test_dzi_keeps_a_folder_s_own_index_page(tmp_path, capsys):
    mesh = _cube(tmp_path / "cube.ply")
    site = tmp_path / "site"
    site.mkdir()
    (site / "index.html").write_text("<html>my home page</html>")
    args = ["render", mesh, "-o", str(site / "pic.dzi"), "--size", "64x64", *FAST]
    _fails(capsys, args, "index.html", "--overwrite")
    assert (site / "index.html").read_text() == "<html>my home page</html>"
    os.remove(site / "index.html")
    assert main(args) == 0
    assert output_kind(str(site / "pic.dzi")) == "dzi"
    assert output_kind(str(site / "pic_files")) == "dzi"
    # a second pyramid in the same folder shares the viewer page
    assert main([*args[:3], str(site / "other.dzi"), *args[4:]]) == 0
    assert main(args) == 0
