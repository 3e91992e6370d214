"""Inputs recognised by content: every format, renamed, truncated and random.

The files are written by other libraries where one exists (meshio, nibabel,
numpy, Pillow) or by hand from the format's definition, never by the sniffer."""

from __future__ import annotations

import gzip
import os
import shutil
import struct

import numpy as np
import pytest

from mrviz.cli import main
from mrviz.errors import InputError
from mrviz.io.sniff import expect, identify

TET_POINTS = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float64)
TRI = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 0, 0], [0, 1, 0], [0, 0, 1]]],
               np.float32)


def _ply_ascii(p):
    p.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                 "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
                 "end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")


def _ply_binary(p):
    head = (b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n"
            b"property float y\nproperty float z\nelement face 1\n"
            b"property list uchar int vertex_indices\nend_header\n")
    body = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], "<f4").tobytes()
    p.write_bytes(head + body + b"\x03" + np.array([0, 1, 2], "<i4").tobytes())


def _obj(p):
    p.write_text("# a triangle\no tri\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nf 1//1 2//1 3//1\n")


def _stl_binary(p):
    rec = np.zeros(2, [("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
    rec["v"] = TRI
    p.write_bytes(b"solid but binary".ljust(80, b" ") + struct.pack("<I", 2) + rec.tobytes())


def _stl_ascii(p):
    p.write_text("solid t\n facet normal 0 0 1\n  outer loop\n   vertex 0 0 0\n   vertex 1 0 0\n"
                 "   vertex 0 1 0\n  endloop\n endfacet\nendsolid t\n")


def _soup(p):
    from mrviz.io.soup import write_soup

    write_soup(str(p), TRI)


def _meshio(fmt):
    def write(p):
        import meshio

        m = meshio.Mesh(TET_POINTS, [("tetra", np.array([[0, 1, 2, 3]]))],
                        point_data={"T": np.arange(4.0)})
        kw = {"binary": False} if fmt == "gmsh" else {}
        meshio.write(str(p), m, file_format=fmt, **kw)
    return write


def _nifti(p):
    import nibabel as nib

    nib.save(nib.Nifti1Image(np.zeros((4, 4, 4), np.uint8), np.eye(4)), str(p))


def _npy(p):
    np.save(p, np.zeros((3, 4, 5), np.float32))


def _raw(p):
    np.zeros((3, 4, 5), np.uint8).tofile(p)
    (p.parent / (p.name + ".json")).write_text('{"shape": [3, 4, 5], "dtype": "uint8"}')


def _png(p):
    from PIL import Image

    Image.new("RGBA", (4, 4)).save(p)


# name, writer, format, a command that reads it, one that does not (and the advice)
CASES = [
    ("a.ply", _ply_ascii, "ply", "render", ("isosurface", "mrviz render")),
    ("b.ply", _ply_binary, "ply", "render", ("volume-render", "mrviz render")),
    ("m.obj", _obj, "obj", "render", ("isosurface", "mrviz render")),
    ("b.stl", _stl_binary, "stl", "render", ("volume-render", "mrviz render")),
    ("a.stl", _stl_ascii, "stl", "render", ("isosurface", "mrviz render")),
    ("t.soup", _soup, "soup", "render", ("isosurface", "mrviz render")),
    ("m.vtu", _meshio("vtu"), "vtu", "volume-render", ("render", "mrviz volume-render")),
    ("m.vtk", _meshio("vtk"), "vtk", "volume-render", ("render", "mrviz volume-render")),
    ("m.msh", _meshio("gmsh"), "msh", "volume-render", ("render", "mrviz volume-render")),
    ("v.nii", _nifti, "nifti", "isosurface", ("render", "mrviz isosurface or volume-render")),
    ("v.nii.gz", _nifti, "nifti", "isosurface", ("render", "mrviz isosurface or volume-render")),
    ("v.npy", _npy, "npy", "volume-render", ("render", "mrviz isosurface or volume-render")),
    ("v.raw", _raw, "raw", "isosurface", ("simplify", "mrviz isosurface or volume-render")),
    ("i.png", _png, "png", None, ("render", "mrviz view")),
]
KIND_OF = {"render": ("mesh", "soup"), "isosurface": ("volume",),
           "volume-render": ("tetmesh", "tets", "volume"), "simplify": ("mesh", "soup")}


@pytest.mark.parametrize("name, write, fmt, reader, other", CASES, ids=[c[0] for c in CASES])
def test_each_format_by_content(tmp_path, name, write, fmt, reader, other):
    p = tmp_path / name
    write(p)
    assert identify(str(p)).format == fmt
    if reader:
        assert expect(str(p), KIND_OF[reader], reader).format == fmt
    command, advice = other
    with pytest.raises(InputError) as e:
        expect(str(p), KIND_OF[command], command)
    assert f"{command} does not read it; use {advice}" in str(e.value) or \
        (fmt == "png" and "mrviz view" in str(e.value))


WRONG = {"ply": ".stl", "obj": ".ply", "stl": ".obj", "vtu": ".msh", "vtk": ".vtu",
         "msh": ".vtk", "nifti": ".npy", "npy": ".nii", "png": ".ply"}


@pytest.mark.parametrize("name, write, fmt, reader, other",
                         [c for c in CASES if c[2] in WRONG], ids=[c[0] for c in CASES
                                                                   if c[2] in WRONG])
def test_renamed_files_are_named_for_what_they_are(tmp_path, name, write, fmt, reader, other):
    src = tmp_path / name
    write(src)
    for ext in (WRONG[fmt], ".dat", ""):
        dst = tmp_path / ("renamed" + ext)
        shutil.copy(src, dst)
        with pytest.raises(InputError) as e:
            expect(str(dst), ("mesh", "soup", "tetmesh", "volume", "image"), "render")
        msg = str(e.value)
        assert "rename it to end in ." + ({"nifti": "nii"}.get(fmt, fmt)) in msg, msg
        assert identify(str(dst)).format == fmt
        os.remove(dst)


def test_a_soup_only_by_its_name_or_sidecar(tmp_path, capsys):
    # the case: a truncated OBJ text under another name rendered as 100,000
    # garbage triangles; random bytes rendered too
    obj = tmp_path / "m.obj"
    _obj(obj)
    cut = tmp_path / "mesh.bin"
    cut.write_bytes(obj.read_bytes()[:-7])
    rnd = tmp_path / "noise"
    rnd.write_bytes(np.random.default_rng(0).bytes(36 * 1000))
    for p, what in ((cut, "Wavefront OBJ"), (rnd, "binary data of no known format")):
        assert main(["render", str(p), "-o", str(tmp_path / "x.png"), "--engine", "inline"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and what in err, err
    assert not os.path.exists(tmp_path / "x.png")
    # the same bytes named .soup are a soup (nothing else can say so)
    shutil.copy(rnd, tmp_path / "noise.soup")
    assert identify(str(tmp_path / "noise.soup")).format == "soup"
    # text named .soup is not
    shutil.copy(obj, tmp_path / "text.soup")
    with pytest.raises(InputError, match="a Wavefront OBJ mesh, but its name says triangle soup"):
        expect(str(tmp_path / "text.soup"), ("mesh", "soup"), "render")


RANDOM_NAMES = ["r.ply", "r.obj", "r.stl", "r.vtu", "r.vtk", "r.msh", "r.nii", "r.nii.gz",
                "r.npy", "r.soup", "r.dat", "r"]


@pytest.mark.parametrize("name", RANDOM_NAMES)
def test_random_bytes_are_refused_in_one_line(tmp_path, capsys, name):
    p = tmp_path / name
    p.write_bytes(np.random.default_rng(len(name)).bytes(5000))
    for cmd in (["render", str(p), "-o", str(tmp_path / "x.png")],
                ["volume-render", str(p), "-o", str(tmp_path / "x.png")],
                ["isosurface", str(p), "--levels", "1", "-o", str(tmp_path / "o")]):
        assert main([*cmd, "--engine", "inline", "--no-progress"]) == 2, cmd
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err.startswith(f"mrviz: error: {p}"), err
    assert sorted(os.listdir(tmp_path)) == [name]


TRUNCATED = [
    ("b.stl", _stl_binary, 100, "truncated"),
    ("b.ply", _ply_binary, -5, "truncated"),
    ("v.npy", _npy, -20, "v.npy"),
    ("v.nii.gz", _nifti, 0.5, "v.nii.gz"),
    ("t.soup", _soup, -3, "not a whole number"),
]


@pytest.mark.parametrize("name, write, cut, what", TRUNCATED, ids=[t[0] for t in TRUNCATED])
def test_truncated_files_are_refused(tmp_path, capsys, monkeypatch, name, write, cut, what):
    monkeypatch.setenv("MRVIZ_CACHE", str(tmp_path / "cache"))
    full = tmp_path / ("full-" + name)
    write(full)
    data = full.read_bytes()
    if name.endswith(".gz"):
        data = gzip.compress(gzip.decompress(data)[: 352 + 10])
    else:
        data = data[:cut] if cut > 0 else data[:cut]
    p = tmp_path / name
    p.write_bytes(data)
    if name.endswith(".soup"):
        shutil.copy(str(full) + ".json", str(p) + ".json")
    cmd = "render" if name.endswith((".stl", ".ply", ".soup")) else "isosurface"
    args = ["--levels", "0.5", "-o", str(tmp_path / "o")] if cmd == "isosurface" else \
        ["-o", str(tmp_path / "x.png")]
    assert main([cmd, str(p), *args, "--engine", "inline", "--no-progress"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if "error" in ln]
    assert len(err) == 1 and what in err[0], err


def test_volume_mesh_given_to_render_and_convert(tmp_path, capsys):
    p = tmp_path / "mesh.vtu"
    _meshio("vtu")(p)
    assert main(["render", str(p), "-o", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err
    assert "(volume mesh): render does not read it; use mrviz volume-render" in err
    assert main(["convert", str(p), "-o", str(tmp_path / "m.soup")]) == 2
    assert "-o mesh.tets" in capsys.readouterr().err


def test_volume_render_options_that_do_not_apply(tmp_path, capsys):
    v = tmp_path / "v.npy"
    np.save(v, np.zeros((3, 3, 3), np.float32))
    assert main(["volume-render", str(v), "--scalar", "density", "-o", str(tmp_path / "x.png"),
                 "--engine", "inline"]) == 2
    assert "--scalar" in capsys.readouterr().err
    m = tmp_path / "m.vtu"
    _meshio("vtu")(m)
    assert main(["volume-render", str(m), "--spacing", "1", "1", "2", "-o",
                 str(tmp_path / "x.png"), "--engine", "inline"]) == 2
    assert "--spacing" in capsys.readouterr().err
