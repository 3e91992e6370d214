"""Scalar volumes: raw + JSON sidecar, ``.npy``, NIfTI (``.nii``, ``.nii.gz``).

A :class:`Volume` describes where the voxels are, never holds them: a file, a
byte offset and a C-order array shape ``(n0, n1, n2)`` (axis 0 slowest), so a
task can read whole slices ``[z0, z1)`` of axis 0 with one ranged read
(:meth:`Volume.read_slab`) without touching the rest of the file. It is small
and picklable, for shipping to worker processes and Spark executors.

Conventions
-----------
* Array axes ``0, 1, 2`` are named by ``axes`` (default ``"zyx"``: axis 0 is
  world ``z``, axis 2 — the fastest — is world ``x``). ``spacing`` and
  ``origin`` are given per *world* axis, in ``(x, y, z)`` order; the world
  position of voxel index ``i`` along world axis ``w`` is
  ``origin[w] + spacing[w] * i``.
* Supported voxel types: uint8, int16, uint16, float32, float64, either byte
  order (slabs come back in native order).

Formats
-------
raw + sidecar
    ``data.raw`` and ``data.raw.json``::

        {"shape": [n0, n1, n2],        # C order, slowest first (required)
         "dtype": "uint16",            # or "<u2", ">i2", "float32", ... (required)
         "spacing": [sx, sy, sz],      # default [1, 1, 1]
         "origin": [ox, oy, oz],       # default [0, 0, 0]
         "axes": "zyx",                # world name of array axes 0, 1, 2
         "offset": 0}                  # header bytes to skip

    The file size must be exactly ``offset + prod(shape) * itemsize``.
``.npy``
    Read through its header (memory-mapped ranges, never ``np.load``); a
    Fortran-order array ``a[z, y, x]`` is addressed as the C array ``a.T``
    with axes ``"xyz"``.
NIfTI
    Header through nibabel. Voxels are stored with ``i`` fastest, so the C
    array is ``(nk, nj, ni)`` with axes ``"zyx"`` (``x = i``), spacing from
    ``pixdim``, origin 0 (the affine's rotation is not applied: positions are
    in scaled voxel coordinates), ``scl_slope``/``scl_inter`` applied on read.
    A gzip stream cannot be split, so a ``.nii.gz`` is decompressed **once**
    into a raw copy in the cache directory (``$MRVIZ_CACHE``, default
    ``~/.cache/mrviz/volumes``), reused while the source is unchanged; the
    tool says so on stderr when it does this.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import math
import os
import sys
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from mrviz.errors import InputError
from mrviz.io.atomic import atomic_path

SUPPORTED_DTYPES = ("uint8", "int16", "uint16", "float32", "float64")
_AXES = "xyz"


def check_dtype(dtype: Any, where: str) -> np.dtype:
    """The dtype, or :class:`InputError` naming ``where`` if it is not supported."""
    if not isinstance(dtype, (str, np.dtype, type)):
        raise InputError(f"{where}: dtype must be a name such as '<f4', got {dtype!r}")
    try:
        dt = np.dtype(dtype)
    except (TypeError, ValueError, SyntaxError):
        raise InputError(f"{where}: unknown dtype {dtype!r}") from None
    if dt.fields is not None or dt.newbyteorder("=").name not in SUPPORTED_DTYPES:
        raise InputError(
            f"{where}: unsupported voxel dtype {dt} (supported: {', '.join(SUPPORTED_DTYPES)})"
        )
    return dt


def _triple(value: Any, default: float, what: str, where: str) -> tuple[float, float, float]:
    if value is None:
        return (default, default, default)
    try:
        t = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise InputError(f"{where}: {what} must be three numbers, got {value!r}") from None
    if len(t) != 3 or not all(np.isfinite(t)):
        raise InputError(f"{where}: {what} must be three finite numbers, got {value!r}")
    return t  # type: ignore[return-value]


@dataclass(frozen=True)
class Volume:
    """Where a volume's voxels are, and how to place them in the world.

    Attributes
    ----------
    path : str
        File holding the voxels (for a ``.nii.gz``, the decompressed cache copy).
    offset : int
        Byte offset of the first voxel.
    shape : (int, int, int)
        C-order shape ``(n0, n1, n2)``; slabs are ranges of axis 0.
    dtype : str
        Voxel dtype with byte order (e.g. ``"<u2"``).
    spacing, origin : (float, float, float)
        Per world axis, ``(x, y, z)`` order.
    axes : str
        World names of array axes 0, 1, 2 (a permutation of ``"xyz"``).
    scale : (float, float) or None
        ``(slope, intercept)`` applied on read (NIfTI ``scl_*``); slabs are
        then float32 (float64 for float64 voxels).
    source : str
        The file the user named (for messages).
    """

    path: str
    offset: int
    shape: tuple[int, int, int]
    dtype: str
    spacing: tuple[float, float, float] = (1.0, 1.0, 1.0)
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    axes: str = "zyx"
    scale: tuple[float, float] | None = None
    source: str = ""

    @property
    def name(self) -> str:
        return self.source or self.path

    @property
    def itemsize(self) -> int:
        return np.dtype(self.dtype).itemsize

    @property
    def slice_bytes(self) -> int:
        """Bytes of one slice of axis 0 in the file."""
        return int(self.shape[1] * self.shape[2] * self.itemsize)

    @property
    def nbytes(self) -> int:
        return int(self.shape[0] * self.slice_bytes)

    @property
    def value_dtype(self) -> np.dtype:
        """Dtype of the arrays :meth:`read_slab` returns."""
        native = np.dtype(self.dtype).newbyteorder("=")
        if self.scale is None:
            return native
        return np.dtype(np.float64) if native == np.float64 else np.dtype(np.float32)

    def array_spacing(self) -> tuple[float, float, float]:
        """Spacing along array axes ``(2, 1, 0)``: the kernels' ``(x, y, z)``."""
        return tuple(self.spacing[_AXES.index(self.axes[a])] for a in (2, 1, 0))  # type: ignore

    def array_origin(self) -> tuple[float, float, float]:
        """Origin along array axes ``(2, 1, 0)``."""
        return tuple(self.origin[_AXES.index(self.axes[a])] for a in (2, 1, 0))  # type: ignore

    def world_permutation(self) -> tuple[list[int], bool]:
        """How kernel coordinates (array axes 2, 1, 0) map to world ``x, y, z``.

        Returns
        -------
        perm : list of int
            ``world[:, w] = kernel[:, perm[w]]``.
        odd : bool
            The permutation reverses handedness (flip triangle winding).
        """
        kernel_names = [self.axes[2], self.axes[1], self.axes[0]]
        perm = [kernel_names.index(w) for w in _AXES]
        inversions = sum(1 for i in range(3) for j in range(i + 1, 3) if perm[i] > perm[j])
        return perm, bool(inversions % 2)

    def read_slab(self, z0: int, z1: int) -> np.ndarray:
        """Slices ``z0 .. z1-1`` of axis 0, with one ranged read.

        Returns
        -------
        numpy.ndarray, shape (z1 - z0, n1, n2), :attr:`value_dtype`
        """
        z0, z1 = max(0, int(z0)), min(self.shape[0], int(z1))
        count = max(0, z1 - z0) * self.shape[1] * self.shape[2]
        dt = np.dtype(self.dtype)
        with open(self.path, "rb") as f:
            f.seek(self.offset + z0 * self.slice_bytes)
            data = np.fromfile(f, dtype=dt, count=count)
        if len(data) != count:
            raise InputError(f"{self.name}: file is shorter than its header says (truncated?)")
        if not dt.isnative:
            data = data.astype(dt.newbyteorder("="))
        if self.scale is not None:
            slope, inter = self.scale
            data = data.astype(self.value_dtype) * self.value_dtype.type(slope)
            data += self.value_dtype.type(inter)
        return data.reshape(z1 - z0, self.shape[1], self.shape[2])

    def view_slab(self, z0: int, z1: int) -> np.ndarray:
        """Slices ``z0 .. z1-1`` as :meth:`read_slab`, read-only; memory-mapped
        (no copy: the kernel reads the page cache) when the voxels are stored
        native and unscaled, else read.

        Returns
        -------
        numpy.ndarray, shape (z1 - z0, n1, n2), :attr:`value_dtype`
        """
        dt = np.dtype(self.dtype)
        if self.scale is not None or not dt.isnative:
            return self.read_slab(z0, z1)
        z0, z1 = max(0, int(z0)), min(self.shape[0], int(z1))
        if z1 <= z0:
            return np.empty((0, self.shape[1], self.shape[2]), dt)
        try:
            return np.memmap(self.path, dtype=dt, mode="r",
                             offset=self.offset + z0 * self.slice_bytes,
                             shape=(z1 - z0, self.shape[1], self.shape[2])).view(np.ndarray)
        except ValueError:  # the file shrank since it was opened
            raise InputError(f"{self.name}: file is shorter than its header says (truncated?)") \
                from None

    def memmap(self) -> np.ndarray:
        """A read-only memory map of the raw voxels, shape :attr:`shape` (no scaling)."""
        return np.memmap(self.path, dtype=np.dtype(self.dtype), mode="r", offset=self.offset,
                         shape=self.shape)

    def data_range(self, chunk_bytes: int = 64 << 20) -> tuple[float, float] | None:
        """Minimum and maximum of the finite values (one chunked pass), or None."""
        step = max(1, chunk_bytes // max(1, self.slice_bytes))
        lo, hi = np.inf, -np.inf
        for z in range(0, self.shape[0], step):
            s = self.read_slab(z, z + step)
            if s.dtype.kind == "f":
                s = s[np.isfinite(s)]
            if s.size:
                lo, hi = min(lo, float(s.min())), max(hi, float(s.max()))
        return (lo, hi) if lo <= hi else None


# --------------------------------------------------------------------------- opening


def _check_size(path: str, offset: int, shape, dtype: np.dtype, what: str) -> None:
    # Python integers: a shape such as 2**32 x 2**32 x 1 must not wrap around
    need = int(offset) + math.prod(int(n) for n in shape) * dtype.itemsize
    size = os.path.getsize(path)
    if size != need:
        raise InputError(
            f"{path}: {what} shape {list(shape)} of {dtype.name} needs {need} bytes "
            f"but the file has {size}"
        )


def _shape3(shape: Any, where: str) -> tuple[int, int, int]:
    if not isinstance(shape, (list, tuple)) or not all(_is_int(v) for v in shape):
        raise InputError(f"{where}: shape must be three integers, got {shape!r}")
    s = tuple(int(v) for v in shape)
    if len(s) != 3 or min(s) < 1:
        raise InputError(f"{where}: shape must be three positive integers, got {list(s)}")
    return s  # type: ignore[return-value]


def _is_int(v: Any) -> bool:
    """An integer (also a float with an integral value, as JSON may give), not a bool."""
    if isinstance(v, bool):
        return False
    if isinstance(v, (int, np.integer)):
        return True
    return isinstance(v, float) and math.isfinite(v) and v == int(v)


def _offset(value: Any, where: str) -> int:
    if not _is_int(value) or int(value) < 0:
        raise InputError(f"{where}: offset must be a non-negative integer, got {value!r}")
    return int(value)


def _check_axes(axes: Any, where: str) -> str:
    if not isinstance(axes, str) or sorted(axes) != ["x", "y", "z"]:
        raise InputError(f"{where}: axes must be a permutation of 'xyz', got {axes!r}")
    return axes


def open_raw(path: str, meta: dict[str, Any] | None = None) -> Volume:
    """A raw volume described by ``meta`` or by its sidecar ``path + ".json"``."""
    side = path + ".json"
    if meta is None:
        try:
            with open(side) as f:
                meta = json.load(f)
        except FileNotFoundError:
            raise InputError(f"{path}: raw volume without a sidecar {side}") from None
        except (OSError, ValueError) as e:
            raise InputError(f"{side}: unreadable volume sidecar ({e})") from None
    if not isinstance(meta, dict):
        raise InputError(f"{side}: volume sidecar must be a JSON object")
    for key in ("shape", "dtype"):
        if key not in meta:
            raise InputError(f"{side}: volume sidecar has no {key!r}")
    shape = _shape3(meta["shape"], side)
    dt = check_dtype(meta["dtype"], side)
    offset = _offset(meta.get("offset", 0), side)
    if not os.path.isfile(path):
        raise InputError(f"{path}: no such file")
    _check_size(path, offset, shape, dt, "sidecar")
    return Volume(
        path=os.path.abspath(path),
        offset=offset,
        shape=shape,
        dtype=dt.str,
        spacing=_triple(meta.get("spacing"), 1.0, "spacing", side),
        origin=_triple(meta.get("origin"), 0.0, "origin", side),
        axes=_check_axes(meta.get("axes", "zyx"), side),
        source=path,
    )


def open_npy(path: str, spacing=None, origin=None) -> Volume:
    """A ``.npy`` array, addressed through its header (nothing is loaded)."""
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            if version not in ((1, 0), (2, 0), (3, 0)):
                raise ValueError(f"unknown .npy format version {version}")
            head = f.read(4 if version != (1, 0) else 2)
            hlen = int.from_bytes(head, "little")
            if len(head) < 2 or f.tell() + hlen > os.fstat(f.fileno()).st_size:
                raise ValueError(f"header of {hlen} bytes is longer than the file")
            f.seek(-len(head), os.SEEK_CUR)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
            else:
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
            offset = f.tell()
    except Exception as e:  # noqa: BLE001
        # numpy parses the header as a Python literal: a garbled one gives
        # ValueError, SyntaxError, tokenize.TokenError, TypeError, ...
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise InputError(f"{path}: not a readable .npy file ({msg})") from None
    if len(shape) != 3:
        raise InputError(f"{path}: volume must be 3-D, the array has shape {list(shape)}")
    dt = check_dtype(dtype, path)
    shape = tuple(int(s) for s in shape)
    axes = "zyx"
    if fortran:
        shape, axes = shape[::-1], "xyz"
    _check_size(path, offset, shape, dt, "header")
    return Volume(os.path.abspath(path), offset, shape, dt.str,  # type: ignore[arg-type]
                  _triple(spacing, 1.0, "spacing", path), _triple(origin, 0.0, "origin", path),
                  axes, None, path)


def cache_dir() -> str:
    """Where decompressed copies go: ``$MRVIZ_CACHE`` or ``~/.cache/mrviz/volumes``."""
    d = os.environ.get("MRVIZ_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "mrviz")
    return os.path.join(d, "volumes")


def _say(message: str) -> None:
    print(f"mrviz: {message}", file=sys.stderr, flush=True)


def _decompressed_copy(path: str, offset: int, nbytes: int, where: str | None) -> str:
    st = os.stat(path)
    key = hashlib.sha1(f"{os.path.abspath(path)}|{st.st_size}|{st.st_mtime_ns}".encode())
    base = os.path.basename(path)
    base = base[: -len(".nii.gz")] if base.endswith(".nii.gz") else base
    folder = where or cache_dir()
    out = os.path.join(folder, f"{base}-{key.hexdigest()[:16]}.raw")
    if os.path.isfile(out) and os.path.getsize(out) == nbytes:
        return out
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as e:
        raise InputError(f"{path}: cannot create the cache directory {folder} ({e.strerror})") \
            from None
    _say(f"{path} is gzip-compressed (not splittable): decompressing it once into {out}")
    try:
        with gzip.open(path, "rb") as src, atomic_path(out) as tmp, open(tmp, "wb") as dst:
            left = offset
            while left:
                got = src.read(min(left, 1 << 20))
                if not got:
                    break
                left -= len(got)
            left = nbytes
            while left:
                buf = src.read(min(left, 16 << 20))
                if not buf:
                    break
                dst.write(buf)
                left -= len(buf)
            if left:
                raise InputError(f"{path}: compressed data ends early (truncated file?)")
    except (OSError, EOFError, gzip.BadGzipFile) as e:
        raise InputError(f"{path}: cannot decompress ({e})") from None
    return out


def open_nifti(path: str, cache: str | None = None) -> Volume:
    """A NIfTI-1/2 volume (``.nii`` read in place, ``.nii.gz`` through a raw copy)."""
    import nibabel as nib

    try:
        img = nib.load(path)
    except Exception as e:  # nibabel raises several kinds for bad files
        raise InputError(f"{path}: not a readable NIfTI file ({e})") from None
    hdr = img.header
    shape = tuple(int(s) for s in hdr.get_data_shape())
    while len(shape) > 3 and shape[-1] == 1:
        shape = shape[:-1]
    if len(shape) != 3:
        raise InputError(f"{path}: volume must be 3-D, the image has shape {list(shape)}")
    dt = check_dtype(hdr.get_data_dtype(), path)
    # nibabel recomputes vox_offset on save and reports 0 after load; its array
    # proxy knows where the voxels start
    offset = int(getattr(img.dataobj, "offset", hdr.get("vox_offset", 0)))
    zooms = tuple(float(z) for z in hdr.get_zooms()[:3])
    slope = getattr(img.dataobj, "slope", None)
    inter = getattr(img.dataobj, "inter", None)
    if slope is None:
        slope, inter = hdr.get_slope_inter()
    scale = None
    if slope is not None and (slope != 1 or (inter or 0) != 0):
        scale = (float(slope), float(inter or 0.0))
    cshape = shape[::-1]  # NIfTI stores i fastest
    nbytes = int(np.prod(shape)) * dt.itemsize
    if path.endswith(".gz"):
        raw, raw_off = _decompressed_copy(path, offset, nbytes, cache), 0
    else:
        raw, raw_off = path, offset
        if os.path.getsize(path) < offset + nbytes:
            raise InputError(f"{path}: file is shorter than its header says (truncated?)")
    return Volume(os.path.abspath(raw), raw_off, cshape, dt.str,  # type: ignore[arg-type]
                  _triple(zooms, 1.0, "pixdim", path), (0.0, 0.0, 0.0), "zyx", scale, path)


def open_volume(path: str, *, spacing=None, origin=None, cache: str | None = None) -> Volume:
    """Open a volume by its file name.

    Parameters
    ----------
    path : str
        ``.nii`` / ``.nii.gz``, ``.npy``, or a raw file with sidecar
        ``path + ".json"`` (the sidecar's own path is accepted too).
    spacing, origin : (float, float, float), optional
        Override the file's (world ``x, y, z`` order).
    cache : str, optional
        Directory for decompressed copies (default :func:`cache_dir`).

    Raises
    ------
    InputError
        Missing file, unknown format, bad sidecar, size mismatch, unsupported dtype.
    """
    path = str(path)
    if path.endswith(".json") and not os.path.exists(path + ".json") and os.path.isfile(path[:-5]):
        path = path[:-5]
    if not os.path.exists(path):
        raise InputError(f"{path}: no such file")
    if not os.path.isfile(path):
        raise InputError(f"{path}: not a file")
    low = path.lower()
    if low.endswith((".nii", ".nii.gz")):
        vol = open_nifti(path, cache)
    elif low.endswith(".npy"):
        vol = open_npy(path)
    elif os.path.exists(path + ".json"):
        vol = open_raw(path)
    else:
        raise InputError(
            f"{path}: unknown volume format (use .nii, .nii.gz, .npy, or raw data with a "
            f"sidecar {os.path.basename(path)}.json)"
        )
    if spacing is not None:
        vol = replace(vol, spacing=_triple(spacing, 1.0, "spacing", path))
    if origin is not None:
        vol = replace(vol, origin=_triple(origin, 0.0, "origin", path))
    return vol


def write_raw(
    path: str,
    array: np.ndarray,
    spacing=(1.0, 1.0, 1.0),
    origin=(0.0, 0.0, 0.0),
    axes: str = "zyx",
) -> Volume:
    """Write a C-order array as raw + sidecar (both atomically); returns the Volume.

    Parameters
    ----------
    array : numpy.ndarray, shape (n0, n1, n2)
        Written in C order, in its own dtype and byte order.
    """
    a = np.ascontiguousarray(array)
    if a.ndim != 3:
        raise InputError(f"{path}: volume must be 3-D, got shape {list(a.shape)}")
    dt = check_dtype(a.dtype, path)
    meta = {"shape": list(a.shape), "dtype": dt.str, "spacing": list(map(float, spacing)),
            "origin": list(map(float, origin)), "axes": _check_axes(axes, path)}
    with atomic_path(path + ".json") as tmp:
        with open(tmp, "w") as f:
            json.dump(meta, f, indent=1)
    with atomic_path(path) as tmp:
        a.tofile(tmp)
    return open_raw(path)
