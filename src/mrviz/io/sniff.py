"""What a file is, from its content: magic bytes, headers, structure.

Every input is recognised by what it holds; its name only confirms it. A
file whose extension names another format than its content, or whose content
no reader takes, is refused with one line that says what it looks like and
which command takes it (:func:`expect`). A triangle soup has no header, so a
file is a soup only when its name ends in ``.soup`` or its sidecar says so;
a raw volume only through its sidecar.

:func:`identify` reads at most the first :data:`HEAD_BYTES` of a file (and a
sidecar beside it), never the whole file.
"""

from __future__ import annotations

import gzip
import json
import os
import struct
import zlib
from dataclasses import dataclass

from mrviz.errors import InputError

#: Bytes read from the start of a file to recognise it.
HEAD_BYTES = 1 << 16

#: Formats mrviz reads, by kind: what a command may ask for.
KINDS = {
    "mesh": ("ply", "obj", "stl"),
    "soup": ("soup",),
    "tetmesh": ("vtu", "vtk", "msh"),
    "tets": ("tets",),
    "volume": ("nifti", "npy", "raw"),
    "image": ("png", "dzi"),
}

#: The extensions that name each format (the first is the one to suggest).
EXTENSIONS = {
    "ply": (".ply",), "obj": (".obj",), "stl": (".stl",), "soup": (".soup",),
    "vtu": (".vtu",), "vtk": (".vtk",), "msh": (".msh",), "tets": (".tets",),
    "nifti": (".nii", ".nii.gz"), "npy": (".npy",), "png": (".png",), "dzi": (".dzi",),
}

#: The commands that take each kind, for the messages.
COMMANDS = {
    "mesh": "mrviz render, simplify or convert",
    "soup": "mrviz render, simplify or convert",
    "tetmesh": "mrviz volume-render, or mrviz convert -o MESH.tets",
    "tets": "mrviz volume-render",
    "volume": "mrviz isosurface or volume-render",
    "image": "mrviz view",
}

READS = ("mrviz reads surface meshes (.ply, .obj, .stl, .soup), volume meshes (.vtu, .vtk, "
         ".msh, .tets) and volumes (.nii, .nii.gz, .npy, raw data with a .json sidecar)")


@dataclass(frozen=True)
class FileFormat:
    """What a file holds.

    Attributes
    ----------
    format : str
        One of the formats of :data:`KINDS`, or ``""`` when mrviz reads no such
        file.
    what : str
        A few words for a person: ``"a binary little-endian PLY mesh"``.
    problem : str
        Why the content cannot be read although its format is known
        (``"truncated: ..."``), or ``""``.
    """

    format: str
    what: str
    problem: str = ""

    @property
    def kind(self) -> str:
        return next((k for k, fs in KINDS.items() if self.format in fs), "")


def _ext_format(path: str) -> str:
    low = path.rstrip("/" + os.sep).lower()
    for fmt, exts in EXTENSIONS.items():
        if low.endswith(exts):
            return fmt
    return ""


def _read_head(path: str, n: int = HEAD_BYTES) -> bytes:
    with open(path, "rb") as f:
        return f.read(n)


def _is_text(head: bytes) -> bool:
    if not head or b"\0" in head:
        return False
    printable = sum(32 <= b < 127 or b in (9, 10, 13) for b in head[:4096])
    return printable >= 0.97 * min(len(head), 4096)


def _lines(head: bytes, n: int = 40) -> list[str]:
    """The first ``n`` non-blank, non-comment lines of a text head (the last,
    maybe cut off by the head's end, dropped)."""
    text = head.decode("latin-1")
    parts = text.splitlines()
    if len(head) >= HEAD_BYTES and parts:
        parts = parts[:-1]
    out = []
    for line in parts:
        s = line.strip()
        if s and not s.startswith("#"):
            out.append(s)
            if len(out) >= n:
                break
    return out


_OBJ_WORDS = {"v", "vt", "vn", "vp", "f", "l", "p", "o", "g", "s", "mtllib", "usemtl", "cstype",
              "deg", "curv", "surf", "parm", "end", "bmat", "step", "mg", "lod", "shadow_obj",
              "trace_obj", "ctech", "stech", "maplib", "usemap", "bevel", "c_interp", "d_interp"}


def _looks_obj(head: bytes) -> bool:
    lines = _lines(head)
    if not lines:
        return False
    words = [ln.split()[0] for ln in lines]
    return all(w in _OBJ_WORDS for w in words) and any(w in ("v", "f") for w in words)


def _sidecar(path: str) -> dict | None:
    side = path + ".json"
    if not os.path.isfile(side):
        return None
    try:
        with open(side) as f:
            meta = json.load(f)
    except (OSError, ValueError):
        return {"_unreadable": True}
    return meta if isinstance(meta, dict) else {"_unreadable": True}


def _nifti_header(head: bytes) -> str:
    """``"1"`` or ``"2"`` for a NIfTI-1/-2 header at the start of ``head``, else ``""``."""
    if len(head) >= 348:
        for e in "<>":
            if struct.unpack(e + "i", head[:4])[0] == 348 and head[344:347] in (b"n+1", b"ni1"):
                return "1"
    if len(head) >= 12:
        for e in "<>":
            if struct.unpack(e + "i", head[:4])[0] == 540 and head[4:7] in (b"n+2", b"ni2"):
                return "2"
    return ""


def _gunzip_head(path: str, n: int = 4096) -> bytes:
    try:
        with gzip.open(path, "rb") as f:
            return f.read(n)
    except (OSError, EOFError, zlib.error):
        return b""


def _vtk_legacy(head: bytes) -> FileFormat:
    lines = head.decode("latin-1").splitlines()[:6]
    dataset = next((ln.split()[1].upper() for ln in lines[3:5]
                    if ln.upper().startswith("DATASET") and len(ln.split()) > 1), "")
    if dataset == "UNSTRUCTURED_GRID":
        return FileFormat("vtk", "a legacy VTK unstructured grid (volume mesh)")
    if dataset == "POLYDATA":
        return FileFormat("", "a legacy VTK polydata surface (convert it to PLY, e.g. with "
                              "meshio or ParaView)")
    if dataset in ("STRUCTURED_POINTS", "RECTILINEAR_GRID", "STRUCTURED_GRID"):
        return FileFormat("", f"a legacy VTK {dataset.lower().replace('_', ' ')} (save it as "
                              ".nii or .npy for mrviz)")
    return FileFormat("", "a legacy VTK file of an unknown dataset type")


def _vtk_xml(text: str) -> FileFormat:
    for vtype, fmt, what in (
            ("UnstructuredGrid", "vtu", "a VTK XML unstructured grid (volume mesh)"),
            ("PolyData", "", "a VTK XML polydata surface (.vtp: convert it to PLY, e.g. with "
                             "meshio or ParaView)"),
            ("ImageData", "", "a VTK XML image volume (.vti: save it as .nii or .npy)"),
            ("StructuredGrid", "", "a VTK XML structured grid (.vts)"),
            ("RectilinearGrid", "", "a VTK XML rectilinear grid (.vtr)"),
            ("PUnstructuredGrid", "", "a parallel VTK index (.pvtu: open its pieces)")):
        if f'type="{vtype}"' in text or f"type='{vtype}'" in text:
            return FileFormat(fmt, what)
    return FileFormat("", "a VTK XML file of an unknown dataset type")


def _stl(path: str, head: bytes, size: int) -> FileFormat | None:
    if size >= 84:
        n = struct.unpack("<I", head[80:84])[0]
        if size == 84 + 50 * n:
            return FileFormat("stl", f"a binary STL mesh ({n:,} triangles)")
    if head.lstrip()[:5].lower() == b"solid" and _is_text(head):
        low = head.lower()
        if b"facet" in low or b"endsolid" in low or size < 256:
            return FileFormat("stl", "an ASCII STL mesh")
    if size >= 84 and _ext_format(path) == "stl" and not _is_text(head):
        n = struct.unpack("<I", head[80:84])[0]
        if 84 + 50 * n > size:
            return FileFormat("stl", "a binary STL mesh",
                              f"its header says {n:,} triangles ({84 + 50 * n:,} bytes) but the "
                              f"file has {size:,} bytes (truncated?)")
    return None


def _by_content(path: str, head: bytes, size: int) -> FileFormat:
    """What ``head`` (the start of a file of ``size`` bytes) looks like."""
    if head.startswith(b"ply\n") or head.startswith(b"ply\r\n"):
        fmt = next((ln.split()[1] for ln in head[:512].decode("latin-1").splitlines()
                    if ln.startswith("format ") and len(ln.split()) > 1), "")
        how = {"ascii": "an ASCII", "binary_little_endian": "a binary little-endian",
               "binary_big_endian": "a binary big-endian"}.get(fmt, "a")
        return FileFormat("ply", f"{how} PLY mesh")
    if head.startswith(b"\x93NUMPY"):
        return FileFormat("npy", "a NumPy array (.npy)")
    nii = _nifti_header(head)
    if nii:
        return FileFormat("nifti", f"a NIfTI-{nii} volume")
    if head.startswith(b"\x1f\x8b"):
        inner = _gunzip_head(path)
        if _nifti_header(inner):
            return FileFormat("nifti", f"a gzip-compressed NIfTI-{_nifti_header(inner)} volume")
        if inner:
            what = _by_content(path, inner, 1 << 62)
            if what.format or what.what != "binary data of no known format":
                return FileFormat("", f"gzip-compressed: {what.what} (decompress it first)")
        return FileFormat("", "gzip-compressed data (decompress it first)")
    if head.startswith(b"\x89PNG\r\n\x1a\n"):
        return FileFormat("png", "a PNG image")
    if head.startswith(b"\xff\xd8\xff"):
        return FileFormat("", "a JPEG image")
    if head.startswith(b"\x89HDF\r\n\x1a\n"):
        return FileFormat("", "an HDF5 file (an Exodus II, netCDF-4 or XDMF mesh? convert it to "
                              ".vtu, e.g. with meshio or ParaView)")
    if head[:3] == b"CDF" and head[3:4] in (b"\x01", b"\x02", b"\x05"):
        return FileFormat("", "a netCDF file (an Exodus II mesh? convert it to .vtu, e.g. with "
                              "meshio or ParaView)")
    if head.startswith(b"PK\x03\x04"):
        return FileFormat("", "a ZIP archive (unpack it first)")
    if head.startswith(b"%PDF"):
        return FileFormat("", "a PDF document")
    if len(head) >= 132 and head[128:132] == b"DICM":
        return FileFormat("", "a DICOM image (convert the series to NIfTI, e.g. with dcm2niix)")
    if head.startswith(b"NRRD000"):
        return FileFormat("", "a NRRD volume (save it as .nii or .npy, or write a .json sidecar "
                              "for its raw data)")
    if head.startswith(b"glTF"):
        return FileFormat("", "a binary glTF model (export it as PLY or OBJ)")
    if head.startswith(b"# vtk DataFile Version"):
        return _vtk_legacy(head)
    stl = _stl(path, head, size)
    if stl is not None:
        return stl
    if not _is_text(head):
        return FileFormat("", "binary data of no known format" if size else "an empty file")
    text = head.decode("latin-1")
    start = text.lstrip()[:1]
    if "<VTKFile" in text[:4096]:
        return _vtk_xml(text)
    if "deepzoom" in text[:4096] and "<Image" in text[:4096]:
        return FileFormat("dzi", "a Deep Zoom image (.dzi)")
    if text.lstrip().startswith("$MeshFormat"):
        return FileFormat("msh", "a Gmsh mesh")
    if start in ("{", "["):
        return FileFormat("", "a JSON file" + _json_guess(text))
    if "ObjectType" in text[:2048] and "ElementDataFile" in text:
        return FileFormat("", "a MetaImage header (.mhd: write a .json sidecar for its raw "
                              "data, see the README)")
    if text.lstrip().upper().startswith("OFF"):
        return FileFormat("", "an OFF mesh (convert it to PLY or OBJ)")
    if _looks_obj(head):
        return FileFormat("obj", "a Wavefront OBJ mesh")
    return FileFormat("", "a text file of no known format")


def _json_guess(text: str) -> str:
    if '"points"' in text:
        return " (a transfer function? give it to volume-render --tf)"
    if '"shape"' in text and '"dtype"' in text:
        return " (a raw volume's sidecar: give the raw file it describes)"
    if "mrviz-triangle-soup" in text:
        return " (a triangle soup's sidecar: give the soup it describes)"
    if '"wall"' in text or '"counters"' in text:
        return " (a job report)"
    return ""


def identify(path: str) -> FileFormat:
    """What the file (or ``.tets`` directory) at ``path`` holds, from its content.

    Raises
    ------
    InputError
        Missing or unreadable path.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise InputError(f"{path}: no such file")
    if os.path.isdir(path):
        if _ext_format(path) == "tets" or "mrviz-tets" in _text_of(
                os.path.join(path, "header.json"), 256):
            return FileFormat("tets", "a .tets volume mesh")
        if os.path.isfile(os.path.join(path, "isosurface.json")):
            return FileFormat("", "an isosurface output folder (its iso_NNN.ply files are "
                                  "meshes)")
        return FileFormat("", "a directory")
    try:
        head = _read_head(path)
        size = os.path.getsize(path)
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror})") from None
    meta = _sidecar(path)
    if meta is not None and meta.get("format") == "mrviz-triangle-soup":
        return FileFormat("soup", "a triangle soup (with its sidecar)")
    if meta is not None and "shape" in meta and "dtype" in meta:
        return FileFormat("raw", "raw volume data (with its sidecar)")
    found = _by_content(path, head, size)
    if not found.format and _ext_format(path) == "soup":
        # a soup has no header: its name (or sidecar) is all that says so; content that
        # is something else (text, a known format) is not a soup
        if found.what == "binary data of no known format":
            return FileFormat("soup", "a triangle soup")
    return found


def _text_of(path: str, n: int) -> str:
    try:
        with open(path, "rb") as f:
            return f.read(n).decode("latin-1")
    except OSError:
        return ""


#: What to call each format in a message.
TITLES = {"ply": "PLY", "obj": "OBJ", "stl": "STL", "soup": "triangle soup", "vtu": "VTU",
          "vtk": "legacy VTK", "msh": "Gmsh", "tets": ".tets", "nifti": "NIfTI", "npy": ".npy",
          "png": "PNG", "dzi": "Deep Zoom", "raw": "raw volume"}


def _names(fmt: str) -> str:
    exts = EXTENSIONS.get(fmt, ())
    return " or ".join(exts)


def expect(path: str, kinds: tuple[str, ...], command: str) -> FileFormat:
    """The format of ``path`` if it is one of ``kinds`` and its name agrees;
    else :class:`InputError` with one line: what the file looks like, and
    which command takes it (or how to name it).

    Parameters
    ----------
    kinds : tuple of str
        Kinds of :data:`KINDS` the caller reads.
    command : str
        The caller, for messages (``"render"``).
    """
    path = os.fspath(path)
    found = identify(path)
    named = _ext_format(path)
    if found.problem:
        raise InputError(f"{path}: {found.what}, but {found.problem}")
    if not found.format:
        if named:
            raise InputError(f"{path}: not a {TITLES[named]} file: it looks like {found.what}")
        raise InputError(f"{path}: it looks like {found.what}; {READS}")
    if found.kind not in kinds:
        takes = COMMANDS.get(found.kind, "")
        raise InputError(f"{path}: {found.what}: {command} does not read it"
                         + (f"; use {takes}" if takes else ""))
    if found.format in ("raw", "soup"):
        return found
    if named != found.format:
        if named:
            raise InputError(f"{path}: {found.what}, but its name says {TITLES[named]} "
                             f"(rename it to end in {_names(found.format)})")
        raise InputError(f"{path}: {found.what}; rename it to end in {_names(found.format)} "
                         "(mrviz reads a file whose name and content agree)")
    return found
