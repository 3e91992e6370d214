"""Hostile files for every reader and sidecar, shared by ``tests/test_fuzz.py``
(a bounded number of cases per reader) and ``tools/fuzz_readers.py`` (a longer
run that reports how many cases ran).

Seeds are small files cut from the real data (``bunny.obj``, ``t1_head_256.nii.gz``,
``reactor_tets.vtu``) and written in every format a reader takes; hypothesis
then truncates them, overwrites and inserts bytes (non-UTF-8 included), puts
huge numbers where the header has numbers, and replaces sidecar fields with
arbitrary JSON (wrong types, NaN, infinities, huge integers).

A case passes when the reader either returns (the mutation left a valid file)
or raises :class:`mrviz.errors.InputError`, within :data:`TIME_LIMIT` seconds
and :data:`ALLOC_LIMIT` bytes of traced allocations (``tracemalloc``, which
sees numpy's buffers). Anything else -- another exception, ``MemoryError``, a
hang, a huge allocation -- fails.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import re
import shutil
import signal
import tempfile
import time
import tracemalloc
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from hypothesis import strategies as st

from mrviz.errors import InputError

TIME_LIMIT = 10.0  # seconds per case
ALLOC_LIMIT = 256 << 20  # bytes of traced allocation per case


# --------------------------------------------------------------------------- seeds


@dataclass
class Reader:
    """A reader under test: its seed files and how to read one."""

    name: str
    main: str  # the file name that is read (in the seed directory)
    mutate: str  # the file name that is mutated (main or a sidecar)
    read: Callable[[str], object]
    sidecar: bool = False  # mutate as JSON


def _bunny_part(data_dir: str, n: int = 300):
    """The first ``n`` faces of the real bunny, with the vertices they use."""
    from mrviz.io.meshes import read_obj

    m = read_obj(os.path.join(data_dir, "bunny.obj"))
    f = m.faces[:n]
    used, inv = np.unique(f, return_inverse=True)
    return m.vertices[used].astype(np.float32), inv.reshape(-1, 3).astype(np.int64)


def _head_part(data_dir: str) -> np.ndarray:
    import nibabel as nib

    img = nib.load(os.path.join(data_dir, "t1_head_256.nii.gz"))
    a = np.asarray(img.dataobj[100:108, 100:108, 100:108])
    return np.ascontiguousarray(a)


def make_seeds(data_dir: str, out: str) -> None:
    """Write every seed file into ``out``."""
    import meshio
    import nibabel as nib

    from mrviz.io.meshes import write_ply
    from mrviz.io.soup import write_soup

    v, f = _bunny_part(data_dir)
    write_ply(os.path.join(out, "m.ply"), v, f)
    with open(os.path.join(out, "a.ply"), "w") as fh:
        fh.write(f"ply\nformat ascii 1.0\nelement vertex {len(v)}\nproperty float x\n"
                 f"property float y\nproperty float z\nelement face {len(f)}\n"
                 "property list uchar int vertex_indices\nend_header\n")
        fh.writelines(f"{x:.6g} {y:.6g} {z:.6g}\n" for x, y, z in v)
        fh.writelines(f"3 {a} {b} {c}\n" for a, b, c in f)
    with open(os.path.join(out, "m.obj"), "w") as fh:
        fh.write("# cut from bunny.obj\n")
        fh.writelines(f"v {x:.6g} {y:.6g} {z:.6g}\n" for x, y, z in v)
        fh.writelines(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in f)
    tris = v[f]
    rec = np.zeros(len(tris), np.dtype([("n", "<f4", (3,)), ("v", "<f4", (3, 3)),
                                        ("attr", "<u2")]))
    rec["v"] = tris
    with open(os.path.join(out, "b.stl"), "wb") as fh:
        fh.write(b"binary stl cut from bunny.obj".ljust(80, b" "))
        fh.write(np.uint32(len(tris)).tobytes())
        rec.tofile(fh)
    with open(os.path.join(out, "a.stl"), "w") as fh:
        fh.write("solid bunny\n")
        for t in tris[:60]:
            fh.write("facet normal 0 0 0\n outer loop\n")
            fh.writelines(f"  vertex {x:.6g} {y:.6g} {z:.6g}\n" for x, y, z in t)
            fh.write(" endloop\nendfacet\n")
        fh.write("endsolid bunny\n")
    write_soup(os.path.join(out, "m.soup"), tris)
    head = _head_part(data_dir)
    head.astype("<i2").tofile(os.path.join(out, "v.raw"))
    with open(os.path.join(out, "v.raw.json"), "w") as fh:
        json.dump({"shape": list(head.shape), "dtype": "<i2", "offset": 0,
                   "spacing": [1, 1, 1], "origin": [0, 0, 0], "axes": "zyx"}, fh)
    np.save(os.path.join(out, "v.npy"), head.astype(np.float32))
    img = nib.Nifti1Image(head.astype(np.int16), np.eye(4))
    nib.save(img, os.path.join(out, "v.nii"))
    nib.save(img, os.path.join(out, "v.nii.gz"))
    # a tetrahedral piece of the real reactor mesh
    mesh = meshio.read(os.path.join(data_dir, "reactor_tets.vtu"))
    tets = next(c.data for c in mesh.cells if c.type == "tetra")[:200]
    used, inv = np.unique(tets, return_inverse=True)
    name = next(iter(mesh.point_data))
    small = meshio.Mesh(mesh.points[used], [("tetra", inv.reshape(-1, 4))],
                        point_data={name: np.asarray(mesh.point_data[name])[used]})
    small.write(os.path.join(out, "t.vtu"), binary=False)
    small.write(os.path.join(out, "t.vtk"), binary=True)


def _read_mesh(path: str) -> None:
    from mrviz.io.meshes import read_mesh

    read_mesh(path)


def _read_soup(path: str) -> None:
    from mrviz.io.soup import read_soup, soup_info

    soup_info(path)
    read_soup(path)


def _read_volume(path: str) -> None:
    from mrviz.io.volume import open_volume

    vol = open_volume(path, cache=os.path.dirname(path))
    vol.read_slab(0, vol.shape[0])


def _read_tets(path: str) -> None:
    from mrviz.io.tetmesh import read_tetmesh

    read_tetmesh(path)


READERS = [
    Reader("ply-binary", "m.ply", "m.ply", _read_mesh),
    Reader("ply-ascii", "a.ply", "a.ply", _read_mesh),
    Reader("obj", "m.obj", "m.obj", _read_mesh),
    Reader("stl-binary", "b.stl", "b.stl", _read_mesh),
    Reader("stl-ascii", "a.stl", "a.stl", _read_mesh),
    Reader("soup", "m.soup", "m.soup", _read_soup),
    Reader("soup-sidecar", "m.soup", "m.soup.json", _read_soup, sidecar=True),
    Reader("raw", "v.raw", "v.raw", _read_volume),
    Reader("raw-sidecar", "v.raw", "v.raw.json", _read_volume, sidecar=True),
    Reader("npy", "v.npy", "v.npy", _read_volume),
    Reader("nifti", "v.nii", "v.nii", _read_volume),
    Reader("nifti-gz", "v.nii.gz", "v.nii.gz", _read_volume),
    Reader("vtu", "t.vtu", "t.vtu", _read_tets),
    Reader("vtk", "t.vtk", "t.vtk", _read_tets),
]

# --------------------------------------------------------------------------- mutations

_HUGE = st.sampled_from([2**31, 2**32, 2**32 + 1, 2**40, 10**12, 2**63, 10**20, 2**64 + 5])

_json_leaf = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**70), 2**70), _HUGE,
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12),
)
json_values = st.recursive(
    _json_leaf,
    lambda kids: st.one_of(st.lists(kids, max_size=4),
                           st.dictionaries(st.text(max_size=6), kids, max_size=3)),
    max_leaves=8,
)


@st.composite
def byte_edits(draw, data: bytes) -> bytes:
    """One to three edits of ``data``: truncate, overwrite, insert (non-UTF-8
    bytes among them), or a huge number in place of one of the header's numbers."""
    out = bytearray(data)
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["truncate", "overwrite", "insert", "huge", "non-utf8"]))
        n = len(out)
        if op == "truncate":
            del out[draw(st.integers(0, n)):]
        elif op == "overwrite" and n:
            at = draw(st.integers(0, n - 1))
            chunk = draw(st.binary(min_size=1, max_size=16))
            out[at:at + len(chunk)] = chunk
        elif op == "insert":
            at = draw(st.integers(0, n))
            out[at:at] = draw(st.binary(max_size=32))
        elif op == "non-utf8":
            at = draw(st.integers(0, n))
            out[at:at] = draw(st.sampled_from([b"\xff\xfe", b"\x80\x81\x82", b"\xc3\x28",
                                               b"\xed\xa0\x80", b"\x00"]))
        else:
            nums = list(re.finditer(rb"\d+", bytes(out[:600])))
            if nums:
                m = draw(st.sampled_from(nums))
                big = str(draw(_HUGE)).encode()
                out[m.start():m.end()] = big
    return bytes(out)


@st.composite
def json_edits(draw, meta: dict) -> bytes:
    """A sidecar with fields replaced by arbitrary JSON, removed, or added; or
    not JSON at all."""
    how = draw(st.sampled_from(["field", "field", "field", "drop", "whole", "bytes"]))
    m = dict(meta)
    if how == "field":
        for key in draw(st.lists(st.sampled_from(sorted(m)), min_size=1, max_size=3)):
            m[key] = draw(json_values)
    elif how == "drop":
        m.pop(draw(st.sampled_from(sorted(m))))
    elif how == "whole":
        return json.dumps(draw(json_values)).encode()
    else:
        return draw(byte_edits(json.dumps(m).encode()))
    return json.dumps(m).encode()  # NaN and Infinity as Python's json writes them


def mutation(reader: Reader, seed_dir: str):
    """The strategy of mutated contents for ``reader``'s mutated file."""
    with open(os.path.join(seed_dir, reader.mutate), "rb") as f:
        data = f.read()
    if reader.sidecar:
        return json_edits(json.loads(data))
    return byte_edits(data)


# --------------------------------------------------------------------------- one case


class CaseFailed(AssertionError):
    pass


class _Timeout(BaseException):
    """Not an Exception: no reader's ``except`` can turn a hang into a pass."""


def _alarm(signum, frame):
    raise _Timeout(f"a reader took more than {TIME_LIMIT} s")


def run_case(reader: Reader, seed_dir: str, content: bytes) -> str:
    """Write the mutated file beside copies of the other seed files, read it;
    returns ``"read"`` or ``"InputError"``; raises :class:`CaseFailed` otherwise."""
    work = tempfile.mkdtemp(prefix="mrviz-fuzz-")
    try:
        for name in os.listdir(seed_dir):
            if name.startswith(os.path.splitext(reader.main)[0] + "."):
                shutil.copy(os.path.join(seed_dir, name), work)
        with open(os.path.join(work, reader.mutate), "wb") as f:
            f.write(content)
        path = os.path.join(work, reader.main)
        quiet = contextlib.ExitStack()  # readers' notes and nibabel's log lines
        quiet.enter_context(contextlib.redirect_stderr(io.StringIO()))
        quiet.enter_context(contextlib.redirect_stdout(io.StringIO()))
        logging.disable(logging.CRITICAL)
        old = signal.signal(signal.SIGALRM, _alarm)
        signal.setitimer(signal.ITIMER_REAL, TIME_LIMIT)
        tracemalloc.start()
        t0 = time.perf_counter()
        try:
            reader.read(path)
            outcome = "read"
        except InputError as e:
            msg = str(e)
            if "\n" in msg or not msg:
                raise CaseFailed(f"{reader.name}: InputError is not one line: {msg!r}") from e
            outcome = "InputError"
        except (Exception, _Timeout) as e:  # noqa: BLE001 - the defect this hunts
            raise CaseFailed(f"{reader.name}: {type(e).__name__}: {e}") from e
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, old)
            _, peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
            logging.disable(logging.NOTSET)
            quiet.close()
        if peak > ALLOC_LIMIT:
            raise CaseFailed(f"{reader.name}: allocated {peak >> 20} MiB (limit "
                             f"{ALLOC_LIMIT >> 20} MiB)")
        assert time.perf_counter() - t0 <= TIME_LIMIT + 1
        return outcome
    finally:
        shutil.rmtree(work, ignore_errors=True)
