"""Hostile files for every reader (issue 12): the regression cases found by
hand, then hypothesis fuzzing, a bounded number of cases per reader (the
longer run is ``tools/fuzz_readers.py``). See :mod:`fuzz_cases` for the seeds,
the mutations and what counts as a pass."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

from mrviz.errors import InputError

import fuzz_cases as F

CI_EXAMPLES = 25  # per reader; the suite must stay lean


@pytest.fixture(scope="module")
def seeds(tmp_path_factory, data_dir) -> str:
    out = str(tmp_path_factory.mktemp("seeds"))
    F.make_seeds(data_dir, out)
    return out


@pytest.mark.parametrize("reader", F.READERS, ids=lambda r: r.name)
def test_seed_files_are_read(seeds, reader):
    """The unmutated seeds are valid (else every case would be an easy refusal)."""
    assert F.run_case(reader, seeds, open(os.path.join(seeds, reader.mutate), "rb").read()) \
        == "read"


@pytest.mark.parametrize("reader", F.READERS, ids=lambda r: r.name)
def test_fuzzed_files_end_in_input_error_or_a_valid_read(seeds, reader):
    @settings(max_examples=CI_EXAMPLES, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(content=F.mutation(reader, seeds))
    def case(content):
        F.run_case(reader, seeds, content)

    case()


# --------------------------------------------------------------------------- the cases


def _ply(path, n_vertices) -> str:
    with open(path, "wb") as f:
        f.write(f"ply\nformat binary_little_endian 1.0\nelement vertex {n_vertices}\n"
                "property float x\nproperty float y\nproperty float z\n"
                "end_header\n".encode())
        f.write(np.zeros(9, "<f4").tobytes())
    return str(path)


def test_ply_claiming_10_12_vertices_is_refused_before_allocating(tmp_path):
    from mrviz.io.meshes import read_mesh

    with pytest.raises(InputError, match=r"claims 1,000,000,000,000 vertex records"):
        read_mesh(_ply(tmp_path / "big.ply", 10**12))
    with pytest.raises(InputError, match="bad PLY header"):
        read_mesh(_ply(tmp_path / "neg.ply", -5))


@pytest.mark.parametrize("field, value, needle", [
    ("count", "abc", "'count' must be"), ("count", None, "'count' must be"),
    ("bounds", "xyz", "'bounds' must be"), ("bounds", [[0, 0], [1, 1]], "'bounds' must be"),
    ("bounds", [[0, 0, 0], [1, 1, float("nan")]], "'bounds' must be finite"),
    ("scalar_range", 5, "'scalar_range' must be"), ("scalar", "yes", "'scalar' must be"),
])
def test_soup_sidecar_fields_are_type_checked(tmp_path, field, value, needle):
    from mrviz.io.soup import soup_info, write_soup

    p = str(tmp_path / "s.soup")
    write_soup(p, np.zeros((2, 3, 3), np.float32))
    meta = json.load(open(p + ".json"))
    meta[field] = value
    json.dump(meta, open(p + ".json", "w"))
    with pytest.raises(InputError, match=needle):
        soup_info(p)


@pytest.mark.parametrize("meta, needle", [
    ({"shape": [2, 2, 2], "dtype": "<f4", "offset": "x"}, "offset must be a non-negative"),
    ({"shape": [2, 2, 2], "dtype": "<f4", "offset": -8}, "offset must be a non-negative"),
    ({"shape": [2**32, 2**32, 1], "dtype": "<f4"}, "needs 73786976294838206464 bytes"),
    ({"shape": ["a", 2, 2], "dtype": "<f4"}, "shape must be three integers"),
    ({"shape": [2, 2, 2], "dtype": None}, "dtype must be a name"),
])
def test_raw_sidecar_types_and_sizes(tmp_path, meta, needle):
    from mrviz.io.volume import open_volume

    p = tmp_path / "v.raw"
    p.write_bytes(b"" if meta["shape"][0] == 2**32 else np.zeros(8, "<f4").tobytes())
    (tmp_path / "v.raw.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match=needle):
        open_volume(str(p))


def test_what_the_fuzzing_found(tmp_path):
    """Defects the long fuzz run found, kept as plain cases: a .npy header
    garbled into a literal numpy cannot tokenize, a .npy version whose header
    length makes numpy read gigabytes, a VTK file declaring 10^12 points
    (meshio allocated terabytes of address space), a raw sidecar shape that is
    a number."""
    from mrviz.io.tetmesh import read_tetmesh
    from mrviz.io.volume import open_volume

    p = tmp_path / "a.npy"
    np.save(p, np.zeros((2, 2, 2), np.float32))
    good = p.read_bytes()
    p.write_bytes(good.replace(b"(2, 2, 2)", b"(2, 2, 2"))
    with pytest.raises(InputError, match="not a readable .npy"):
        open_volume(str(p))
    p.write_bytes(good[:6] + b"\x80\x81" + b"\xff\xff\xff\x7f" + good[10:])
    with pytest.raises(InputError, match="not a readable .npy"):
        open_volume(str(p))
    v = tmp_path / "t.vtk"
    v.write_bytes(b"# vtk DataFile Version 5.1\nx\nBINARY\nDATASET UNSTRUCTURED_GRID\n"
                  b"POINTS 1000000000000 float\n" + b"\0" * 64)
    with pytest.raises(InputError, match="declares 1,000,000,000,000 items"):
        read_tetmesh(str(v))
    r = tmp_path / "v.raw"
    r.write_bytes(b"\0" * 8)
    (tmp_path / "v.raw.json").write_text('{"shape": 34208988420, "dtype": "<i2"}')
    with pytest.raises(InputError, match="shape must be three integers"):
        open_volume(str(r))
