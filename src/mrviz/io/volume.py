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
    ``data.raw`` and ``data.raw.json`` (every key but ``shape`` and ``dtype``
    optional; an unknown key is an error naming the known ones)::

        {"shape": [nz, ny, nx],        # sizes, in the order "order" names
         "dtype": "int16",             # uint8, int16, uint16, float32, float64
                                       # (or "<i2", ">f4", ...: byte order included)
         "byte_order": "little",       # or "big" (default: the dtype's, else little)
         "order": "zyx",               # how shape, spacing, origin list the axes:
                                       # "zyx" slowest first, "xyz" fastest first
                                       # ("axes" is the same key)
         "spacing": [sz, sy, sx],      # voxel size, in "order" (default 1, 1, 1)
         "origin": [oz, oy, ox],       # world position of the first voxel, in "order"
         "offset": 0,                  # header bytes before the first voxel
         "slope": 1, "intercept": 0,   # value = slope * stored + intercept
         "up": "z",                    # world axis that is up ("-y", ...; a view hint)
         "comment": "..."}             # anything, ignored

    Voxels are stored ``x`` fastest, then ``y``, then ``z`` (a C array
    ``v[z][y][x]``: the layout of VTK, NRRD and MetaImage raw files). Without
    ``"order"`` the lists are read slowest first, and a spacing or origin whose
    three values differ is refused (its order cannot be known). The file size
    must be exactly ``offset + nz * ny * nx * itemsize``.
``.npy``
    Read through its header (memory-mapped ranges, never ``np.load``). The
    array is indexed ``a[z, y, x]`` unless ``axes`` names its axes otherwise
    (``axes="xyz"``: ``a[x, y, z]``); a Fortran-order array is addressed as the
    C array ``a.T``.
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
    up, front : str
        The world axes (signed: ``"-y"``) that the file says point up and
        towards a viewer in front (NIfTI: superior and anterior; a sidecar's
        ``"up"``), or ``""`` when it does not say. A view hint only.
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
    up: str = ""
    front: str = ""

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


#: The keys a raw volume's sidecar may have (see the module docstring).
SIDECAR_KEYS = ("shape", "dtype", "byte_order", "order", "axes", "spacing", "origin", "offset",
                "slope", "intercept", "up", "comment")
#: How a sidecar may list its axes: slowest first (``zyx``) or fastest first (``xyz``).
ORDERS = ("zyx", "xyz")


def check_up(up: Any, where: str) -> str:
    """A signed world axis (``"z"``, ``"-y"``, ``"+x"``) as ``"z"``/``"-y"``."""
    s = str(up).strip().lower() if isinstance(up, str) else ""
    if s.startswith("+"):
        s = s[1:]
    if s.lstrip("-") not in ("x", "y", "z") or s.count("-") > 1:
        raise InputError(f"{where}: up must be x, y or z, optionally signed (-z), got {up!r}")
    return s


def _sidecar_order(meta: dict, axes: str | None, side: str) -> str:
    """The sidecar's axis order: ``axes`` (given by the user) or its
    ``"order"``/``"axes"`` key, ``zyx`` by default; refused where a default
    would misread the spacing or origin."""
    keys = [k for k in ("order", "axes") if k in meta]
    given = {meta[k] for k in keys if isinstance(meta[k], str)}
    if len(keys) == 2 and len(given) != 1:
        raise InputError(f"{side}: \"order\" {meta['order']!r} and \"axes\" {meta['axes']!r} "
                         "disagree (they are the same key: give one)")
    order = axes if axes is not None else (meta[keys[0]] if keys else None)
    if order is not None:
        if order not in ORDERS:
            what = "--axes" if axes is not None else f"{side}: \"{keys[0]}\""
            raise InputError(f"{what} must be \"zyx\" (shape, spacing and origin list the "
                             f"slowest axis first) or \"xyz\" (fastest first), got {order!r}")
        return order
    for key in ("spacing", "origin"):
        v = meta.get(key)
        if isinstance(v, (list, tuple)) and len(set(map(str, v))) > 1:
            raise InputError(
                f"{side}: {key} {list(v)} lists three different values but the sidecar "
                "does not say their order: add \"order\": \"zyx\" if shape and "
                f"{key} list the slowest axis first (z, y, x), or \"order\": \"xyz\" if "
                "the fastest first (x, y, z)")
    return "zyx"


def _byte_order(name: Any, dtype: np.dtype, value: Any, side: str) -> np.dtype:
    """``dtype`` in the byte order its name or ``value`` ("little"/"big") gives
    (little-endian when neither does)."""
    explicit = name[0] if isinstance(name, str) and name[:1] in "<>" else None
    if value is not None and value not in ("little", "big"):
        raise InputError(f"{side}: byte_order must be \"little\" or \"big\", got {value!r}")
    want = {"little": "<", "big": ">", None: explicit or "<"}[value]
    if explicit is not None and explicit != want and dtype.itemsize > 1:
        raise InputError(f"{side}: dtype {name!r} is {'little' if explicit == '<' else 'big'}"
                         f"-endian but byte_order says {value!r}")
    return dtype.newbyteorder(want) if dtype.itemsize > 1 else dtype


def _scaling(meta: dict, side: str) -> tuple[float, float] | None:
    vals = []
    for key, default in (("slope", 1.0), ("intercept", 0.0)):
        v = meta.get(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise InputError(f"{side}: {key} must be a finite number, got {v!r}")
        vals.append(float(v))
    if vals[0] == 0.0:
        raise InputError(f"{side}: slope must not be 0")
    return None if vals == [1.0, 0.0] else (vals[0], vals[1])


def open_raw(path: str, meta: dict[str, Any] | None = None, axes: str | None = None
             ) -> Volume:
    """A raw volume described by ``meta`` or by its sidecar ``path + ".json"``
    (format in the module docstring).

    Parameters
    ----------
    axes : {"zyx", "xyz"}, optional
        Overrides the sidecar's ``"order"``.
    """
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
    unknown = [k for k in meta if k not in SIDECAR_KEYS]
    if unknown:
        raise InputError(f"{side}: unknown key{'s' if len(unknown) > 1 else ''} "
                         f"{', '.join(map(repr, unknown))} (a volume sidecar knows "
                         f"{', '.join(SIDECAR_KEYS)})")
    for key in ("shape", "dtype"):
        if key not in meta:
            raise InputError(f"{side}: volume sidecar has no {key!r}")
    order = _sidecar_order(meta, axes, side)
    listed = _shape3(meta["shape"], side)
    shape = listed if order == "zyx" else listed[::-1]
    dt = _byte_order(meta["dtype"], check_dtype(meta["dtype"], side), meta.get("byte_order"),
                     side)
    offset = _offset(meta.get("offset", 0), side)
    spacing = _triple(meta.get("spacing"), 1.0, "spacing", side)
    origin = _triple(meta.get("origin"), 0.0, "origin", side)
    if order == "zyx":  # internally: shape slowest first, spacing and origin (x, y, z)
        spacing, origin = spacing[::-1], origin[::-1]
    if any(s <= 0 for s in spacing):
        raise InputError(f"{side}: spacing must be positive, got {list(meta['spacing'])}")
    up = check_up(meta["up"], side) if "up" in meta else ""
    if not os.path.isfile(path):
        raise InputError(f"{path}: no such file")
    _check_size(path, offset, listed, dt, "sidecar")
    return Volume(
        path=os.path.abspath(path),
        offset=offset,
        shape=shape,
        dtype=dt.str,
        spacing=spacing,
        origin=origin,
        axes="zyx",
        scale=_scaling(meta, side),
        source=path,
        up=up,
    )


def open_npy(path: str, spacing=None, origin=None, axes: str | None = None) -> Volume:
    """A ``.npy`` array, addressed through its header (nothing is loaded).

    ``axes`` names the world axes of the array's axes 0, 1, 2 (default
    ``"zyx"``: ``a[z, y, x]``)."""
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
    axes = "zyx" if axes is None else _check_axes(axes, "--axes")
    if fortran:
        shape, axes = shape[::-1], axes[::-1]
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
    up, front = _nifti_view(img)
    return Volume(os.path.abspath(raw), raw_off, cshape, dt.str,  # type: ignore[arg-type]
                  _triple(zooms, 1.0, "pixdim", path), (0.0, 0.0, 0.0), "zyx", scale, path,
                  up, front)


def _nifti_view(img: Any) -> tuple[str, str]:
    """The voxel axes (as world ``x = i, y = j, z = k``, signed) nearest the
    patient's superior and anterior directions, from the header's sform or
    qform; ``("", "")`` when neither is set (no orientation is known)."""
    hdr = img.header
    try:
        known = int(hdr["sform_code"]) > 0 or int(hdr["qform_code"]) > 0
        rot = np.asarray(img.affine, np.float64)[:3, :3]
    except (KeyError, TypeError, ValueError):
        return "", ""
    if not known or not np.isfinite(rot).all():
        return "", ""
    cols = rot / np.maximum(np.linalg.norm(rot, axis=0), 1e-12)  # RAS direction of i, j, k
    sup = int(np.argmax(np.abs(cols[2])))
    ant = max((a for a in range(3) if a != sup), key=lambda a: abs(cols[1, a]))

    def signed(a: int, row: int) -> str:
        return ("" if cols[row, a] > 0 else "-") + _AXES[a]

    return signed(sup, 2), signed(ant, 1)


def open_volume(path: str, *, spacing=None, origin=None, axes: str | None = None,
                cache: str | None = None) -> Volume:
    """Open a volume by its file name.

    Parameters
    ----------
    path : str
        ``.nii`` / ``.nii.gz``, ``.npy``, or a raw file with sidecar
        ``path + ".json"`` (the sidecar's own path is accepted too).
    spacing, origin : (float, float, float), optional
        Override the file's (world ``x, y, z`` order, whatever ``axes`` says).
    axes : str, optional
        Raw: how the sidecar lists shape, spacing and origin (``"zyx"`` or
        ``"xyz"``; overrides its ``"order"``). ``.npy``: the world names of
        the array's axes (a permutation of ``"xyz"``, default ``"zyx"``).
        NIfTI: not allowed (its header fixes the order).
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
        if axes is not None:
            raise InputError(f"{path}: a NIfTI header fixes the axis order; --axes is for raw "
                             "and .npy volumes")
        vol = open_nifti(path, cache)
    elif low.endswith(".npy"):
        vol = open_npy(path, axes=axes)
    elif os.path.exists(path + ".json"):
        vol = open_raw(path, axes=axes)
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
    order: str = "zyx",
) -> Volume:
    """Write a C-order array ``a[z, y, x]`` as raw + sidecar (both atomically);
    returns the Volume.

    Parameters
    ----------
    array : numpy.ndarray, shape (nz, ny, nx)
        Written in C order, in its own dtype and byte order.
    spacing, origin : (float, float, float)
        World ``x, y, z``.
    order : {"zyx", "xyz"}
        How the sidecar lists shape, spacing and origin.
    """
    a = np.ascontiguousarray(array)
    if a.ndim != 3:
        raise InputError(f"{path}: volume must be 3-D, got shape {list(a.shape)}")
    dt = check_dtype(a.dtype, path)
    if order not in ORDERS:
        raise InputError(f"{path}: order must be zyx or xyz, got {order!r}")
    flip = (lambda t: list(t)[::-1]) if order == "zyx" else list  # noqa: E731
    meta = {"shape": list(a.shape) if order == "zyx" else list(a.shape)[::-1],
            "dtype": dt.str, "order": order,
            "spacing": flip(map(float, spacing)), "origin": flip(map(float, origin))}
    with atomic_path(path + ".json") as tmp:
        with open(tmp, "w") as f:
            json.dump(meta, f, indent=1)
    with atomic_path(path) as tmp:
        a.tofile(tmp)
    return open_raw(path)
