"""The isosurface job: slab independence, engines, analytic and peer truths, bad input."""

from __future__ import annotations

import json
import os
import re
import warnings

import numpy as np
import pytest
from conftest import DATA, unavailable

import mrviz
from mrviz.cli import main
from mrviz.errors import InputError
from mrviz.io.meshes import read_ply
from mrviz.io.soup import read_soup
from mrviz.io.volume import write_raw
from mrviz.jobs.isosurface import IsosurfaceWarning, parse_count, parse_levels

HEAD = os.path.join(DATA, "t1_head_256.nii.gz")


def smooth_field(shape=(20, 16, 18), seed=1) -> np.ndarray:
    """A smooth random field (sum of a few random waves), float32."""
    rng = np.random.default_rng(seed)
    z, y, x = np.meshgrid(*(np.arange(n, dtype=np.float64) for n in shape), indexing="ij")
    f = np.zeros(shape)
    for _ in range(6):
        k = rng.normal(0, 0.35, 3)
        f += np.cos(k[0] * x + k[1] * y + k[2] * z + rng.uniform(0, 6.3))
    return f.astype(np.float32)


def area_volume(tris: np.ndarray) -> tuple[float, float]:
    p = tris.astype(np.float64)
    cr = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    return 0.5 * np.linalg.norm(cr, axis=1).sum(), np.einsum("ij,ij->", p[:, 0], cr) / 6.0


def run_iso(path, levels, out, **kw):
    kw.setdefault("engine", "inline")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IsosurfaceWarning)
        return mrviz.isosurface(str(path), levels, str(out), **kw)


def files(out) -> dict[str, bytes]:
    return {n: open(os.path.join(out, n), "rb").read() for n in sorted(os.listdir(out))
            if n != "isosurface.json"}


# --------------------------------------------------------------------------- slabs and engines


def test_slab_count_never_changes_the_result(tmp_path):
    f = smooth_field()
    np.save(tmp_path / "f.npy", f)
    outs = {}
    for slabs in (1, 3, 17):
        out = tmp_path / f"o{slabs}"
        r = run_iso(tmp_path / "f.npy", [-0.7, 0.5], out, soup=True, normals=True, slabs=slabs,
                    workers=1)
        assert r.report["steps"][0]["maps"] == slabs
        outs[slabs] = files(out)
    assert outs[1] == outs[3] == outs[17]
    # the welded mesh has no duplicate vertices at the seams: one vertex per position
    m = read_ply(str(tmp_path / "o17" / "iso_001.ply"))
    assert len(m.faces) > 500
    assert len(np.unique(m.vertices, axis=0)) == len(m.vertices)
    # and it is the soup, welded: the same triangles
    tris, _ = read_soup(str(tmp_path / "o17" / "iso_001.soup"))
    np.testing.assert_array_equal(m.vertices[m.faces], tris)


def test_same_bytes_on_every_engine(tmp_path, engine):
    f = smooth_field((24, 14, 15), seed=4)
    write_raw(str(tmp_path / "f.raw"), f, spacing=(0.5, 1.0, 1.5))
    ref = tmp_path / "ref"
    run_iso(tmp_path / "f.raw", [-1.0, 0.0, 0.8], ref, soup=True, normals=True, slabs=1)
    out = tmp_path / engine
    # 5 slabs: every surface is joined from parts written by different map tasks
    r = run_iso(tmp_path / "f.raw", [-1.0, 0.0, 0.8], out, soup=True, normals=True, slabs=5,
                engine=engine, workers=2)
    step = r.report["steps"][0]
    assert step["maps"] == 5 and step["reducers"] == 0  # map-only: nothing shuffled
    assert r.report["disk_written"] == 0  # no map output files: the maps write the parts
    assert files(out) == files(ref)
    assert r.counters["triangles"] == sum(
        row["triangles"] for row in r.report["isosurface"]["levels"])


# --------------------------------------------------------------------------- analytic


def test_sphere_through_the_job_within_1_percent(tmp_path):
    n, h = 44, 0.06
    g = (np.arange(n) - (n - 1) / 2) * h
    z, y, x = np.meshgrid(g, g, g, indexing="ij")
    radius = 1.1
    f = radius - np.sqrt(x * x + y * y + z * z)
    write_raw(str(tmp_path / "s.raw"), f, spacing=(h, h, h), origin=(g[0], g[0], g[0]))
    run_iso(tmp_path / "s.raw", [0.0], tmp_path / "o", slabs=4, soup=True, ply=False)
    tris, _ = read_soup(str(tmp_path / "o" / "iso_000.soup"))
    a, v = area_volume(tris)
    assert abs(a / (4 * np.pi * radius**2) - 1) < 0.01
    assert abs(v / (4 / 3 * np.pi * radius**3) - 1) < 0.01  # positive: outward winding
    assert np.abs(tris.reshape(-1, 3)).max() <= radius + h  # placed by spacing and origin
    side = json.load(open(tmp_path / "o" / "iso_000.soup.json"))
    assert side["count"] == len(tris)
    np.testing.assert_allclose(side["bounds"], [[-radius] * 3, [radius] * 3], atol=h)


def test_axis_order_gives_the_same_world_surface(tmp_path):
    # A ball off-centre in a box; the Fortran-order copy is sliced along x instead
    # of z. Marching cubes is not invariant under axis permutation (diagonals of
    # non-planar loops), but the vertices - interpolated on the same grid edges -
    # are the same points, and the world surface keeps its outward winding.
    z, y, x = np.meshgrid(np.arange(12.0), np.arange(10.0), np.arange(9.0), indexing="ij")
    f = 3.2 - np.sqrt((x - 3.7) ** 2 + (y - 4.1) ** 2 + (z - 5.3) ** 2)
    np.save(tmp_path / "c.npy", f)
    np.save(tmp_path / "f.npy", np.asfortranarray(f))
    run_iso(tmp_path / "c.npy", [0.0], tmp_path / "oc", soup=True)
    run_iso(tmp_path / "f.npy", [0.0], tmp_path / "of", slabs=3, soup=True)
    tc, _ = read_soup(str(tmp_path / "oc" / "iso_000.soup"))
    tf, _ = read_soup(str(tmp_path / "of" / "iso_000.soup"))
    np.testing.assert_array_equal(np.unique(tc.reshape(-1, 3), axis=0),
                                  np.unique(tf.reshape(-1, 3), axis=0))
    (ac, vc), (af, vf) = area_volume(tc), area_volume(tf)
    exact = 4 / 3 * np.pi * 3.2**3
    assert abs(vc / exact - 1) < 0.1 and abs(vf / exact - 1) < 0.1  # coarse: r = 3.2 cells
    assert abs(af / ac - 1) < 0.005 and abs(vf / vc - 1) < 0.005


# --------------------------------------------------------------------------- topology, peer


def edge_counts(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    und = np.sort(e, axis=1)
    _, cnt = np.unique(und, axis=0, return_counts=True)
    _, dcnt = np.unique(e, axis=0, return_counts=True)
    return cnt, dcnt


def test_head_surfaces_are_closed_off_the_boundary(tmp_path):
    import nibabel as nib

    if not os.path.exists(HEAD):
        unavailable(f"real data not found: {HEAD}")
    vol = np.asarray(nib.load(HEAD).dataobj).T[::3, ::3, ::3].copy()  # 86^3 uint8
    np.save(tmp_path / "h.npy", vol)
    run_iso(tmp_path / "h.npy", [35.5, 120.5], tmp_path / "o", slabs=5)
    nz, ny, nx = vol.shape
    for i in range(2):
        m = read_ply(str(tmp_path / "o" / f"iso_{i:03d}.ply"))
        v = m.vertices
        on_b = ((v[:, 0] <= 0) | (v[:, 0] >= nx - 1) | (v[:, 1] <= 0) | (v[:, 1] >= ny - 1)
                | (v[:, 2] <= 0) | (v[:, 2] >= nz - 1))
        inner = m.faces[~on_b[m.faces].any(axis=1)]  # triangles away from the boundary
        e = np.sort(np.concatenate([m.faces[:, [0, 1]], m.faces[:, [1, 2]], m.faces[:, [2, 0]]]),
                    axis=1)
        keys, cnt = np.unique(e, axis=0, return_counts=True)
        interior = ~(on_b[keys[:, 0]] & on_b[keys[:, 1]])
        assert len(inner) > 1000
        assert np.all(cnt[interior] == 2), np.bincount(cnt[interior])
        # every directed edge once: consistent winding
        d = np.concatenate([m.faces[:, [0, 1]], m.faces[:, [1, 2]], m.faces[:, [2, 0]]])
        assert len(np.unique(d, axis=0)) == len(d)


def test_against_scikit_image_lorensen_on_the_head(tmp_path):
    """Peer check. Tolerance: in cells without an ambiguous face both tables cut the
    same loops, so the triangle counts there are equal and the areas agree within
    1 % (only the choice of diagonals of non-planar loops differs). In cells with
    an ambiguous face the classic table and our asymptotic decider (plus the
    centre-vertex fans that keep us crack-free) choose different topology, so the
    totals may differ by a few percent on this noisy MRI (ambiguous cells carry a
    fifth of the triangles at low levels): 3 % in count, 6 % in area."""
    import nibabel as nib
    from skimage.measure import marching_cubes as sk_mc

    from mrviz.kernels import mc_tables

    if not os.path.exists(HEAD):
        unavailable(f"real data not found: {HEAD}")
    vol = np.asarray(nib.load(HEAD).dataobj).T[::2, ::2, ::2].copy()  # (z, y, x) 128^3
    np.save(tmp_path / "h.npy", vol)
    levels = [40.5, 100.5, 150.5]  # between the integer voxel values: no ties
    run_iso(tmp_path / "h.npy", levels, tmp_path / "o", slabs=3, soup=True, ply=False)
    nz, ny, nx = vol.shape
    for i, lv in enumerate(levels):
        ours, _ = read_soup(str(tmp_path / "o" / f"iso_{i:03d}.soup"))
        sv, sf, _, _ = sk_mc(vol.astype(np.float32), lv, method="lorensen")
        peer = sv[sf][:, :, ::-1]  # skimage gives (axis0, axis1, axis2) = (z, y, x)
        bits = (vol >= lv).astype(np.int64)
        case = np.zeros((nz - 1, ny - 1, nx - 1), np.int64)
        for c, (dx, dy, dz) in enumerate(mc_tables.CORNERS):
            case |= bits[dz : dz + nz - 1, dy : dy + ny - 1, dx : dx + nx - 1] << c
        amb = mc_tables.AMBIGUOUS_FACES[case] > 0

        def split(t, amb=amb):
            c = np.floor(t.astype(np.float64).mean(axis=1)).astype(np.int64)
            a = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
            m = amb[c[:, 2], c[:, 1], c[:, 0]]
            return (~m).sum(), a[~m].sum(), len(t), a.sum()

        n0, a0, n, a = split(ours)
        m0, b0, m, b = split(peer.astype(np.float32))
        assert n0 == m0
        assert abs(a0 / b0 - 1) < 0.01
        assert abs(n / m - 1) < 0.03 and abs(a / b - 1) < 0.06


# --------------------------------------------------------------------------- levels and bad input


def test_out_of_range_and_constant_volumes_warn_and_write_empty_surfaces(tmp_path):
    f = smooth_field((8, 8, 8))
    np.save(tmp_path / "f.npy", f)
    with pytest.warns(IsosurfaceWarning, match="outside the data range"):
        r = mrviz.isosurface(str(tmp_path / "f.npy"), [0.0, 50.0], str(tmp_path / "o"),
                             soup=True, engine="inline")
    rows = r.report["isosurface"]["levels"]
    assert rows[0]["triangles"] > 0 and rows[1]["triangles"] == 0
    assert os.path.getsize(tmp_path / "o" / "iso_001.soup") == 0
    assert read_ply(str(tmp_path / "o" / "iso_001.ply")).faces.shape == (0, 3)
    np.save(tmp_path / "c.npy", np.full((5, 5, 5), 7, np.uint8))
    with pytest.warns(IsosurfaceWarning, match="constant"):
        r = mrviz.isosurface(str(tmp_path / "c.npy"), output=str(tmp_path / "oc"), count=3,
                             engine="inline")
    assert [row["triangles"] for row in r.report["isosurface"]["levels"]] == [0, 0, 0]


def test_levels_count_is_evenly_spaced_inside_the_range(tmp_path):
    f = np.linspace(0, 10, 6 * 6 * 6).reshape(6, 6, 6)
    np.save(tmp_path / "f.npy", f)
    r = run_iso(tmp_path / "f.npy", None, tmp_path / "o", count=4)
    assert [row["isovalue"] for row in r.report["isosurface"]["levels"]] == [2.0, 4.0, 6.0, 8.0]
    # integer voxels: half-integers, so that no voxel sits exactly on an isovalue
    np.save(tmp_path / "u.npy", np.arange(6 * 6 * 6, dtype=np.uint8).reshape(6, 6, 6))
    r = run_iso(tmp_path / "u.npy", None, tmp_path / "ou", count=3)
    assert [row["isovalue"] for row in r.report["isosurface"]["levels"]] == [53.5, 107.5, 161.5]


def test_nan_region_produces_no_triangles(tmp_path):
    f = smooth_field((10, 10, 10))
    f[:, :, 5:] = np.nan
    np.save(tmp_path / "f.npy", f)
    run_iso(tmp_path / "f.npy", [0.0], tmp_path / "o", slabs=2, soup=True)
    tris, _ = read_soup(str(tmp_path / "o" / "iso_000.soup"))
    assert len(tris) > 0 and tris[:, :, 0].max() <= 4.0  # no cell touching x >= 5


def test_parse_levels_are_always_isovalues_and_the_count_is_its_own():
    # issue 13: "--levels 40" is the isovalue 40, not forty surfaces
    np.testing.assert_array_equal(parse_levels(["40"]), [40.0])
    np.testing.assert_array_equal(parse_levels(40), [40.0])
    np.testing.assert_array_equal(parse_levels(["5.0"]), [5.0])
    np.testing.assert_array_equal(parse_levels(["1", "2.5", "-3e1"]), [1, 2.5, -30])
    for bad, msg in ((["a"], "not a number"), (["1", "x"], "not a number"),
                     (["nan"], "finite"), ([], "give one or more"),
                     ([True], "not a number")):
        with pytest.raises(InputError, match=msg):
            parse_levels(bad)
    assert parse_count("5") == 5
    for bad in (0, 255, "x", 2.5, True):
        with pytest.raises(InputError, match="--count"):
            parse_count(bad)


def test_bad_inputs_through_the_api(tmp_path):
    p = tmp_path / "v.raw"
    np.zeros((4, 4, 4), np.int16).tofile(p)
    (tmp_path / "v.raw.json").write_text(json.dumps({"shape": [4, 4, 3], "dtype": "int16"}))
    with pytest.raises(InputError, match="needs 96 bytes but the file has 128"):
        mrviz.isosurface(str(p), [1.0], str(tmp_path / "o"), engine="inline")
    np.save(tmp_path / "i.npy", np.zeros((3, 3, 3), np.int32))
    with pytest.raises(InputError, match="unsupported voxel dtype int32"):
        mrviz.isosurface(str(tmp_path / "i.npy"), [1.0], str(tmp_path / "o"), engine="inline")
    np.save(tmp_path / "g.npy", np.zeros((3, 3, 3)))
    with pytest.raises(InputError, match="not a number"):
        mrviz.isosurface(str(tmp_path / "g.npy"), ["high"], str(tmp_path / "o"),
                         engine="inline")
    assert not os.path.exists(tmp_path / "o")


def test_command_line(tmp_path, capsys):
    f = smooth_field((9, 9, 9))
    np.save(tmp_path / "f.npy", f)
    out = tmp_path / "o"
    assert main(["isosurface", str(tmp_path / "f.npy"), "--levels", "0.1", "9",
                 "-o", str(out), "--engine", "inline", "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "warning" in text and "outside the data range" in text and "isovalue 0.1" in text
    summary = json.load(open(out / "isosurface.json"))
    assert [r["isovalue"] for r in summary["levels"]] == [0.1, 9.0]
    assert os.path.exists(str(out) + ".report.json")
    assert main(["isosurface", str(tmp_path / "f.npy"), "--levels", "x",
                 "-o", str(out), "--engine", "inline"]) == 2
    assert "--levels: not a number" in capsys.readouterr().err
    assert main(["isosurface", str(tmp_path / "missing.npy"), "--levels", "1.0",
                 "-o", str(out), "--engine", "inline"]) == 2


# --------------------------------------------------------------------------- render chaining


def test_render_chained_equals_rendering_the_written_surface(tmp_path):
    from PIL import Image

    from mrviz.api import render_isosurface
    from mrviz.io.volume import open_volume
    from mrviz.jobs.isosurface_render import volume_bounds

    z, y, x = np.meshgrid(np.arange(20.0), np.arange(18.0), np.arange(16.0), indexing="ij")
    f = 6.5 - np.sqrt((x - 7.2) ** 2 + (y - 8.1) ** 2 + (z - 9.6) ** 2) + 0.4 * np.sin(x)
    np.save(tmp_path / "b.npy", f)
    view = {"size": (96, 80), "azimuth": 30.0, "elevation": 20.0, "up": "y",
            "bounds": volume_bounds(open_volume(str(tmp_path / "b.npy")))}
    render_isosurface(str(tmp_path / "b.npy"), [0.0], str(tmp_path / "chained.png"),
                      normals=False, engine="inline", slabs=3, **view)
    run_iso(tmp_path / "b.npy", [0.0], tmp_path / "o", soup=True)
    mrviz.render(str(tmp_path / "o" / "iso_000.soup"), str(tmp_path / "direct.png"),
                 engine="inline", **view)
    a = np.asarray(Image.open(tmp_path / "chained.png").convert("RGBA")).astype(int)
    b = np.asarray(Image.open(tmp_path / "direct.png").convert("RGBA")).astype(int)
    assert (b[..., 3] > 0).sum() > 500
    np.testing.assert_array_equal(a[..., 3], b[..., 3])  # same coverage
    assert (np.abs(a - b).max(axis=2) <= 1).mean() > 0.999


def test_command_line_render(tmp_path, capsys):
    from PIL import Image

    np.save(tmp_path / "f.npy", smooth_field((12, 12, 12)))
    png = tmp_path / "r.png"
    assert main(["isosurface", str(tmp_path / "f.npy"), "--count", "3", "--render", str(png),
                 "--size", "64x48", "--effect", "glass", "--engine", "inline",
                 "--no-progress"]) == 0
    im = np.asarray(Image.open(png).convert("RGBA"))
    assert im.shape == (48, 64, 4) and (im[..., 3] > 0).sum() > 100
    # distinct colours for the three surfaces
    assert len(np.unique(im[im[..., 3] > 0][:, :3] // 32, axis=0)) >= 3
    assert "isosurface triangles rendered" in capsys.readouterr().out


# --------------------------------------------------------------------------- parts: slab ranges


def reference_ply(tmp_path, f, level, normals, name="ref.ply"):
    """The PLY of the whole volume in one piece, welded in memory (the kernel's
    hash weld, not the streamed part weld nor the seam merge)."""
    from mrviz.jobs.isosurface import write_level_ply
    from mrviz.kernels.marching_cubes import marching_cubes_chunks

    recs = [r for _, r in marching_cubes_chunks(f, [level], normals=normals, ids=True)]
    path = str(tmp_path / name)
    write_level_ply(path, recs, normals)
    return open(path, "rb").read()


def test_slab_and_group_counts_never_change_the_result(tmp_path):
    # two blobs apart along z: some slabs of a level hold no triangles, so
    # parts are not always neighbours; more workers than slabs deal the
    # isovalues out in groups (one task per slab and group)
    z, y, x = np.meshgrid(np.arange(34.0), np.arange(13.0), np.arange(12.0), indexing="ij")
    f = np.maximum(4.5 - np.sqrt((x - 5.5) ** 2 + (y - 6) ** 2 + (z - 7) ** 2),
                   5.2 - np.sqrt((x - 6) ** 2 + (y - 6.5) ** 2 + (z - 24.3) ** 2))
    f = (f + 0.3 * smooth_field(f.shape, seed=7)).astype(np.float32)
    np.save(tmp_path / "f.npy", f)
    levels = [0.0, 2.0, 2.0]  # a repeated isovalue is written once and copied
    outs = {}
    for workers, slabs, maps in ((1, 1, 1), (4, 1, 2), (8, 5, 10), (1, 17, 17)):
        out = tmp_path / f"w{workers}s{slabs}"
        r = run_iso(tmp_path / "f.npy", levels, out, soup=True, normals=True, slabs=slabs,
                    workers=workers)
        assert r.report["steps"][0]["maps"] == maps
        outs[maps] = files(out)
        assert sorted(os.listdir(out)) == [".mrviz-output"] + [
            f"iso_{i:03d}.{ext}" for i in range(3) for ext in ("ply", "soup", "soup.json")
        ] + ["isosurface.json"]
    assert outs[1] == outs[2] == outs[10] == outs[17]
    for i, lv in enumerate(levels):
        assert outs[17][f"iso_{i:03d}.ply"] == reference_ply(tmp_path, f, lv, True)
        m = read_ply(str(tmp_path / "w1s17" / f"iso_{i:03d}.ply"))
        assert len(m.faces) > 300
        assert len(np.unique(m.vertices, axis=0)) == len(m.vertices)  # no seam duplicates
        side = json.load(open(tmp_path / "w1s17" / f"iso_{i:03d}.soup.json"))
        tris, _ = read_soup(str(tmp_path / "w1s17" / f"iso_{i:03d}.soup"))
        assert side["count"] == len(tris) == len(m.faces)
        np.testing.assert_array_equal(side["bounds"], [tris.reshape(-1, 3).min(axis=0),
                                                       tris.reshape(-1, 3).max(axis=0)])


def test_streamed_weld_holds_two_slices_only(tmp_path):
    """The map-side weld, fed in pieces, gives the in-memory weld's bytes; its
    table is fixed by the slice size (two slices of edges, one layer of cell
    centres), not by the surface."""
    from mrviz.jobs.isosurface_parts import PartWriter, join_plys, weld_table_bytes
    from mrviz.kernels.marching_cubes import marching_cubes_chunks

    f = smooth_field((40, 20, 22), seed=3)
    recs = np.concatenate([r for _, r in marching_cubes_chunks(f, [0.2], ids=True)])
    stem = str(tmp_path / "iso_000.p000000")
    w = PartWriter(stem, ply=True, soup=False, normals=False, ny=20, nx=22, z_lo=0, z_hi=39)
    for s in range(0, len(recs), 1000):  # pieces of 1000 triangles
        w.add(recs[s:s + 1000])
    w.close()
    assert w._tags.nbytes + w._index.nbytes == weld_table_bytes(20, 22) == 8 * 7 * 20 * 22
    assert len(recs) > 10000 and w.nv > weld_table_bytes(20, 22) // 8
    join_plys([stem], str(tmp_path / "p.ply"), False)
    assert open(tmp_path / "p.ply", "rb").read() == reference_ply(tmp_path, f, 0.2, False)
    assert sorted(os.listdir(tmp_path)) == ["p.ply", "ref.ply"]  # no part files left


def test_no_soup_and_soup_only_report_the_right_counts(tmp_path, capsys):
    """Issue 12: ``--no-soup`` crashed after publishing with ``"triangles": null``;
    it is now the default path (PLY only). Counts come from the PLY faces; the
    soup-only run counts the same triangles."""
    f = smooth_field((14, 12, 11), seed=2)
    np.save(tmp_path / "f.npy", f)
    want = sum(len(r) for _, r in __import__(
        "mrviz.kernels.marching_cubes", fromlist=["x"]).marching_cubes_chunks(f, [0.3]))
    for flags, name, kinds in ((["--no-soup"], "a", {"ply"}), ([], "b", {"ply"}),
                               (["--soup-only"], "c", {"soup", "soup.json"}),
                               (["--soup"], "d", {"ply", "soup", "soup.json"})):
        out = tmp_path / name
        assert main(["isosurface", str(tmp_path / "f.npy"), "--levels", "0.3", "-o", str(out),
                     "--engine", "inline", "--no-progress", *flags]) == 0
        text = capsys.readouterr().out
        assert f"isovalue 0.3: {want:,} triangles" in text
        summary = json.load(open(out / "isosurface.json"))
        assert summary["levels"][0]["triangles"] == want
        assert {n.split(".", 1)[1] for n in os.listdir(out) if n.startswith("iso_0")} == kinds
    assert len(read_ply(str(tmp_path / "a" / "iso_000.ply")).faces) == want
    assert len(read_soup(str(tmp_path / "c" / "iso_000.soup"))[0]) == want


def test_levels_forty_is_the_isovalue_forty(tmp_path, capsys):
    """Issue 13: an integer ``--levels`` is an isovalue; ``--count`` asks for
    evenly spaced ones."""
    np.save(tmp_path / "u.npy", np.arange(6 * 6 * 6, dtype=np.uint8).reshape(6, 6, 6))
    assert main(["isosurface", str(tmp_path / "u.npy"), "--levels", "40", "-o",
                 str(tmp_path / "o"), "--engine", "inline", "--no-progress"]) == 0
    rows = json.load(open(tmp_path / "o" / "isosurface.json"))["levels"]
    assert [r["isovalue"] for r in rows] == [40.0]
    assert main(["isosurface", str(tmp_path / "u.npy"), "--count", "3", "-o",
                 str(tmp_path / "c"), "--engine", "inline", "--no-progress"]) == 0
    rows = json.load(open(tmp_path / "c" / "isosurface.json"))["levels"]
    assert [r["isovalue"] for r in rows] == [53.5, 107.5, 161.5]
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:  # argparse: one line, exit 2
        main(["isosurface", str(tmp_path / "u.npy"), "--count", "3", "--levels", "4",
              "-o", str(tmp_path / "x"), "--engine", "inline"])
    assert e.value.code == 2 and "not allowed with" in capsys.readouterr().err
    with pytest.raises(InputError, match="not both"):
        mrviz.isosurface(str(tmp_path / "u.npy"), [4.0], str(tmp_path / "x"), count=3)


def test_glass_outer_makes_the_innermost_surface_opaque(tmp_path, capsys):
    """Two concentric spheres (radius 16 at isovalue 0, radius 8 at isovalue 8),
    seen head-on: a pixel of the inner disc sees the outer front layer (glass,
    opacity a) then the inner sphere (opaque): alpha 1 and colour
    a * outer + (1 - a) * inner; a pixel of the ring between sees the outer
    sphere twice: alpha 1 - (1 - a)**2. Plain glass: 1 - (1 - a)**4 at the centre."""
    from PIL import Image

    from mrviz.api import render_isosurface
    from mrviz.kernels.colormap import lut

    g = np.arange(40) - 19.5
    z, y, x = np.meshgrid(g, g, g, indexing="ij")
    f = (16.0 - np.sqrt(x * x + y * y + z * z)).astype(np.float32)
    np.save(tmp_path / "s.npy", f)
    np.save(tmp_path / "n.npy", -f)  # values rise outwards: the lowest isovalue is inside
    lo, hi = lut("viridis")[0].astype(float), lut("viridis")[-1].astype(float)
    a = 77 / 255  # opacity 0.3 as a byte

    def image(name, vol, levels, **kw):
        render_isosurface(str(tmp_path / vol), levels, str(tmp_path / name), engine="inline",
                          size=(80, 80), slabs=3, azimuth=0, elevation=0, **kw)
        return np.asarray(Image.open(tmp_path / name).convert("RGBA")).astype(float)

    im = image("auto.png", "s.npy", [0.0, 8.0], glass_outer=True, colormap="viridis")
    ring = (im[..., 3] > 0) & (im[..., 3] < 255)
    assert (im[..., 3] == 255).sum() > 200 and ring.sum() > 200
    np.testing.assert_allclose(im[40, 40], [*(a * lo + (1 - a) * hi), 255], atol=3)
    assert abs(np.median(im[..., 3][ring]) - 255 * (1 - (1 - a) ** 2)) <= 1
    # the same from the negated field: auto picks its lowest isovalue as inner
    neg = image("neg.png", "n.npy", [-8.0, 0.0], glass_outer=True, colormap="viridis")
    np.testing.assert_allclose(neg[40, 40], [*(a * hi + (1 - a) * lo), 255], atol=3)
    # "low" on the first field: the outer sphere is the opaque one
    low = image("low.png", "s.npy", [0.0, 8.0], glass_outer="low", colormap="viridis")
    np.testing.assert_allclose(low[40, 40], [*lo, 255], atol=3)
    assert not ((low[..., 3] > 0) & (low[..., 3] < 255))[30:50, 30:50].any()
    # plain glass (all surfaces at opacity 0.3) through the command line
    assert main(["isosurface", str(tmp_path / "s.npy"), "--levels", "0.0", "8.0",
                 "--render", str(tmp_path / "glass.png"), "--size", "80x80", "--effect",
                 "glass", "--azimuth", "0", "--elevation", "0", "--engine", "inline",
                 "--no-progress"]) == 0
    im = np.asarray(Image.open(tmp_path / "glass.png").convert("RGBA")).astype(float)
    assert abs(im[40, 40, 3] - 255 * (1 - 0.7**4)) <= 1
    assert main(["isosurface", str(tmp_path / "s.npy"), "--levels", "0.0", "8.0",
                 "--render", str(tmp_path / "cli.png"), "--size", "80x80", "--glass-outer",
                 "--slabs", "3", "--azimuth", "0", "--elevation", "0", "--engine", "inline",
                 "--colormap", "viridis", "--no-progress"]) == 0
    assert open(tmp_path / "cli.png", "rb").read() == open(tmp_path / "auto.png", "rb").read()
    assert main(["isosurface", str(tmp_path / "s.npy"), "--levels", "0.0", "8.0",
                 "--glass-outer", "-o", str(tmp_path / "o"), "--engine", "inline"]) == 2
    assert "--glass-outer needs --render" in capsys.readouterr().err


def test_several_isovalues_default_to_lighter_see_through_outer_shells(tmp_path, capsys):
    """Issue 23: three concentric spheres (radii 16, 12, 8 at isovalues 0, 4, 8)
    with no options: the innermost opaque, the middle one at opacity 0.3 and the
    outermost at 2/3 of that; seen head-on, the centre pixel composites, front
    to back, outer (a2) over middle (a1) over inner: a2*c2 + (1-a2)*(a1*c1 +
    (1-a1)*c0), alpha 1; a pixel between radii 12 and 16 sees the outer shell
    twice: alpha 1 - (1-a2)**2. The levels and their triangle counts are printed."""
    from PIL import Image

    from mrviz.jobs.isosurface_render import SHELL_COLORS

    g = np.arange(40) - 19.5
    z, y, x = np.meshgrid(g, g, g, indexing="ij")
    np.save(tmp_path / "s.npy", (16.0 - np.sqrt(x * x + y * y + z * z)).astype(np.float32))
    out = tmp_path / "shells.png"
    assert main(["isosurface", str(tmp_path / "s.npy"), "--levels", "0", "4", "8", "--render",
                 str(out), "--size", "80x80", "--azimuth", "0", "--elevation", "0",
                 "--engine", "inline", "--no-progress"]) == 0
    text = capsys.readouterr().out
    for v in ("0", "4"):
        assert re.search(rf"^isovalue {v}: [1-9][0-9,]* triangles$", text, re.M), text
    assert re.search(r"^isovalue 8: [1-9][0-9,]* triangles \(innermost, opaque\)$", text, re.M)
    im = np.asarray(Image.open(out).convert("RGBA")).astype(float)
    c0, c1, c2 = (np.array(c, float) for c in SHELL_COLORS[:3])
    a1, a2 = 77 / 255, 51 / 255  # 0.3 and 0.2 as bytes
    want = a2 * c2 + (1 - a2) * (a1 * c1 + (1 - a1) * c0)
    np.testing.assert_allclose(im[40, 40], [*want, 255], atol=3)
    # the ring between radii 12 and 16 (in pixels: the sphere spans the fit's width)
    alpha = im[..., 3]
    ring = (alpha > 0) & (alpha < 130)  # the middle ring is at 1 - 0.8**2 * 0.7**2: 175
    assert ring.sum() > 100
    assert abs(np.median(alpha[ring]) - 255 * (1 - (1 - a2) ** 2)) <= 2
    rep = json.load(open(str(out) + ".report.json"))["isosurface"]
    assert [r["isovalue"] for r in rep["surfaces"]] == [0.0, 4.0, 8.0]
    assert rep["inner_opaque"] and rep["unique_sorted"][rep["inner"]] == 8.0
    lo, hi = rep["data_range"]
    assert lo == pytest.approx(float(16 - np.sqrt(3 * 19.5**2)), abs=1e-4)
    assert hi == pytest.approx(float(16 - np.sqrt(3 * 0.5**2)), abs=1e-4)
    # --effect opaque: no glass at all (every covered pixel opaque)
    assert main(["isosurface", str(tmp_path / "s.npy"), "--levels", "0", "4", "8", "--render",
                 str(tmp_path / "o.png"), "--size", "80x80", "--effect", "opaque",
                 "--engine", "inline", "--no-progress"]) == 0
    a = np.asarray(Image.open(tmp_path / "o.png").convert("RGBA"))[..., 3]
    assert set(np.unique(a)) <= {0, 255} and (a == 255).sum() > 500
    assert "(innermost)" in capsys.readouterr().out


def test_render_frames_the_surfaces_not_the_grid(tmp_path):
    """Issue 23: an isosurface render frames the box of its surfaces. Against
    scikit-image's marching cubes: its vertices lie inside the box, and the box
    is at most one grid step larger on every side (a crossed cell's corners);
    spacing, origin and a transposed axis order are honoured."""
    from skimage.measure import marching_cubes

    from mrviz.io.volume import open_volume
    from mrviz.jobs.isosurface_render import crossing_bounds

    g = np.indices((30, 34, 38)).astype(np.float64)
    # an off-centre ellipsoid (array axes 0, 1, 2) and a small blob elsewhere
    f = 1.0 - ((g[0] - 9) / 6) ** 2 - ((g[1] - 20) / 9) ** 2 - ((g[2] - 14) / 5) ** 2
    f = np.maximum(f, 0.6 - ((g[0] - 22) ** 2 + (g[1] - 8) ** 2 + (g[2] - 30) ** 2) / 4)
    np.save(tmp_path / "f.npy", f.astype(np.float32))
    vol = open_volume(str(tmp_path / "f.npy"))
    levels = np.array([0.0, 0.5])
    box = crossing_bounds(vol, levels, chunk_bytes=4 * 34 * 38 * 7)  # chunks of 7 slices
    verts = np.concatenate([marching_cubes(f, v)[0] for v in levels])  # array axes 0, 1, 2
    want = np.array([verts.min(axis=0), verts.max(axis=0)])[:, ::-1]  # world x = array axis 2
    assert (box[0] <= want[0] + 1e-9).all() and (box[1] >= want[1] - 1e-9).all()
    assert (want[0] - box[0] <= 1.0).all() and (box[1] - want[1] <= 1.0).all()
    assert crossing_bounds(vol, np.array([5.0])) is None  # above everything: no surface
    sp = open_volume(str(tmp_path / "f.npy"), spacing=(2.0, 3.0, 0.5), origin=(10, 20, 30))
    np.testing.assert_allclose(crossing_bounds(sp, levels),
                               box * [[2.0, 3.0, 0.5]] + [[10, 20, 30]])
    tr = open_volume(str(tmp_path / "f.npy"), axes="xyz")  # array axis 0 is x
    np.testing.assert_allclose(crossing_bounds(tr, levels), box[:, ::-1])


def test_render_warns_of_an_isovalue_outside_the_range(tmp_path, capsys):
    """Issue 23: ``--levels 500 --render`` on data in [0, 130] warns (as ``-o``
    does), prints the level's 0 triangles and records the range."""
    np.save(tmp_path / "u.npy", np.linspace(0, 130, 8 ** 3).reshape(8, 8, 8).astype(np.float32))
    out = tmp_path / "e.png"
    assert main(["isosurface", str(tmp_path / "u.npy"), "--levels", "500", "60", "--render",
                 str(out), "--size", "40x40", "--engine", "inline", "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "mrviz: warning:" in text and "isovalue 500 gives an empty surface (outside the " \
        "data range [0, 130])" in text
    assert "isovalue 500: 0 triangles" in text and "warning" not in text.split("isovalue 60")[1]
    rep = json.load(open(str(out) + ".report.json"))["isosurface"]
    assert rep["data_range"] == [0.0, 130.0]
    assert rep["surfaces"][0] == {"isovalue": 500.0, "triangles": 0,
                                  "warning": "outside the data range [0, 130]"}
    from mrviz.api import render_isosurface
    from mrviz.jobs.isosurface import IsosurfaceWarning

    with pytest.warns(IsosurfaceWarning, match="isovalue 500 gives an empty surface"):
        render_isosurface(str(tmp_path / "u.npy"), [500.0], str(tmp_path / "a.png"),
                          engine="inline", size=(20, 20))


def test_noisy_field_with_nans_welds_the_same_in_any_number_of_parts(tmp_path):
    # many small components, NaN holes and a slab per cell layer: every seam case at once
    rng = np.random.default_rng(11)
    f = (smooth_field((19, 13, 15), seed=5) + rng.normal(0, 0.6, (19, 13, 15))).astype(np.float32)
    f[rng.random(f.shape) < 0.02] = np.nan
    np.save(tmp_path / "f.npy", f)
    levels = [-0.4, 0.1, 0.7]
    run_iso(tmp_path / "f.npy", levels, tmp_path / "one", slabs=1, workers=1)
    run_iso(tmp_path / "f.npy", levels, tmp_path / "many", slabs=18, workers=2)
    assert files(tmp_path / "one") == files(tmp_path / "many")
    for i, lv in enumerate(levels):
        assert files(tmp_path / "many")[f"iso_{i:03d}.ply"] == reference_ply(tmp_path, f, lv,
                                                                               False)
