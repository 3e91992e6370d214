"""The default view and shading: a three-quarter view fitted to the object,
the up axis from the file or the data, creases kept sharp, reports that never
clobber one another."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from PIL import Image

from mrviz.camera import FIT_MARGIN, Camera, _corners, infer_up
from mrviz.cli import main
from mrviz.io.meshes import corner_normals, write_ply

CUBE_V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
                   [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], np.float32)
CUBE_F = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                   [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])


# --------------------------------------------------------------------------- framing


@pytest.mark.parametrize("kw", [{}, {"azimuth": 0, "elevation": 0}, {"up": "z"},
                                {"up": "-y", "front": "z"}, {"fov": 70}, {"ortho": True},
                                {"azimuth": 120, "elevation": -30, "up": "x"}])
def test_the_projected_box_fills_the_frame(kw):
    b = np.array([[0.0, -1, 2], [3, 1, 2.5]])
    w, h = 200, 120
    cam = Camera.around(b, w, h, **kw)
    p = cam.project(_corners(b))
    x0, x1, y0, y1 = p[:, 0].min(), p[:, 0].max(), p[:, 1].min(), p[:, 1].max()
    # centred, inside, and touching the margin along one direction
    assert x0 + x1 == pytest.approx(w, abs=0.01) and y0 + y1 == pytest.approx(h, abs=0.01)
    fill = max((x1 - x0) / w, (y1 - y0) / h)
    assert fill == pytest.approx(FIT_MARGIN, abs=1e-3)
    assert x0 > 0 and y0 > 0 and x1 < w and y1 < h


def test_default_view_is_three_quarter_with_the_up_axis_up():
    b = np.array([[0.0, 0, 0], [1, 1, 1]])
    cam = Camera.around(b, 100, 100, up="z")
    f = cam.forward
    # looking down at the box from above (elevation 25) and from a corner (azimuth 35)
    assert f[2] == pytest.approx(-np.sin(np.radians(25)), abs=1e-9)
    assert abs(f[0]) > 0.2 and abs(f[1]) > 0.2
    # the top face's corners are above the bottom face's on screen
    p = cam.project(_corners(b))
    top, bottom = p[_corners(b)[:, 2] == 1, 1], p[_corners(b)[:, 2] == 0, 1]
    assert top.mean() < bottom.mean()


def test_up_axis_from_the_data():
    rng = np.random.default_rng(0)
    # a terrain: z extent a tenth of the others
    xy = rng.uniform(0, 1000, (500, 3, 2))
    terrain = np.concatenate([xy, rng.uniform(0, 100, (500, 3, 1))], axis=2)
    b = np.array([terrain.reshape(-1, 3).min(0), terrain.reshape(-1, 3).max(0)])
    assert infer_up(terrain, b, "y")[0] == "z"
    # a cube standing on a big flat base at y = 0, open on top: y up
    base = np.array([[[0, 0, 0], [4, 0, 0], [4, 0, 4]], [[0, 0, 0], [4, 0, 4], [0, 0, 4]]])
    walls = rng.uniform(0, 4, (400, 3, 3)) + np.array([0, 0.5, 0])
    tris = np.concatenate([base, walls])
    b = np.array([tris.reshape(-1, 3).min(0), tris.reshape(-1, 3).max(0)])
    up, why = infer_up(tris, b, "z")
    assert up == "y" and "flat base" in why
    # nothing to go by: the format's convention
    blob = rng.normal(size=(300, 3, 3))
    b = np.array([blob.reshape(-1, 3).min(0), blob.reshape(-1, 3).max(0)])
    assert infer_up(blob, b, "z") == ("z", "the format's convention")


# --------------------------------------------------------------------------- shading


def test_creased_normals_of_a_cube_are_its_face_normals():
    n = corner_normals(CUBE_V, CUBE_F)
    v = CUBE_V[CUBE_F].astype(np.float64)
    face = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    face /= np.linalg.norm(face, axis=1, keepdims=True)
    np.testing.assert_allclose(np.abs(np.einsum("fkc,fc->fk", n, face)), 1.0, atol=1e-6)
    # smooth: every corner the mean of the three faces at its cube corner
    s = corner_normals(CUBE_V, CUBE_F, feature_angle=180.0)
    np.testing.assert_allclose(np.abs(s), 1 / np.sqrt(3), atol=1e-6)


def test_flat_faces_of_a_cube_come_out_uniformly_lit(tmp_path):
    mesh = str(tmp_path / "cube.ply")
    write_ply(mesh, CUBE_V, CUBE_F)
    out = {}
    for shading in ("auto", "smooth", "flat"):
        png = tmp_path / f"{shading}.png"
        # orthographic: the headlight comes from one direction over the whole image
        assert main(["render", mesh, "-o", str(png), "--size", "160x160", "--shading", shading,
                     "--up", "z", "--ortho", "--engine", "inline", "--no-progress"]) == 0
        out[shading] = np.asarray(Image.open(png).convert("RGBA")).astype(int)
    # the three visible faces: three colours, each uniform inside the face
    im = out["auto"]
    inside = im[..., 3] == 255
    colours, counts = np.unique(im[inside][:, :3], axis=0, return_counts=True)
    big = colours[counts > 0.05 * inside.sum()]
    assert len(big) == 3
    assert counts[counts > 0.05 * inside.sum()].sum() > 0.97 * inside.sum()
    np.testing.assert_array_equal(out["auto"], out["flat"])
    # averaged normals across the 90 degree edges: gradients everywhere
    colours, counts = np.unique(out["smooth"][inside][:, :3], axis=0, return_counts=True)
    assert counts.max() < 0.2 * inside.sum()


# --------------------------------------------------------------------------- reports


def test_two_outputs_with_one_stem_keep_their_own_reports(tmp_path, capsys):
    from mrviz.viewer.page import find_report

    mesh = str(tmp_path / "bike.ply")
    write_ply(mesh, CUBE_V, CUBE_F)
    png, dzi = str(tmp_path / "bike.png"), str(tmp_path / "bike.dzi")
    for out, size in ((png, "64x48"), (dzi, "96x64")):
        assert main(["render", mesh, "-o", out, "--size", size, "--engine", "inline",
                     "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert f"report: {png}.report.json" in text and f"report: {dzi}.report.json" in text
    reps = {p: json.load(open(p + ".report.json")) for p in (png, dzi)}
    assert reps[png]["render"]["size"] == [64, 48] and reps[dzi]["render"]["size"] == [96, 64]
    assert reps[png]["output"] == "bike.png" and reps[dzi]["output"] == "bike.dzi"
    assert find_report(png) == png + ".report.json"
    assert find_report(dzi) == dzi + ".report.json"
    # the old name (bike.report.json) is read where it is unambiguous: it names the
    # output, or nothing else shares its stem
    os.rename(png + ".report.json", str(tmp_path / "bike.report.json"))
    assert find_report(png) == str(tmp_path / "bike.report.json")
    assert find_report(dzi) == dzi + ".report.json"
    old = reps[png]
    del old["output"]
    json.dump(old, open(tmp_path / "bike.report.json", "w"))
    assert find_report(png) is None  # bike.dzi shares the stem: whose is it?
    os.remove(dzi)
    assert find_report(png) == str(tmp_path / "bike.report.json")
